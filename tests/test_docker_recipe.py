"""The container recipe cannot rot: run its install and start steps (no Docker engine here) and probe /readyz."""

import os
import re
import shlex
import socket
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
VERBOSITY = {"-q", "-qq", "-qqq", "--quiet", "-v", "-vv", "--verbose"}  # how much pip prints, not what it installs


def pip_installs(script: str, project: str) -> list[list[str]]:
    """The arguments of every ``pip install`` in shell ``script`` (a Dockerfile's RUN lines or a bash
    script; continuation lines joined) up to the first shell operator or redirection, without verbosity
    flags; ``project`` (how the script names the repository root) is written ``.``."""
    found: list[list[str]] = []
    for line in re.sub(r"\\\n", " ", script).splitlines():
        command = re.sub(r"^\s*RUN\s+", "", line)
        if command.lstrip().startswith("#") or "pip" not in command:
            continue
        lexer = shlex.shlex(command, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        words = list(lexer)
        for k in range(len(words) - 1):
            if Path(words[k]).name in ("pip", "pip3") and words[k + 1] == "install":
                args: list[str] = []
                for j, word in enumerate(words[k + 2 :], k + 2):
                    redirect = word.isdigit() and j + 1 < len(words) and words[j + 1][0] in "<>"
                    if redirect or set(word) <= set("();<>|&"):
                        break
                    if word not in VERBOSITY:
                        args.append("." + word[len(project) :] if word.startswith(project) else word)
                found.append(args)
    return found


def test_smoke_script_installs_what_the_dockerfile_installs() -> None:
    dockerfile = pip_installs((ROOT / "docker" / "Dockerfile").read_text(), ".")
    smoke = pip_installs((ROOT / "docker" / "smoke.sh").read_text(), "${root}")
    assert len(dockerfile) == 1 and dockerfile == smoke, (dockerfile, smoke)
    assert dockerfile[0][-1] == ".[fast]"  # OpenVINO, the exact engine of a development install
    assert pip_installs('RUN a && /v/bin/pip install -q --x \\\n  ".[y]" 2>&1; b', ".") == [["--x", ".[y]"]]


@pytest.mark.slow
def test_dockerfile_recipe_installs_starts_and_is_ready() -> None:
    from models.runtime import exact_engine

    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert '"dfvo", "serve"' in dockerfile and "USER dfvo" in dockerfile and "/readyz" in dockerfile
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    # the machine's own python3, not the test virtual environment's
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if not Path(p, "activate").exists())
    env["DFVO_SMOKE_PORT"] = str(port)
    script = str(ROOT / "docker" / "smoke.sh")
    done = subprocess.run(["bash", script], check=False, capture_output=True, text=True, timeout=900, env=env)
    assert done.returncode == 0, f"{done.stdout[-1000:]}\n{done.stderr[-3000:]}"
    assert "/readyz answered 200" in done.stdout
    # the image runs the networks on the engine of this (development) install: the same trajectories
    assert f"smoke: exact engine {exact_engine().value}\n" in done.stdout
