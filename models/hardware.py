"""What this machine can run: its CPU (model, vector extensions, generation) and which fast inference
paths pay on it (BF16 through OpenVINO, INT8); :mod:`models.runtime` resolves a requested precision with
these answers, and every benchmark prints :func:`machine` beside its figures."""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any

__all__ = ["fast_path_support", "has_openvino", "int8_gains_nothing", "int8_path_support", "machine"]


def has_openvino() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


@functools.cache
def _cpu_fields() -> dict[str, str]:
    """Each field's first value in /proc/cpuinfo (the first processor's; empty where it cannot be read),
    read once."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return {}
    fields: dict[str, str] = {}
    for line in lines:
        name, _, value = line.partition(":")
        fields.setdefault(name.strip(), value.strip())
    return fields


def _cpuinfo() -> tuple[str, frozenset[str]]:
    """(model name, feature flags) of this machine's CPU (x86 ``flags``, ARM ``Features``)."""
    fields = _cpu_fields()
    return fields.get("model name", ""), frozenset((fields.get("flags") or fields.get("Features") or "").split())


def _cpu_generation() -> tuple[str, int, int]:
    """(vendor, family, model) of this machine's x86 CPU (``""``, 0, 0 where /proc/cpuinfo does not say)."""
    fields = _cpu_fields()

    def number(name: str) -> int:
        value = fields.get(name, "")
        return int(value) if value.isdigit() else 0

    return fields.get("vendor_id", ""), number("cpu family"), number("model")


def int8_gains_nothing() -> str | None:
    """Why INT8 is no faster than FP32 on this CPU though it has AVX2 (None: it pays, or it is unknown).

    AMD Zen and Zen+ (family 23, models below 0x30) execute 256-bit AVX2 as two 128-bit halves; there
    the shipped depth network ran at 1.09× its FP32 time in INT8 (`dfvo bench models`: 45.6 against 41.9 ms
    at 640×192), and `dfvo run` on KITTI 07 at 9.8 against 10.5 frames/s. Zen 2 and later have full-width
    units. An AVX2-only EPYC of unrecorded generation ran the INT8 depth at 0.74× of FP32 (README: "The
    fast path without BF16")."""
    flags = _cpuinfo()[1]
    if {"amx_int8", "avx512_vnni", "avx_vnni"} & flags:
        return None
    vendor, family, model = _cpu_generation()
    if vendor == "AuthenticAMD" and family == 23 and model < 0x30:
        return "AMD Zen/Zen+ runs AVX2 in 128-bit halves: INT8 measured no faster than FP32 there"
    return None


def machine() -> dict[str, Any]:
    """The CPU the figures were measured on: ``cpu`` (model name), ``cores`` and ``features`` (the vector
    extensions that change the inference paths); benchmarks print it beside every figure."""
    model, flags = _cpuinfo()
    wanted = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "avx_vnni", "amx_bf16", "amx_int8", "asimddp")
    return {"cpu": model or "unknown", "cores": os.cpu_count() or 1, "features": [f for f in wanted if f in flags]}


def fast_path_support() -> tuple[bool, str]:
    """(available, reason): BF16 through OpenVINO needs the package and avx512_bf16 or amx_bf16."""
    flags = _cpuinfo()[1]
    if "avx512_bf16" not in flags and "amx_bf16" not in flags:
        return False, "this CPU has no native BF16 (avx512_bf16 / amx_bf16)"
    if not has_openvino():
        return False, "the openvino package is not installed (pip install 'dfvo[fast]')"
    return True, "BF16 via OpenVINO (" + ("AMX" if "amx_bf16" in flags else "AVX-512 BF16") + ")"


def int8_path_support() -> tuple[bool, str]:
    """(worth it, reason): INT8 convolutions beat FP32 where the CPU has integer dot products or AVX2."""
    flags = _cpuinfo()[1]
    for flag, name in (("amx_int8", "AMX"), ("avx512_vnni", "AVX-512 VNNI"), ("avx_vnni", "AVX-VNNI"),
                       ("avx2", "AVX2"), ("asimddp", "ARM dot product")):  # fmt: skip
        if flag in flags:
            engine = "OpenVINO" if has_openvino() else "ONNX Runtime"
            return True, f"INT8 via {engine} ({name})"
    return False, "this CPU has neither native BF16 nor fast INT8 (AVX2, VNNI or ARM dot product)"
