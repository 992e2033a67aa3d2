"""Parity of the PyTorch definitions with the stored reference vectors (random weights, real images).

The stored vectors are one float32 evaluation on one CPU, not exact values, and with random weights the
networks amplify rounding (LiteFlowNet's level 1 by about 10⁴: float32 there is ~6e-4 from exact), so
each tensor's tolerance follows from its own noise. Per stored tensor, distances relative to its max:

- ``ρ``, float32 rounding: the largest distance of this CPU's float32 evaluations (LiteFlowNet: the
  reference computation and the reuse path) from the definitions in float64 (exact at this scale);
- ``ς``, float16 storage: the generator rounded the parameters to float16 before computing the vectors,
  the buffers (BatchNorm running statistics) only when storing them. (monodepth2's stored features equal
  an evaluation with the stored statistics up to a per-channel affine map, and the statistics that map
  implies lie within ½ float16 ulp of the stored ones.) ``ς`` is the float64 distance made by moving
  every buffer to a uniform random point of its float16 rounding interval: one seeded draw of what the
  unknown true statistics do; 0 without buffers (LiteFlowNet, which AVX-512 kernels reproduce exactly).

Both measure the network's sensitivity without looking at the stored vectors, so a wrong weight or
definition does not widen its own tolerance (the distance of the float64 evaluation from the stored
vectors would: it contains the error being checked, so it cannot be the floor). The noise floor is
``ρ + ς``, the bound ``max(ROUNDING_FLOOR, MARGIN·(ρ + ς))``. Why ``MARGIN = 4``: with ``x`` the float64
evaluation, ``y`` a float32 one and ``s`` the stored vectors, ``|y − s| ≤ |y − x| + |x − s| ≤ ρ + d``,
where ``d = |x − s|`` is the stored vectors' own error (the generator's float32 rounding plus the true
storage rounding). So every evaluation passes wherever ``d ≤ 3·(ρ + ς)``: the stored vectors may be 3×
farther from exact than this CPU's floor, for kernels more accurate than the generator's and a draw of
``ς`` smaller than the true one (measured: ρ at level 1 is 6.2e-4 to 2.1e-3 across AVX-512, AVX2 and
non-oneDNN kernels, the generator's being the smallest; ``d/ς`` is at most 2.1 over 10 draws), while a
typical evaluation lands near ``ρ + d ≈ 2·(ρ + ς)``, a factor 2 inside the bound. An error in the network
fails once it moves an output by more than about 3 floors. ``ROUNDING_FLOOR`` (2⁻²⁰, 8 float32 ulps of the
largest value) only keeps a floor of a few ulps from giving a bound below float32 resolution.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from models.export.liteflownet import LiteFlowNet
from models.export.monodepth2 import Monodepth2

__all__ = [
    "MARGIN",
    "ROUNDING_FLOOR",
    "ParityCheck",
    "Perturb",
    "check_liteflownet",
    "check_monodepth2",
    "load_npz_state",
    "relative_error",
    "verify_reference",
]

MARGIN = 4.0
ROUNDING_FLOOR = 2.0**-20

Perturb = Callable[[nn.Module], None]
"""Changes a loaded network in place before it is evaluated (the check of the check)."""


def load_npz_state(module: nn.Module, path: Path) -> None:
    """Load a state dict stored as .npz (float16 parameters are cast to float32), strictly."""
    data = np.load(path)
    state = {
        k: torch.from_numpy(data[k].astype(np.float32) if data[k].dtype.kind == "f" else data[k]) for k in data.files
    }
    module.load_state_dict(state, strict=True)


def relative_error(output: np.ndarray, reference: np.ndarray, scale: np.ndarray | None = None) -> float:
    """max |output − reference| / max |scale| (``scale`` defaults to ``reference``)."""
    scale = reference if scale is None else scale
    return float(np.abs(output - reference).max() / max(float(np.abs(scale).max()), 1e-12))


@dataclass(frozen=True)
class ParityCheck:
    """One network against its stored vectors: per evaluation (the definitions in float32 the reference's
    way, other float32 paths, the definitions in float64) the relative error of every stored tensor, and
    per tensor the noise floor ``ρ + ς`` (module docstring)."""

    errors: dict[str, dict[str, float]]
    floors: dict[str, float]

    @property
    def bounds(self) -> dict[str, float]:
        """Per tensor ``max(ROUNDING_FLOOR, MARGIN · noise floor)``, which every evaluation must meet."""
        return {t: max(ROUNDING_FLOOR, MARGIN * floor) for t, floor in self.floors.items()}

    def failures(self) -> list[str]:
        """One line per (evaluation, tensor) whose error exceeds its bound (NaN fails)."""
        bounds = self.bounds
        return [
            f"{evaluation} {t}: relative error {err:.2e} > bound {bounds[t]:.2e} (noise floor {self.floors[t]:.2e})"
            for evaluation, errs in self.errors.items()
            for t, err in errs.items()
            if not err <= bounds[t]
        ]


def _float16_storage_sample(module: nn.Module, seed: int = 0) -> bool:
    """Move every floating buffer of the state to a uniform random point of its float16 rounding interval
    (±½ ulp), in place; whether there was any."""
    rng = np.random.default_rng(seed)
    params = {id(p) for p in module.parameters()}
    buffers = [v for v in module.state_dict(keep_vars=True).values() if id(v) not in params and v.is_floating_point()]
    for buf in buffers:
        ulp = np.abs(np.spacing(buf.numpy().astype(np.float16))).astype(np.float64)
        buf.add_(torch.from_numpy(rng.uniform(-0.5, 0.5, buf.shape) * ulp).to(buf.dtype))
    return bool(buffers)


def _check(
    model: nn.Module,
    runs: Mapping[str, Callable[[torch.dtype], list[Tensor]]],
    stored: Mapping[str, np.ndarray],
    names: list[str],
) -> ParityCheck:
    """Evaluate ``runs`` (evaluation name → outputs, in ``names`` order, for inputs of a dtype; the first is the
    reference computation) in float32, the first also in float64 (as ``<first>_float64``) and, where the state
    has buffers, in float64 with them at a sample of their float16 storage; ``model`` is converted in place."""
    with torch.no_grad():
        float32 = {key: run(torch.float32) for key, run in runs.items()}
        first = next(iter(runs))
        model.double()
        exact = runs[first](torch.float64)
        storage = runs[first](torch.float64) if _float16_storage_sample(model) else exact

    def distances(outputs: list[Tensor], reference: list[np.ndarray]) -> dict[str, float]:
        pairs = zip(names, outputs, reference, strict=True)
        return {n: relative_error(o.numpy(), r, stored[n]) for n, o, r in pairs}

    values, exact_np = [stored[n] for n in names], [x.numpy() for x in exact]
    errors = {key: distances(out, values) for key, out in float32.items()}
    errors[f"{first}_float64"] = distances(exact, values)
    rounding = [distances(out, exact_np) for out in float32.values()]
    floors = {n: max(r[n] for r in rounding) + s for n, s in distances(storage, exact_np).items()}
    return ParityCheck(errors, floors)


def check_liteflownet(folder: Path, perturb: Perturb | None = None) -> ParityCheck:
    """LiteFlowNet's flows of levels 1–5: ``liteflownet`` (the reference's computation) and
    ``liteflownet_reuse_path`` (what the exported graphs compute: per-image terms reused, summation in
    another order), both in float32, and ``liteflownet_float64``."""
    net = LiteFlowNet().eval()
    load_npz_state(net, folder / "liteflownet_random_state.npz")
    if perturb is not None:
        perturb(net)
    io = np.load(folder / "liteflownet_io.npz")
    first, second = torch.from_numpy(io["first"]), torch.from_numpy(io["second"])
    runs = {
        "liteflownet": lambda dtype: net.forward_reference(first.to(dtype), second.to(dtype)),
        "liteflownet_reuse_path": lambda dtype: net(first.to(dtype), second.to(dtype)),
    }
    return _check(net, runs, io, [f"flow_level{k}" for k in range(1, 6)])


def check_monodepth2(folder: Path, perturb: Perturb | None = None) -> ParityCheck:
    """monodepth2's encoder features 0–4 and disparities of scales 0–3: ``monodepth2`` (float32) and
    ``monodepth2_float64``; ``perturb`` gets the ``Monodepth2`` module (``encoder``, ``decoder``)."""
    model = Monodepth2().eval()
    load_npz_state(model.encoder, folder / "monodepth2_encoder_random_state.npz")
    load_npz_state(model.decoder, folder / "monodepth2_decoder_random_state.npz")
    if perturb is not None:
        perturb(model)
    io = np.load(folder / "monodepth2_io.npz")
    image = torch.from_numpy(io["image"])

    def outputs(dtype: torch.dtype) -> list[Tensor]:
        feats = model.encoder(image.to(dtype))
        return [*feats, *model.decoder(feats)]

    names = [*(f"feature{k}" for k in range(5)), *(f"disp_scale{k}" for k in range(4))]
    return _check(model, {"monodepth2": outputs}, io, names)


def verify_reference(folder: Path) -> dict[str, Any]:
    """Both networks against the stored vectors: the relative error of the output DF-VO uses (LiteFlowNet
    level 1, monodepth2 scale-0 disparity); in ``details`` every stored tensor per evaluation (LiteFlowNet's
    reference computation, its reuse path, and the definitions of both in float64); per network and tensor the
    noise floor (``floors``) and the bound every evaluation must meet (``bounds``); ``failures``, one line per
    error over its bound, and ``passed`` (none)."""
    checks = {"liteflownet": check_liteflownet(folder), "monodepth2": check_monodepth2(folder)}
    failures = [line for check in checks.values() for line in check.failures()]
    return {
        "liteflownet": checks["liteflownet"].errors["liteflownet"]["flow_level1"],
        "monodepth2": checks["monodepth2"].errors["monodepth2"]["disp_scale0"],
        "details": {key: errs for check in checks.values() for key, errs in check.errors.items()},
        "floors": {net: check.floors for net, check in checks.items()},
        "bounds": {net: check.bounds for net, check in checks.items()},
        "failures": failures,
        "passed": not failures,
    }
