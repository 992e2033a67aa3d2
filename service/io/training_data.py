"""Training data for the default models, read in place from the datasets (never copied), and the
``dfvo train`` commands.

Splits are by frame index so that evaluation can report held-out numbers: KITTI 06 frames ≥ 40 and
odd-numbered TUM depth frames are never trained on.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoConfig, Intrinsics
from dfvo_core.correspondences import fb_inconsistency_px
from dfvo_core.frames import FramePreparer
from dfvo_core.se3 import se3_inverse
from dfvo_core.sources.dis_flow import DisFlow
from dfvo_core.sources.stereo_depth import StereoDepth
from dfvo_core.synthetic import PhotoTexture, RoomScene, StreetScene, room_views, street_trajectory
from dfvo_core.types import FlowPair
from models.recipe import DepthKind, FlowKind, SourceRecipe
from service.io.datasets import open_sequence
from service.io.datasets.base import Sequence
from service.runner import build_odometry

__all__ = [
    "KITTI_HELD_OUT_FROM",
    "OPEN_CANONICAL_FX_PX",
    "export_open_depth",
    "kitti_stereo_clips",
    "open_room_examples",
    "open_street_examples",
    "rendered_examples",
    "train_open_depth",
    "tum_canonical_examples",
    "tum_examples",
]

KITTI_HELD_OUT_FROM = 40  # kitti/06 frames from here on are evaluation only
WORK_SIZE = (640, 192)
U8 = NDArray[np.uint8]
F64 = NDArray[np.float64]


def _grey(image: U8) -> U8:
    return image if image.ndim == 2 else np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), np.uint8)


def stereo_poses(seq: Sequence) -> dict[int, F64]:
    """Left-camera poses from the project's own stereo VO (DIS flow + block-matching depth)."""
    recipe = SourceRecipe(DepthKind.STEREO, FlowKind.DIS, stereo_baseline_m=seq.baseline_m)
    vo = build_odometry(seq, recipe, DfvoConfig())
    return {r.frame_index: r.T_w_cur for r in vo.run(seq.frames(right=True))}


def kitti_stereo_clips(root: Path, last_target: int = KITTI_HELD_OUT_FROM - 1) -> list[object]:
    """Clips (pair at k with both views at k±1) for targets 1 … ``last_target``."""
    from models.training.depth import StereoClip

    seq = open_sequence(root)
    if not (seq.has_right and seq.baseline_m):
        raise ValueError(f"{root}: training clips need a rectified stereo sequence")
    assert seq.baseline_m is not None
    poses = stereo_poses(seq)
    preparer = FramePreparer(seq.camera, WORK_SIZE)
    stereo = StereoDepth(seq.baseline_m)
    frames: dict[int, tuple[U8, U8, NDArray[np.float32]]] = {}
    for frame in seq.frames(right=True):
        if frame.index > last_target + 1:
            break
        prepared = preparer.prepare(frame)
        assert prepared.right_native is not None
        right = cv2.resize(_grey(prepared.right_native), WORK_SIZE, interpolation=cv2.INTER_AREA)
        depth = stereo.depth(prepared)
        assert depth is not None
        frames[frame.index] = (_grey(prepared.image_work), np.asarray(right, np.uint8), preparer.depth_to_work(depth))
    K = preparer.camera_work.K
    clips: list[object] = []
    for k in range(1, last_target + 1):
        if not all(i in frames and i in poses for i in (k - 1, k, k + 1)):
            continue
        (l0, r0, _), (l1, r1, d1), (l2, r2, _) = frames[k - 1], frames[k], frames[k + 1]
        clips.append(
            StereoClip(
                left=l1, right=r1, prev_left=l0, prev_right=r0, next_left=l2, next_right=r2, K=K,
                baseline_m=float(seq.baseline_m),
                T_prev_cur=se3_inverse(poses[k - 1]) @ poses[k], T_next_cur=se3_inverse(poses[k + 1]) @ poses[k],
                depth_left_m=d1,
            )
        )  # fmt: skip
    return clips


def tum_examples(root: Path, parity: int = 0) -> list[object]:
    """Undistorted TUM frames with their registered depth; ``parity`` 0 = even positions (training)."""
    from models.training.depth import DepthExample

    seq = open_sequence(root)
    preparer = FramePreparer(seq.camera, seq.camera.size)
    out: list[object] = []
    specs = [s for s in seq.specs if s.depth is not None]
    for i, spec in enumerate(specs):
        if i % 2 != parity:
            continue
        prepared = preparer.prepare(seq.frame(spec, depth=True))
        assert prepared.depth_native_m is not None
        out.append(DepthExample(_grey(prepared.image_work), prepared.depth_native_m))
    return out


def rendered_examples(n_scenes: int = 6, frames_per_scene: int = 20, seed: int = 0) -> list[object]:
    """Street scenes rendered with a KITTI-like camera at the working size, with exact depth."""
    from models.training.depth import DepthExample

    rng = np.random.default_rng(seed)
    out: list[object] = []
    for s in range(n_scenes):
        scene = StreetScene(
            seed=seed * 1000 + s, ground_y=float(rng.uniform(1.5, 1.8)), half_width=float(rng.uniform(5.0, 10.0))
        )
        cam = Intrinsics(
            fx=float(rng.uniform(350, 390)), fy=float(rng.uniform(350, 390)), cx=float(rng.uniform(300, 330)),
            cy=float(rng.uniform(85, 105)), width=WORK_SIZE[0], height=WORK_SIZE[1],
        )  # fmt: skip
        for T in street_trajectory(frames_per_scene, step_m=3.0, seed=seed * 1000 + s):
            image, depth = scene.render(cam, T)
            depth[depth > 100.0] = 0.0
            out.append(DepthExample(image, depth))
    return out


def train_default_depth(shared: Path, out_dir: Path, steps: int, seed: int = 0, threads: int = 2,
                        indoor: bool = True) -> Path:  # fmt: skip
    """The committed depth model's recipe: KITTI 06 stereo clips (frames < 40), rendered streets and
    (``indoor``) the even TUM frames with a scale-invariant loss on their sensor depth.

    Measured on earlier runs of this recipe: with TUM's metric depth as a target, a network this small
    learns the desk's depth at the bottom of the image and predicts ~0.85 m over whole unseen street
    frames (kitti/07); without TUM at all, indoor shape suffers (TUM abs-rel 0.38). Shape-only indoor
    supervision keeps both. Returns the state-dict path."""
    from models.training.depth import DepthRecipe, SupervisedSet, train_depth

    data = shared / "data"
    clips = kitti_stereo_clips(data / "kitti" / "06_f0000-0050")
    sensor = tum_examples(data / "tum" / "fr1_xyz_f000-099", parity=0) if indoor else []
    rendered = rendered_examples(seed=seed)
    recipe = DepthRecipe(steps=steps, seed=seed, threads=threads, sensor_per_batch=2 if indoor else 0)
    sets = [
        SupervisedSet("rendered", rendered, recipe.rendered_per_batch, (WORK_SIZE[1], recipe.crop_width),  # type: ignore[arg-type]
                      recipe.rendered_supervision),
        SupervisedSet("sensor", sensor, recipe.sensor_per_batch, recipe.sensor_crop, recipe.sensor_supervision,  # type: ignore[arg-type]
                      scale_invariant=recipe.sensor_scale_invariant),
    ]  # fmt: skip
    train_depth(clips, sets, recipe, out_dir)  # type: ignore[arg-type]
    return out_dir / "depth.pt"


# The open set's network sees every image at one focal length, 384 px (0.6 × a 640-px-wide working image):
# training images are rendered or resized to it, and the runtime resizes a session's images to it
# (DepthSpec.canonical_fx_px), so that apparent size means the same distance on any camera.
OPEN_CANONICAL_FX_PX = 384.0
OPEN_CAMERA_HEIGHT_M = (1.0, 2.2)  # the rendered streets' cameras, hand to car
_OPEN_STANDARDISE = True  # DepthNet(standardise=…): as trained, as exported
_MAX_DEPTH_M = 80.0


def _photo_texture(photos: list[U8], rng: np.random.Generator, px_per_m: tuple[float, float]) -> PhotoTexture | None:
    """A random square crop of a random photo, tiled at a random density; None without photos."""
    if not photos:
        return None
    photo = photos[int(rng.integers(len(photos)))]
    side = min(photo.shape[:2])
    y0, x0 = int(rng.integers(photo.shape[0] - side + 1)), int(rng.integers(photo.shape[1] - side + 1))
    return PhotoTexture(photo[y0 : y0 + side, x0 : x0 + side], float(rng.uniform(*px_per_m)))


def _clipped(depth: NDArray[np.float32]) -> NDArray[np.float32]:
    depth[depth > _MAX_DEPTH_M] = 0.0
    return depth


def open_street_examples(n_scenes: int = 40, frames_per_scene: int = 6, seed: int = 0,
                         photos: list[U8] | None = None) -> list[object]:  # fmt: skip
    """Rendered streets at 640×192 through the canonical lens, cameras 1.0–2.2 m above the road, pitched and
    rolled a little, their surfaces textured with ``photos`` mixed into the noise, most under a sky (depth 0)."""
    from models.training.depth import DepthExample

    rng = np.random.default_rng(seed)
    out: list[object] = []
    f = OPEN_CANONICAL_FX_PX
    for s in range(n_scenes):
        height = float(rng.uniform(*OPEN_CAMERA_HEIGHT_M))
        texture = _photo_texture(photos or [], rng, (40.0, 200.0))
        scene = StreetScene(seed=seed * 1000 + s, ground_y=height, half_width=float(rng.uniform(4.0, 12.0)),
                            texture=texture, texture_weight=float(rng.uniform(0.3, 0.8)),
                            sky=bool(rng.random() < 0.7))  # fmt: skip
        for T in street_trajectory(frames_per_scene, step_m=float(rng.uniform(2.0, 6.0)), seed=seed * 1000 + s):
            cam = Intrinsics(fx=f, fy=f, cx=float(rng.uniform(290, 350)), cy=float(rng.uniform(70, 120)),
                             width=WORK_SIZE[0], height=WORK_SIZE[1])  # fmt: skip
            tilt = np.eye(4)
            tilt[:3, :3] = cv2.Rodrigues(np.array([rng.normal(0, 0.03), 0.0, rng.normal(0, 0.02)]))[0]
            image, depth = scene.render(cam, T @ tilt)
            out.append(DepthExample(image, _clipped(depth)))
    return out


def open_room_examples(n_scenes: int = 40, views_per_scene: int = 6, seed: int = 0,
                       photos: list[U8] | None = None) -> list[object]:  # fmt: skip
    """Rendered rooms at 320×256 through the canonical lens, hand-held views (close looks at the table among
    them), textured as the streets."""
    from models.training.depth import DepthExample

    rng = np.random.default_rng(seed + 7)
    out: list[object] = []
    f = OPEN_CANONICAL_FX_PX
    for s in range(n_scenes):
        texture = _photo_texture(photos or [], rng, (150.0, 500.0))
        scene = RoomScene(seed=seed * 1000 + s, texture=texture, texture_weight=float(rng.uniform(0.3, 0.8)))
        for T in room_views(views_per_scene, seed=seed * 1000 + s):
            cam = Intrinsics(fx=f, fy=f, cx=float(rng.uniform(120, 200)), cy=float(rng.uniform(100, 156)),
                             width=320, height=256)  # fmt: skip
            image, depth = scene.render(cam, T)
            out.append(DepthExample(image, depth))
    return out


def tum_canonical_examples(root: Path, parity: int = 0) -> list[object]:
    """:func:`tum_examples` resized to the canonical focal length (metres unchanged)."""
    from models.training.depth import DepthExample

    seq = open_sequence(root)
    s = OPEN_CANONICAL_FX_PX / FramePreparer(seq.camera, seq.camera.size).camera_work.fx
    out: list[object] = []
    for e in tum_examples(root, parity):
        h, w = e.depth_m.shape  # type: ignore[attr-defined]
        size = (round(w * s), round(h * s))
        image = cv2.resize(e.image, size, interpolation=cv2.INTER_AREA)  # type: ignore[attr-defined]
        depth = cv2.resize(e.depth_m, size, interpolation=cv2.INTER_NEAREST)  # type: ignore[attr-defined]
        out.append(DepthExample(np.asarray(image, np.uint8), np.asarray(depth, np.float32)))
    return out


def train_open_depth(shared: Path, out_dir: Path, steps: int, seed: int = 0, threads: int = 2) -> Path:
    """The open set's depth network's recipe, on data whose licences allow any use, all seen through the
    canonical lens: rendered streets (cameras 1.0–2.2 m up, most under a sky) and rooms (the project's,
    Apache-2.0) with exact metric depth, their surfaces partly textured with photographs, and the even TUM
    fr1/xyz frames (CC BY 4.0) with their sensor depth as shape only. No KITTI frame."""
    from models.training.depth import DepthRecipe, SupervisedSet, train_depth

    recipe = DepthRecipe(steps=steps, seed=seed, threads=threads, clips_per_batch=0, standardise=_OPEN_STANDARDISE)
    tum = tum_canonical_examples(shared / "data" / "tum" / "fr1_xyz_f000-099")
    # the TUM training frames also texture the renders: photo texture must not tell a room from a street
    photos = [e.image for e in tum]  # type: ignore[attr-defined]
    sets = [
        SupervisedSet("streets", open_street_examples(seed=seed, photos=photos), 3, (WORK_SIZE[1], 448), 1.0,  # type: ignore[arg-type]
                      degrade=True),
        SupervisedSet("rooms", open_room_examples(seed=seed, photos=photos), 3, None, 1.0, degrade=True),  # type: ignore[arg-type]
        # shape only: TUM's metres would teach that a real photograph is a room (measured: kitti/06 read at
        # 0.12 × its depth); the renders give the metres
        SupervisedSet("tum", tum, 2, (256, 320), 1.0, scale_invariant=True),  # type: ignore[arg-type]
    ]  # fmt: skip
    train_depth([], sets, recipe, out_dir)
    return out_dir / "depth.pt"


def _work_frames(root: Path, last: int | None = None) -> list[U8]:
    seq = open_sequence(root)
    size = WORK_SIZE if seq.camera.width / seq.camera.height > 2.5 else seq.camera.size
    preparer = FramePreparer(seq.camera, size)
    out = []
    for frame in seq.frames():
        if last is not None and frame.index > last:
            break
        out.append(_grey(preparer.prepare(frame).image_work))
    return out


TEACHER_FB_PX = 1.0  # teacher flow is kept where its forward–backward inconsistency is below this


def teacher_flow(first: U8, second: U8, dis: DisFlow) -> NDArray[np.float32]:
    """(H,W,4) DIS forward then backward flow, NaN where that direction is not forward–backward consistent."""
    pair = dis.flow_pair(first, second)
    out = np.concatenate([pair.forward_hw2, pair.backward_hw2], -1).astype(np.float32)
    bad_fwd = fb_inconsistency_px(pair) >= TEACHER_FB_PX
    bad_bwd = fb_inconsistency_px(FlowPair(pair.backward_hw2, pair.forward_hw2)) >= TEACHER_FB_PX
    out[bad_fwd, :2] = np.nan
    out[bad_bwd, 2:] = np.nan
    return out


def real_flow_pairs(data: Path, teacher: bool = True) -> list[object]:
    """Consecutive frames of KITTI raw 0001, KITTI 06 (frames < 40) and TUM fr1 (grey, working size),
    with the DIS teacher flow (``teacher``)."""
    from models.training.flow import FlowPairExample

    sequences = [
        _work_frames(data / "kitti" / "raw_2011_09_26_drive_0001_sync"),
        _work_frames(data / "kitti" / "06_f0000-0050", last=KITTI_HELD_OUT_FROM - 1),
        _work_frames(data / "tum" / "fr1_xyz_f000-099"),
    ]
    dis = DisFlow("medium")
    return [
        FlowPairExample(a, b, teacher=teacher_flow(a, b, dis) if teacher else None)
        for frames in sequences
        for a, b in itertools.pairwise(frames)
    ]


def rendered_flow_pairs(n_scenes: int = 4, frames_per_scene: int = 16, seed: int = 1) -> list[object]:
    from dfvo_core.synthetic import flow_from_depth
    from models.training.flow import FlowPairExample

    rng = np.random.default_rng(seed)
    out: list[object] = []
    for s in range(n_scenes):
        scene = StreetScene(seed=seed * 1000 + s, ground_y=float(rng.uniform(1.5, 1.8)))
        cam = Intrinsics(fx=369.0, fy=367.0, cx=314.0, cy=95.0, width=WORK_SIZE[0], height=WORK_SIZE[1])
        poses = street_trajectory(frames_per_scene, step_m=float(rng.uniform(0.8, 1.6)), seed=seed * 1000 + s)
        renders = [scene.render(cam, T) for T in poses]
        for (a, da), (b, _), Ta, Tb in zip(renders, renders[1:], poses, poses[1:], strict=False):
            flow = flow_from_depth(da, cam.K, se3_inverse(Tb) @ Ta)
            out.append(FlowPairExample(a, b, flow))
    return out


def train_default_flow(shared: Path, out_dir: Path, steps: int, seed: int = 0, threads: int = 2) -> Path:
    """The committed flow model's recipe: real consecutive pairs (self-supervised, with the DIS teacher)
    + rendered pairs with exact flow."""
    from models.registry import KITTI_NC_DEPTH_FILE, ZOO_DIR
    from models.training.flow import FlowRecipe, encoder_state_from_onnx, train_flow

    data = shared / "data"
    recipe = FlowRecipe(steps=steps, seed=seed, threads=threads)
    encoder = encoder_state_from_onnx(ZOO_DIR / KITTI_NC_DEPTH_FILE)  # the shipped depth model's, frozen
    train_flow(real_flow_pairs(data), rendered_flow_pairs(seed=seed + 1), recipe, out_dir,  # type: ignore[arg-type]
               encoder)  # fmt: skip
    return out_dir / "flow.pt"


def export_open_depth(state: Path, out: Path, provenance: dict[str, str]) -> Path:
    """The open network's ONNX file: its licence, its canonical focal length, the standardisation it was
    trained with, and no camera heights, so that its metres are never confirmed (measured on kitti/07: they
    are 1.5× short, while the ground check against its renders' heights, 1.0–2.2 m ±25 %, called them metric)."""
    from models.training.export import OPEN_LICENCE, export_trained_depth

    return export_trained_depth(state, out, "dfvo-depth-open", provenance, licence=OPEN_LICENCE, focal_ratio=None,
                                canonical_fx_px=OPEN_CANONICAL_FX_PX, camera_height_m=None,
                                standardise=_OPEN_STANDARDISE)  # fmt: skip
