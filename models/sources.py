"""ONNX depth and flow sources: the CNN side of the ``DepthSource`` / ``FlowSource`` seam.

Pre- and post-processing follow each model's contract and, for the DF-VO networks, the reference
(README: CNN depth and flow): depth input resized to the feed size (LANCZOS), disparity turned into
depth and multiplied; flow inputs resized with ``align_corners=True`` bilinear sampling to a
multiple-of-32 size matching the aspect ratio, the finest flow upsampled back and rescaled to
working-resolution pixels. Each frame's flow features are computed once and reused for both
directions and for the next frame.
"""

from __future__ import annotations

import functools
import hashlib
from collections import OrderedDict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core.frames import PreparedFrame
from dfvo_core.types import FlowPair
from models.contract import ContractError, DepthOutput, DepthSpec, InputSpec, ModelKind, ResizeMode
from models.runtime import Runner, RuntimeOptions, open_model

__all__ = ["OnnxDepth", "OnnxFlow", "camera_scale", "network_size", "resize_align_corners"]

F32 = NDArray[np.float32]


def network_size(h: int, w: int) -> tuple[int, int]:
    """(th, tw): multiples of 32 around (h, w) whose ratio is closest to h/w (the reference's rule)."""
    hs = (32 * (h // 32), 32 * (h // 32) + 32)
    ws = (32 * (w // 32), 32 * (w // 32) + 32)
    pairs = [(th, tw) for th in hs for tw in ws if th > 0 and tw > 0]
    return min(pairs, key=lambda p: (abs(p[0] / p[1] - h / w), abs(p[0] - h) + abs(p[1] - w)))


def resize_align_corners(image: F32, width: int, height: int) -> F32:
    """Bilinear resize that maps corner pixel centres onto each other (``align_corners=True``)."""
    h, w = image.shape[:2]
    if (h, w) == (height, width):
        return image
    map_x, map_y = _align_corners_maps(h, w, width, height)
    return np.asarray(cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), np.float32)


@functools.lru_cache(maxsize=8)
def _align_corners_maps(h: int, w: int, width: int, height: int) -> tuple[F32, F32]:
    xs = np.linspace(0.0, w - 1.0, width, dtype=np.float32)
    ys = np.linspace(0.0, h - 1.0, height, dtype=np.float32)
    map_x, map_y = np.meshgrid(xs, ys)
    map_x.flags.writeable = map_y.flags.writeable = False  # shared between calls
    return map_x, map_y


def _to_tensor(image: NDArray[np.uint8], spec: InputSpec, width: int, height: int) -> F32:
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    rgb = image[:, :, ::-1] if spec.channel_order == "RGB" else image  # frames are BGR
    if (rgb.shape[1], rgb.shape[0]) == (width, height):
        # no resize (the working size is the network's): straight to planar, scaled in place
        x = np.empty((1, 3, height, width), np.float32)
        x[0] = rgb.transpose(2, 0, 1)
        x *= np.float32(spec.scale)
    else:
        hwc = np.ascontiguousarray(rgb, dtype=np.float32) * np.float32(spec.scale)
        if spec.resize is ResizeMode.BILINEAR_ALIGN_CORNERS:
            hwc = resize_align_corners(hwc, width, height)
        else:
            interp = cv2.INTER_LANCZOS4 if spec.resize is ResizeMode.LANCZOS else cv2.INTER_AREA
            hwc = np.asarray(cv2.resize(hwc, (width, height), interpolation=interp), np.float32)
        x = np.ascontiguousarray(hwc.transpose(2, 0, 1)[None])
    if any(spec.mean) or any(s != 1.0 for s in spec.std):  # (x − 0) / 1 is x exactly: skipped
        mean = np.asarray(spec.mean, np.float32).reshape(1, 3, 1, 1)
        x = np.asarray((x - mean) / np.asarray(spec.std, np.float32).reshape(1, 3, 1, 1), np.float32)
    return x


class OnnxDepth:
    """Depth from a ``depth`` model; returns depth at the feed size (the pipeline resizes it, nearest)."""

    name = "onnx-depth"

    def __init__(self, path: str | Path, options: RuntimeOptions | None = None) -> None:
        self.runner: Runner = open_model(path, options)
        if self.runner.contract.kind is not ModelKind.DEPTH:
            raise ContractError(
                f"{Path(path).name}: contract field 'kind' is wrong: need depth, got {self.runner.contract.kind}"
            )
        self.contract = self.runner.contract

    def depth(self, frame: PreparedFrame) -> F32 | None:
        spec = self.contract.input
        h0, w0 = h, w = frame.image_work.shape[:2]
        assert self.contract.depth is not None
        canonical = self.contract.depth.canonical_fx_px
        if canonical is not None:  # camera-aware: the image at the canonical focal length
            s = canonical / frame.camera_work.fx
            h, w = max(32, round(h0 * s)), max(32, round(w0 * s))
        width, height = (spec.width, spec.height) if spec.width and spec.height else network_size(h, w)[::-1]
        out = self.runner.run({self.runner.input_names[0]: _to_tensor(frame.image_work, spec, width, height)})[0]
        depth = disparity_to_depth(out[0, 0], self.contract.depth)
        if canonical is not None:
            # the feed size snaps to multiples of 32: the lens the network saw is the canonical one only
            # nearly, and its metres scale with that lens (geometric mean of the two axes' focal lengths)
            cam = frame.camera_work
            seen = float(np.sqrt(cam.fx * width / w0 * cam.fy * height / h0))
            if abs(seen - canonical) > 1e-6 * canonical:
                depth *= np.float32(seen / canonical)
        if self.contract.depth.focal_ratio is not None:  # camera-aware: metres of the canonical camera → this one's
            factor = np.float32(camera_scale(frame, self.contract.depth.focal_ratio))
            if factor != 1.0:
                depth *= factor
        return depth


def camera_scale(frame: PreparedFrame, focal_ratio: float) -> float:
    """What a camera-aware network's metres are multiplied by for this frame's camera: a lens longer than
    the canonical one (a larger fx / width) magnifies, so the network, which judges distance by apparent
    size, sees things nearer than they are, by the ratio of the two."""
    cam = frame.camera_work
    return (cam.fx / cam.width) / focal_ratio


def disparity_to_depth(raw: F32, spec: DepthSpec) -> F32:
    """Metric depth from the network output as the contract describes it (0 where undefined)."""
    raw = raw.astype(np.float32, copy=False)
    with np.errstate(divide="ignore"):
        if spec.output is DepthOutput.SIGMOID_DISPARITY:
            lo, hi = 1.0 / spec.max_depth_m, 1.0 / spec.min_depth_m
            depth = 1.0 / (lo + (hi - lo) * raw)
        elif spec.output is DepthOutput.INVERSE_DEPTH:
            depth = np.where(raw > 0, 1.0 / raw, 0.0)
        else:
            depth = raw
    return np.asarray(np.nan_to_num(depth * spec.multiplier, posinf=0.0), np.float32)


class OnnxFlow:
    """Forward and backward flow from a ``flow_features`` + ``flow_decoder`` pair (or a ``flow_pair``)."""

    name = "onnx-flow"

    def __init__(self, path: str | Path, options: RuntimeOptions | None = None, cache_size: int = 2) -> None:
        path = Path(path)
        self.runner = open_model(path, options)
        contract = self.runner.contract
        self.decoder: Runner | None = None
        if contract.kind is ModelKind.FLOW_FEATURES:
            assert contract.flow is not None and contract.flow.decoder_file
            self.decoder = open_model(path.with_name(contract.flow.decoder_file), options)
            if self.decoder.contract.kind is not ModelKind.FLOW_DECODER:
                raise ContractError(f"{contract.flow.decoder_file}: contract field 'kind' is wrong: need flow_decoder")
        elif contract.kind is not ModelKind.FLOW_PAIR:
            raise ContractError(f"{path.name}: contract field 'kind' is wrong: need a flow model, got {contract.kind}")
        self.contract = contract
        self._cache: OrderedDict[bytes, list[Any]] = OrderedDict()  # the runtime's own tensors
        self._cache_size = cache_size
        self.feature_runs = 0  # how often features were computed (tests and benchmarks read it)

    def _size(self, h: int, w: int) -> tuple[int, int]:
        spec = self.contract.input
        return (spec.height, spec.width) if spec.width and spec.height else network_size(h, w)

    def _features(self, image: NDArray[np.uint8], th: int, tw: int) -> tuple[bytes, list[Any]]:
        """(cache key, feature tensors) of one image."""
        key = hashlib.blake2b(image.tobytes(), digest_size=16).digest() + bytes(f"{image.shape}", "ascii")
        if key in self._cache:
            self._cache.move_to_end(key)
            return key, self._cache[key]
        x = _to_tensor(image, self.contract.input, tw, th)
        feats = self.runner.run_intermediate({self.runner.input_names[0]: x})
        self.feature_runs += 1
        self._cache[key] = feats
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return key, feats

    def flow_pair(self, image_ref: NDArray[np.uint8], image_cur: NDArray[np.uint8]) -> FlowPair:
        h, w = image_ref.shape[:2]
        th, tw = self._size(h, w)
        if self.decoder is None:
            spec = self.contract.input
            a, b = _to_tensor(image_ref, spec, tw, th), _to_tensor(image_cur, spec, tw, th)
            names = self.runner.input_names
            raw = self.runner.run({names[0]: np.concatenate([a, b]), names[1]: np.concatenate([b, a])})[0]
        else:
            (ref_key, ref), (_, cur) = self._features(image_ref, th, tw), self._features(image_cur, th, tw)
            assert self.decoder.contract.flow is not None
            first, second = self.decoder.contract.flow.decoder_inputs()
            names = self.decoder.input_names
            # one direction per run, fed straight from the cache: a batch of both would first copy
            # every cached tensor into a concatenation (~60 MB per frame for LiteFlowNet at 640×192)
            # and runs no faster on a CPU
            raw = np.concatenate([
                self.decoder.run(dict(zip(names, [one[i] for i in first] + [two[i] for i in second], strict=True)))[0]
                for one, two in ((ref, cur), (cur, ref))
            ])  # (2, 2, th/s, tw/s): forward, backward  # fmt: skip
            # the reference image has now served both of its pairs, (previous, ref) and (ref, current):
            # a stream needs only its latest image cached (~60 MB for LiteFlowNet at 640×192)
            self._cache.pop(ref_key, None)
        flow_spec = self.contract.flow
        assert flow_spec is not None
        fwd = self._to_working(raw[0], w, h, flow_spec.output_scale)
        bwd = self._to_working(raw[1], w, h, flow_spec.output_scale)
        return FlowPair(fwd, bwd)

    @staticmethod
    def _to_working(flow_2hw: F32, w: int, h: int, scale: float) -> F32:
        """Upsample (align_corners=True) to the working size and convert to working-resolution pixels."""
        fh, fw = flow_2hw.shape[1:]
        up = resize_align_corners(np.ascontiguousarray(flow_2hw.transpose(1, 2, 0), np.float32), w, h)
        up[..., 0] *= np.float32(scale * w / fw)
        up[..., 1] *= np.float32(scale * h / fh)
        return np.ascontiguousarray(up)
