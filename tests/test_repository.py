"""Repository hygiene: CI runs exactly the README's test command; no data copied in."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands() -> list[str]:
    blocks = re.findall(r"```bash\n(.*?)\n```", (ROOT / "README.md").read_text(), flags=re.S)
    return [b.strip() for b in blocks[:2]]


def test_ci_runs_the_readme_test_command() -> None:
    main_job, tests = readme_commands()
    assert "dfvo demo" in main_job and "pytest" in tests
    assert tests in (ROOT / ".ci" / "run").read_text().splitlines()


def test_no_dataset_files_are_tracked() -> None:
    try:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return  # not a git checkout (e.g. an installed copy)
    bad = [f for f in files.splitlines() if re.search(r"\.(png|jpg|jpeg|flo|npz|pth|pytorch)$", f, re.I)]
    assert not bad, bad
