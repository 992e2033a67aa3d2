"""Which fast inference path pays on which CPU (``models.hardware``): the CPU is pinned by monkeypatches,
so these run the same on any machine, and need no torch."""

from __future__ import annotations

import pytest

from models.runtime import Precision, resolve_precision


def test_fast_stays_exact_where_int8_measured_no_faster(monkeypatch: pytest.MonkeyPatch) -> None:
    """AMD Zen/Zen+ (AVX2 in 128-bit halves): INT8 measured no faster than FP32, so fast runs exact and says
    why; int8 asked for by name still runs; Zen 2 and Intel AVX2 take INT8, and VNNI always does."""
    import models.hardware as hardware
    import models.runtime as runtime

    monkeypatch.setattr(runtime, "fast_path_support", lambda: (False, "no BF16 (test)"))
    monkeypatch.setattr(runtime, "int8_path_support", lambda: (True, "INT8 (test)"))
    monkeypatch.setattr(hardware, "_cpuinfo", lambda: ("AMD EPYC", frozenset({"avx2"})))
    for cpu, expected in ((("AuthenticAMD", 23, 1), Precision.EXACT), (("AuthenticAMD", 23, 0x18), Precision.EXACT),
                          (("AuthenticAMD", 23, 0x31), Precision.INT8), (("AuthenticAMD", 25, 1), Precision.INT8),
                          (("GenuineIntel", 6, 85), Precision.INT8), (("", 0, 0), Precision.INT8)):  # fmt: skip
        monkeypatch.setattr(hardware, "_cpu_generation", lambda cpu=cpu: cpu)
        resolved, why = resolve_precision("fast")
        assert resolved is expected, cpu
        assert (resolved is Precision.EXACT) == ("no faster than FP32" in why)
        assert resolve_precision("int8")[0] is Precision.INT8
    monkeypatch.setattr(hardware, "_cpu_generation", lambda: ("AuthenticAMD", 23, 1))
    monkeypatch.setattr(hardware, "_cpuinfo", lambda: ("AMD EPYC", frozenset({"avx2", "avx_vnni"})))
    assert resolve_precision("auto")[0] is Precision.INT8
