"""What a run ran on: the interpreter, the packages and the BLAS kernel.

A fleet is chaotic enough that the last bits of a matrix product change whole
trajectories (``fleet_agents.reproducible``): the same config and seed give the same
record on the same software and BLAS kernel, and may not on others. So the orchestrator
writes this into the ``run_started`` event and ``summary.json`` copies it, and
``fleet compare`` warns when runs differ in it. It is the orchestrator's view: agents
started on other hosts may run other versions.
"""

from __future__ import annotations

import platform
from importlib import metadata
from typing import Any

__all__ = ["PACKAGES", "record_facts", "run_environment"]

PACKAGES = ("glider-fleet", "numpy", "scipy", "osqp", "eclipse-zenoh", "msgpack", "pydantic")
"""The distributions whose versions a record gives (null where one is not installed)."""


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _blas() -> list[dict[str, Any]]:
    """The BLAS libraries loaded in this process, as threadpoolctl finds them: the
    implementation, its version, the kernel it picked for this CPU, its threads."""
    import numpy  # noqa: F401  (its BLAS must be loaded to be seen)
    from threadpoolctl import threadpool_info

    return [
        {
            "library": str(lib.get("internal_api")),
            "version": lib.get("version"),
            "kernel": lib.get("architecture"),
            "threads": int(lib.get("num_threads") or 0),
        }
        for lib in threadpool_info()
        if lib.get("user_api") == "blas"
    ]


def run_environment() -> dict[str, Any]:
    """This process's environment as a record gives it (RECORDS.md, ``environment``)."""
    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "packages": {name: _version(name) for name in PACKAGES},
        "blas": _blas(),
    }


def record_facts(env: dict[str, Any]) -> dict[str, str]:
    """What of an environment can change a record, as text: the Python and package
    versions, and the BLAS kernels (the distinct library and kernel pairs: which
    libraries are loaded, and in which order, depends on what the program imported,
    not on the kernels)."""
    facts = {"python": str(env.get("python"))}
    for name, version in (env.get("packages") or {}).items():
        facts[name] = str(version)
    kernels = sorted({f"{b.get('library')} {b.get('kernel')}" for b in env.get("blas") or []})
    facts["BLAS kernel"] = ", ".join(kernels) or "none found"
    return facts
