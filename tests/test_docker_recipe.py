"""The container recipe cannot rot: run its install and start steps (no Docker engine here) and probe /readyz."""

import os
import socket
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_dockerfile_recipe_installs_starts_and_is_ready() -> None:
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert (
        "pip install --no-cache-dir ." in dockerfile and '"dfvo", "serve"' in dockerfile and "USER dfvo" in dockerfile
    )
    assert "/readyz" in dockerfile
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # the machine's own python3, not the test virtual environment's
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if not Path(p, "activate").exists())
    env["DFVO_SMOKE_PORT"] = str(port)
    script = str(ROOT / "docker" / "smoke.sh")
    done = subprocess.run(["bash", script], check=False, capture_output=True, text=True, timeout=900, env=env)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "/readyz answered 200" in done.stdout
