"""The viewer in a real browser: Debian's Chromium, headless, driven by Playwright's Python API.

A client streams frames while the page watches; the drawn path must have one vertex per answered frame,
at the positions the service answered, and the page must show a lost frame and a reset. A screenshot is
kept under ``$DFVO_TEST_ARTIFACTS`` (default ``runs/test-artifacts``). Skipped, saying why, where
Chromium or Playwright is missing (``.ci/run`` installs both).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from dfvo_core.synthetic import street_trajectory
from service.api.store import MemoryStore
from service.demo import local_service
from tests.service.test_api import CAMERA, stereo_frames  # noqa: F401  (the module's frames fixture)
from tests.service.test_viewer import post

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# what the machine's closed network needs (no background connections), as root (no sandbox)
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]  # fmt: skip

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium on this machine (apt-get install chromium)")


def _open_view(pw: Any, url: str) -> tuple[Any, Any, list[str]]:
    """Headless Chromium on ``url``: the browser, the page, and the page's errors as they come."""
    browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    return browser, page, errors


def test_the_viewer_draws_every_answered_frame_where_the_service_put_it(
    stereo_frames: list[tuple[bytes, bytes]], tmp_path: Path  # noqa: F811
) -> None:
    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright is not installed (pip install playwright)")
    artifacts = Path(os.environ.get("DFVO_TEST_ARTIFACTS", "runs/test-artifacts"))
    artifacts.mkdir(parents=True, exist_ok=True)
    noise = np.random.default_rng(0).integers(0, 256, (CAMERA["height"], CAMERA["width"]), dtype=np.uint8)
    blank = cv2.imencode(".png", noise)[1].tobytes()  # nothing in it matches the previous frame
    with local_service(store=MemoryStore()) as (url, _), httpx.Client(base_url=url, timeout=60) as c:
        sid = c.post("/sessions", json={"camera": CAMERA}).json()["id"]
        truth = street_trajectory(8, step_m=0.9, seed=4)  # the frames' own poses (tests/service/test_api.py)
        kitti = "".join(" ".join(f"{v:.12e}" for v in T[:3].ravel()) + "\n" for T in truth)
        assert c.put(f"/sessions/{sid}/ground_truth", content=kitti).json() == {"poses": 8}
        for k in range(4):  # before the page opens: it must catch up
            post(c, sid, k, stereo_frames[k][0])
        with sync_api.sync_playwright() as pw:
            browser, page, errors = _open_view(pw, f"{url}/sessions/{sid}/view")
            page.wait_for_function("window.dfvoViewer && window.dfvoViewer.frames.length === 4", timeout=20_000)
            for k in range(4, 8):  # while it watches
                post(c, sid, k, stereo_frames[k][0])
            page.wait_for_function("window.dfvoViewer.drawnVertices.length === 8", timeout=20_000)
            # the newest frame, watched: its image with its selected correspondences drawn on it
            page.wait_for_function("window.dfvoViewer.image && window.dfvoViewer.image.frame_index === 7",
                                   timeout=20_000)  # fmt: skip
            image = page.evaluate("window.dfvoViewer.image")
            assert image["matches"] > 100 and image["drawnMatches"] == image["matches"]
            assert (image["width"], image["height"]) == (640, 192)  # the tracker's working size (the default)
            ink = page.evaluate("""() => {
                const c = document.getElementById('image');
                const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i + 1] > 200 && d[i] < 80) n++;
                return n; }""")
            assert ink >= image["matches"]  # a green dot (3x3) at every correspondence, at least a pixel each

            served = c.get(f"/sessions/{sid}/trajectory").json()
            expected = [[r["pose"]["T_w_c"][0][3], r["pose"]["T_w_c"][2][3]] for r in served]
            drawn = page.evaluate("window.dfvoViewer.vertices()")
            assert len(drawn) == len(served) == 8
            assert np.allclose(drawn, expected, atol=1e-12)  # one vertex per answered frame, at its position
            pixels = page.evaluate("""() => {
                const ctx = document.getElementById('path').getContext('2d');
                return window.dfvoViewer.drawnVertices.map(([x, y]) => ctx.getImageData(x, y, 1, 1).data[3]);
            }""")
            assert all(alpha > 0 for alpha in pixels)  # the canvas has ink at every vertex
            drawn_truth = page.evaluate("window.dfvoViewer.truthVertices()")
            assert len(drawn_truth) == 8 and np.allclose(drawn_truth[0], drawn[0], atol=1e-9)  # aligned at frame 0
            way_est, way_gt = np.array(drawn[-1]) - drawn[0], np.array(drawn_truth[-1]) - drawn_truth[0]
            assert way_est @ way_gt > 0.99 * np.linalg.norm(way_est) * np.linalg.norm(way_gt)  # the same way
            assert page.text_content("#state") == "tracking" and page.text_content("#count") == "8 frames"
            page.screenshot(path=str(artifacts / "viewer.png"), full_page=True)

            lost = post(c, sid, 8, blank)  # no consistent flow: the motion is held, the frame is lost
            assert lost["tracking_state"] == "lost"
            page.wait_for_function("window.dfvoViewer.frames.length === 9", timeout=20_000)
            assert page.text_content("#state") == "lost" and "lost" in (page.get_attribute("#state", "class") or "")

            assert c.post(f"/sessions/{sid}/reset").status_code == 200
            page.wait_for_function("window.dfvoViewer.resets === 1", timeout=20_000)
            assert page.text_content("#state") == "reset" and page.evaluate("window.dfvoViewer.frames.length") == 0
            post(c, sid, 0, stereo_frames[0][0])
            page.wait_for_function("window.dfvoViewer.frames.length === 1", timeout=20_000)
            page.screenshot(path=str(tmp_path / "after-reset.png"))

            index = browser.new_page()
            index.goto(f"{url}/view")
            index.wait_for_selector(f"text={sid}", timeout=10_000)
            assert index.get_attribute(f"a[href='/sessions/{sid}/view']", "href") is not None
            browser.close()
            assert errors == []
    assert (artifacts / "viewer.png").stat().st_size > 10_000


def test_docs_render_with_no_network() -> None:
    """Swagger UI at /docs with every request off the loopback host refused: the page renders the API from
    the service's own assets and openapi.json."""
    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright is not installed (pip install playwright)")
    with local_service(store=MemoryStore()) as (url, _):
        host = url.split("//", 1)[1]
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
            page = browser.new_page()
            refused: list[str] = []

            def only_loopback(route: object) -> None:
                request = route.request  # type: ignore[attr-defined]
                if f"//{host}/" in request.url:
                    route.continue_()  # type: ignore[attr-defined]
                else:
                    refused.append(request.url)
                    route.abort()  # type: ignore[attr-defined]

            page.route("**/*", only_loopback)
            page.goto(f"{url}/docs")
            page.wait_for_selector(".opblock-summary-path", timeout=20_000)
            paths = page.eval_on_selector_all(".opblock-summary-path", "els => els.map(e => e.textContent)")
            browser.close()
    assert "/sessions/{session_id}/frames" in paths and "/sessions/{session_id}/events" in paths
    assert refused == []  # nothing it needs lives elsewhere


def test_the_viewer_draws_the_local_maps_adjusted_trajectory_too(
    stereo_frames: list[tuple[bytes, bytes]],  # noqa: F811
) -> None:
    """With the local map, the page draws the adjusted trajectory beside the online one, at the poses
    ``GET trajectory?kind=refined`` serves."""
    from service.demo import DEMO_BASELINE_M
    from tests.service.test_api import post_stereo

    sync_api = pytest.importorskip("playwright.sync_api", reason="Playwright is not installed (pip install playwright)")
    body = {"camera": CAMERA, "depth": "stereo", "stereo_baseline_m": DEMO_BASELINE_M,
            "tracker": {"map": {"enabled": True}}}
    with local_service(store=MemoryStore()) as (url, _), httpx.Client(base_url=url, timeout=60) as c:
        sid = c.post("/sessions", json=body).json()["id"]
        for k, pair in enumerate(stereo_frames):
            post_stereo(c, sid, k, pair)
        refined = c.get(f"/sessions/{sid}/trajectory", params={"kind": "refined"}).json()
        expected = [[r["pose"]["T_w_c"][0][3], r["pose"]["T_w_c"][2][3]] for r in refined]
        with sync_api.sync_playwright() as pw:
            browser, page, errors = _open_view(pw, f"{url}/sessions/{sid}/view")
            page.wait_for_function("window.dfvoViewer && window.dfvoViewer.drawnRefinedVertices.length === 8",
                                   timeout=20_000)  # fmt: skip
            drawn = page.evaluate("window.dfvoViewer.refinedVertices()")
            assert np.allclose(drawn, expected, atol=1e-9)
            assert "adjusted by the local map" in (page.text_content("#legend") or "")
            browser.close()
        assert not errors, errors
