"""The layout keeps its promises: the web app imports no CLI, runner or benchmark; one source vocabulary;
small modules; the frame path reads as its steps; the pool is the default where a network runs."""

from __future__ import annotations

import ast
import inspect
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

ROOT = Path(__file__).resolve().parents[1]
MAX_MODULE_LINES = 400


def imported_modules(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return found


def test_the_web_app_imports_no_cli_runner_or_benchmark() -> None:
    outside = ("service.cli", "service.bench", "service.runner", "service.demo", "service.client")
    for path in (ROOT / "service" / "api").rglob("*.py"):
        bad = {m for m in imported_modules(path) if m.startswith(outside)}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_sources_have_one_vocabulary_and_one_builder() -> None:
    """DepthKind/FlowKind are defined once (models/recipe.py); tracking pipelines are made in two places
    (the offline runner, the service's pipeline) from build_sources' sources; other modules construct a
    source only as a measuring instrument (the benchmarks of the networks, the training labels)."""
    definitions, builders, pipelines = [], [], []
    for path in [*(ROOT / "service").rglob("*.py"), *(ROOT / "models").rglob("*.py")]:
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef) and node.name in ("DepthKind", "FlowKind", "DepthMode", "FlowMode"):
                definitions.append(f"{path.relative_to(ROOT)}:{node.name}")
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) in (
                "StereoDepth", "SensorDepth", "OnnxDepth", "OnnxFlow",
            ):  # fmt: skip
                builders.append(str(path.relative_to(ROOT)))
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "VisualOdometry":
                pipelines.append(str(path.relative_to(ROOT)))
    assert definitions == ["models/recipe.py:DepthKind", "models/recipe.py:FlowKind"]
    instruments = {"service/bench/models.py", "models/bench.py", "service/io/training_data.py"}
    assert set(builders) <= {"models/recipe.py"} | instruments, builders
    assert sorted(set(pipelines)) == ["service/api/pipeline.py", "service/runner.py"], pipelines


def test_no_module_over_the_limit() -> None:
    long = {}
    for folder in ("dfvo_core", "models", "service"):
        for path in (ROOT / folder).rglob("*.py"):
            lines = len(path.read_text().splitlines())
            if lines > MAX_MODULE_LINES:
                long[str(path.relative_to(ROOT))] = lines
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def test_the_frame_path_reads_as_its_steps() -> None:
    from service.api.manager import SessionManager

    source = inspect.getsource(SessionManager._process)
    assert len(source.splitlines()) <= 40
    order = [source.index(step) for step in ("_frame_txn", ".state(", ".measure(", ".track(", ".commit(")]
    assert order == sorted(order), "lock → state → measure → track → commit"


def test_auto_pools_the_networks_where_the_cores_allow(monkeypatch: pytest.MonkeyPatch) -> None:
    """DFVO_WORKERS=auto: on a machine of more than two cores a session whose recipe runs a network
    measures in worker processes, one of classical sources in the request thread (on two cores both in
    the request threads); the answers equal those of everything in-thread, bit for bit."""
    from dfvo_core.synthetic import StreetScene, street_trajectory
    from service.api.app import create_app
    from service.api.settings import Settings
    from service.api.store import MemoryStore
    from service.demo import DEMO_CAMERA

    camera = {"fx": DEMO_CAMERA.fx, "fy": DEMO_CAMERA.fy, "cx": DEMO_CAMERA.cx, "cy": DEMO_CAMERA.cy,
              "width": DEMO_CAMERA.width, "height": DEMO_CAMERA.height}  # fmt: skip
    scene = StreetScene(seed=6)
    pngs = [cv2.imencode(".png", scene.render(DEMO_CAMERA, T)[0])[1].tobytes()
            for T in street_trajectory(3, step_m=0.8, seed=6)]  # fmt: skip
    assert Settings().workers == "auto"
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert Settings().pool_workers(True) == 0 and Settings(workers=3).pool_workers(False) == 3
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    assert Settings().pool_workers(True) == 4 and Settings().pool_workers(False) == 0
    monkeypatch.setattr(os, "cpu_count", lambda: 4)  # auto: a pool of two
    poses: dict[str, list[np.ndarray]] = {}
    for name, settings in (("auto", Settings()), ("in-thread", Settings(workers=0))):
        with TestClient(create_app(settings, MemoryStore())) as client:
            manager = client.app.state.manager  # type: ignore[attr-defined]
            network = client.post("/sessions", json={"camera": camera}).json()["id"]
            classical = client.post("/sessions", json={"camera": camera, "depth": "none", "flow": "dis"}).json()["id"]
            answers = []
            for k, png in enumerate(pngs):
                for sid in (network, classical):
                    r = client.post(f"/sessions/{sid}/frames", params={"frame_index": k}, content=png,
                                    headers={"content-type": "image/png"})  # fmt: skip
                    assert r.status_code == 200, r.text
                    if sid == network:
                        answers.append(np.array(r.json()["pose"]["T_w_c"]))
            assert manager.frames.pooled(network) is (name == "auto")
            assert not manager.frames.pooled(classical)
            assert bool(manager.frames._pools) is (name == "auto")
            poses[name] = answers
    assert np.abs(np.array(poses["auto"]) - np.array(poses["in-thread"])).max() == 0.0
