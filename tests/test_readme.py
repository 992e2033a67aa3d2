"""The README's "Your own camera over HTTP" runs as written: curl against a live `dfvo serve`."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.conftest import shared

ROOT = Path(__file__).resolve().parents[1]
FRAMES = 30  # of the sequence's 100: enough to track, quick to stream


def own_camera_block() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Your own camera over HTTP", 1)[1]
    return re.findall(r"```bash\n(.*?)\n```", section, flags=re.S)[0].splitlines()


@pytest.mark.shared_data
def test_own_camera_over_http_runs_as_written(tmp_path: Path) -> None:
    if shutil.which("curl") is None:
        pytest.skip("needs curl (Debian's package curl)")
    tum = shared("tum/fr1_xyz_f000-099")
    seq = tmp_path / "seq"  # the sequence's first frames, read in place through links
    seq.mkdir()
    rgb = [line for line in (tum / "rgb.txt").read_text().splitlines() if not line.startswith("#")][:FRAMES]
    (seq / "rgb.txt").write_text("# timestamp filename\n" + "\n".join(rgb) + "\n")
    (seq / "rgb").symlink_to(tum / "rgb")
    (seq / "groundtruth.txt").symlink_to(tum / "groundtruth.txt")

    serve, *lines = own_camera_block()
    assert serve.startswith("dfvo serve --port 8000 &")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    script = "\n".join(
        f"SEQ={seq}" if line.startswith("SEQ=") else line.replace("localhost:8000", f"localhost:{port}")
        for line in lines
    )
    assert f"SEQ={seq}" in script
    bin_dir = str(Path(sys.executable).parent)
    env = {**os.environ, "PATH": bin_dir + os.pathsep + os.environ.get("PATH", "")}
    env.pop("DFVO_REDIS_URL", None)
    log = tmp_path / "serve.log"
    with log.open("wb") as sink:
        server = subprocess.Popen([f"{bin_dir}/dfvo", "serve", "--port", str(port)], cwd=tmp_path, env=env,
                                  stdout=sink, stderr=subprocess.STDOUT)  # fmt: skip
    try:
        _wait_ready(port, server, log)
        done = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=600, check=False)  # fmt: skip
    finally:
        server.terminate()
        server.wait(timeout=20)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"{FRAMES} poses paired by timestamp" in done.stdout, done.stdout
    ate = float(re.search(r"align 7dof: ATE ([0-9.]+) m", done.stdout).group(1))  # type: ignore[union-attr]
    assert ate < 0.05
    answers = [json.loads((tmp_path / f"answer-{k}.json").read_text()) for k in range(FRAMES)]
    assert [a["frame_index"] for a in answers] == list(range(FRAMES))
    assert answers[0]["tracking_state"] == "initialising"
    assert all(a["tracking_state"] == "tracking" for a in answers[1:])


def _wait_ready(port: int, server: subprocess.Popen[bytes], log: Path) -> None:
    deadline = time.time() + 60
    while time.time() < deadline:
        if server.poll() is not None:
            raise AssertionError(f"dfvo serve exited: {log.read_text()[-2000:]}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise AssertionError("dfvo serve did not become ready in 60 s")
