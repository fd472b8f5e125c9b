"""The orchestrator: launch, clock, chaos, record, report, the ``fleet`` CLI and the
Python API (:func:`run`, :func:`load_run`, :func:`run_sweep`; see :mod:`orchestrator.api`)."""

from orchestrator.api import Run, Sweep, load_run, run, run_sweep

__all__ = ["Run", "Sweep", "load_run", "run", "run_sweep"]
