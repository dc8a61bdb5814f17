"""The CPU kind a result was computed on, as ``tables.json`` records it.

The stages are bit-identical run to run on one machine, but not across CPU kinds: OpenBLAS
(built for many CPUs) and numpy pick their SIMD kernels by the CPU they run on, and a sum
taken over wider lanes rounds its last bit differently. A closed-loop trajectory amplifies
such a bit into another run outcome now and then, so a table entry may differ by a run or
two between CPU kinds (README, "Reproducibility"). The compiled sparse kernel is not among
the causes: it is built with ``-ffp-contract=off`` and adds in scipy's order on every path,
so whether it is built is left out of the record too -- a checkout without it writes the
same ``tables.json`` byte for byte (``benchmarks.closed_loop`` compares with such a one).
"""

from __future__ import annotations

import functools
import platform
from pathlib import Path
from typing import Any

#: numpy's optional SIMD targets whose presence changes which of its kernels run.
_NUMPY_SIMD = ("AVX2", "FMA3", "AVX512F", "AVX512_SKX", "AVX512_ICL", "AVX512_SPR", "X86_V3")
_NUMPY_SIMD += ("X86_V4", "NEON", "ASIMD", "SVE", "VSX", "VX")


def _cpu_model() -> str:
    """``model name`` of ``/proc/cpuinfo`` (Linux), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _numpy_simd() -> list[str]:
    """The SIMD targets of :data:`_NUMPY_SIMD` numpy found on this CPU (numpy's own probe)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2
        try:
            from numpy.core._multiarray_umath import __cpu_features__ as features
        except ImportError:
            return []
    return [name for name in _NUMPY_SIMD if features.get(name)]


@functools.lru_cache(maxsize=1)
def cpu_kind() -> dict[str, Any]:
    """What decides the last bits of a result on this machine, read once a process.

    Returns
    -------
    dict
        ``cpu``: the CPU's model name; ``architecture``: e.g. ``x86_64``; ``numpy_simd``:
        the SIMD targets numpy dispatches to here (e.g. ``["AVX2", "FMA3", "X86_V3"]``, with
        ``AVX512F`` on an AVX-512 CPU); ``blas``: the BLAS libraries numpy and scipy load,
        each ``[internal_api, version, architecture]`` (OpenBLAS's kernel choice, e.g.
        ``Haswell`` or ``SkylakeX``: :func:`tmaze.models.spectra.numerics`).
    """
    from tmaze.models.spectra import numerics

    return {
        "cpu": _cpu_model(),
        "architecture": platform.machine(),
        "numpy_simd": _numpy_simd(),
        "blas": numerics()["blas"],
    }
