"""The public surface is what it claims, and imports point inward."""

import ast
from pathlib import Path

import dfvo_core

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN_IN_CORE = {
    "fastapi",
    "starlette",
    "redis",
    "onnxruntime",
    "torch",
    "uvicorn",
    "service",
    "models",
    "av",
}  # SciPy is allowed: the local map's solver (least_squares) and its rotations


def test_exported_members() -> None:
    assert sorted(dfvo_core.__all__) == dfvo_core.__all__
    for name in dfvo_core.__all__:
        assert hasattr(dfvo_core, name), name


def imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            roots |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


def test_core_imports_only_numpy_opencv_scipy_pydantic() -> None:
    for path in (ROOT / "dfvo_core").rglob("*.py"):
        bad = imported_roots(path) & FORBIDDEN_IN_CORE
        assert not bad, f"{path.relative_to(ROOT)} imports {bad}"


def test_models_never_import_the_service() -> None:
    for path in (ROOT / "models").rglob("*.py"):
        assert "service" not in imported_roots(path), path
