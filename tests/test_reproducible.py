"""One BLAS kernel on every x86-64 machine (fleet_agents.reproducible): each case in a
fresh interpreter, since the kernel is chosen once, when numpy loads OpenBLAS."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from fleet_agents.reproducible import BLAS_CORE, cpu_flags

# the kernel OpenBLAS runs with, asked of numpy's own copy of it
_CORE = """
import ctypes, glob, os, numpy
libs = os.path.join(os.path.dirname(numpy.__file__), "..", "numpy.libs")
found = glob.glob(os.path.join(libs, "libscipy_openblas64_*.so"))
if not found:
    print("no-openblas")
else:
    get = ctypes.CDLL(found[0]).scipy_openblas_get_corename64_
    get.restype = ctypes.c_char_p
    print(get().decode())
"""

pytestmark = pytest.mark.skipif(
    "avx2" not in cpu_flags(),
    reason="the kernel is pinned on x86-64 Linux machines with AVX2 only",
)


def _core(first: str, **env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    out = subprocess.run(
        [sys.executable, "-c", first + _CORE],
        env={**clean, **env},
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout.strip()
    if out == "no-openblas":
        pytest.skip("this numpy has no bundled OpenBLAS to ask")
    return out


def test_importing_the_project_first_pins_the_kernel() -> None:
    for package in ("fleet_agents", "orchestrator"):
        assert _core(f"import {package}\n") == BLAS_CORE, package


def test_a_kernel_set_by_the_user_is_kept() -> None:
    assert _core("import fleet_agents\n", OPENBLAS_CORETYPE="Sandybridge") == "Sandybridge"


def test_after_numpy_the_machine_keeps_its_kernel() -> None:
    """Too late to act: the variable is left unset (the child fails if it is set)."""
    code = "import numpy, os, fleet_agents\nassert 'OPENBLAS_CORETYPE' not in os.environ\n"
    assert _core(code) != BLAS_CORE or "avx512f" not in cpu_flags()
