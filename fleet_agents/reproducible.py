"""The same run, bit for bit, on every x86-64 machine: one BLAS kernel for all.

numpy's OpenBLAS picks its matrix kernels by the CPU it loads on, and kernels for
AVX-512 (SkylakeX and later) sum in another order than those for AVX2 (Haswell, Zen).
The controller's Gauss-Newton products differ in the last bits, and a fleet is chaotic
enough that they change whole trajectories: random schedule 4327 came to 1.182 m with
the AVX2 kernels and 0.857 m with the AVX-512 ones, and of four schedules tried no
telemetry file was the same. So before numpy is first imported this module asks
OpenBLAS for its Haswell kernels (``OPENBLAS_CORETYPE``) on an x86-64 machine that has
AVX2, unless the variable is already set. ``fleet_agents`` imports it first, and
``orchestrator`` imports ``fleet_agents`` first; a program that imported numpy before
runs with the machine's kernel.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["BLAS_CORE", "cpu_flags", "pin_blas_kernel"]

BLAS_CORE = "Haswell"
"""The OpenBLAS kernel asked for: AVX2, on every x86-64 CPU since 2013."""


def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags as Linux reports them (``avx2``, ``avx512f``, ...); empty
    where unknown. Only x86 CPUs report ``avx2``."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return frozenset(line.partition(":")[2].split())


def pin_blas_kernel() -> str | None:
    """Set ``OPENBLAS_CORETYPE`` if it can still act; returns the value in force (None
    where it is not set: another CPU, or numpy already loaded)."""
    if "OPENBLAS_CORETYPE" in os.environ:
        return os.environ["OPENBLAS_CORETYPE"]
    if "numpy" in sys.modules:
        return None
    if "avx2" not in cpu_flags():
        return None
    os.environ["OPENBLAS_CORETYPE"] = BLAS_CORE
    return BLAS_CORE


pin_blas_kernel()
