"""Child processes for real-process tests: own session, bounded, always killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import psutil


@contextmanager
def children() -> Iterator[list[subprocess.Popen[str]]]:
    """Yield a list to append started processes to; kill every one on exit."""
    procs: list[subprocess.Popen[str]] = []
    try:
        yield procs
    finally:
        for proc in procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def spawn(
    procs: list[subprocess.Popen[str]], module: str, args: Sequence[str]
) -> subprocess.Popen[str]:
    """Start ``python -m module args`` in its own process group, pipes on."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", RUST_LOG="error")
    proc = subprocess.Popen(
        [sys.executable, "-m", module, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env=env,
    )
    procs.append(proc)
    return proc


def alive(pids: Sequence[int]) -> list[int]:
    """The pids that still run: not gone and not a zombie (a pid may vanish between checks)."""
    out = []
    for pid in pids:
        try:
            if psutil.Process(pid).status() != psutil.STATUS_ZOMBIE:
                out.append(pid)
        except psutil.NoSuchProcess:
            pass
    return out
