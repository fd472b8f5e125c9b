"""The orchestrator: launch, clock, chaos, record, report, the ``fleet`` CLI and the
Python API (:func:`run`, :func:`load_run`, :func:`run_sweep`; see :mod:`orchestrator.api`)."""

# first, before anything imports numpy: one BLAS kernel on every machine
import fleet_agents  # noqa: F401

# isort: split

from orchestrator.api import Run, Sweep, load_run, run, run_sweep

__all__ = ["Run", "Sweep", "load_run", "run", "run_sweep"]
