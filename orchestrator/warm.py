"""Children forked from a warm server instead of a new interpreter each.

The server is multiprocessing's forkserver: a fresh, single-threaded interpreter that
imports the given modules once (``preload``) and then forks one child per request. A
child starts with everything imported, sharing those pages with the server and its
siblings until it writes to them. The server is started with the environment the
children need at import time (one BLAS thread, few malloc arenas), and it dies with the
process that started it (its control pipe closes).

A child detaches into its own session (so a signal to its process group reaches nothing
else), takes the environment it is given and a process title (what ``ps`` shows: a
forked child would otherwise show the server's command line), writes its output to its
log file, and exits with the code of its entry point. :class:`WarmChild` is the
parent's handle on it, with the part of ``subprocess.Popen`` the supervisors use.

The forkserver is one per process: the first caller's ``preload`` is what it imports
(a later caller's modules are imported by its children on first use). Its children
hold its control pipe open too, so it exits once the starting process *and* every
child are gone; :func:`stop_server` stops it at once when the children are known gone
(the end of a run), so that nothing of a run outlives it.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import multiprocessing.context
import multiprocessing.forkserver
import os
import subprocess
import sys
import time
import types
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import setproctitle

from fleet_agents.errors import RunError

__all__ = ["WarmChild", "enter_child", "server_pid", "stop_server", "warm_context"]

_CONTEXT: multiprocessing.context.ForkServerContext | None = None


@contextlib.contextmanager
def _environment(values: Mapping[str, str]) -> Iterator[None]:
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextlib.contextmanager
def _main_hidden() -> Iterator[None]:
    """While a child is requested: multiprocessing tells every child to import the
    parent's ``__main__`` again (for functions defined there), which for ``fleet`` or
    ``python -m orchestrator.cli`` is the whole CLI (measured: 0.1 s of CPU and the
    pages of its imports per child, start-up of 100 agents 13.5 s). The entry points
    here live in modules the server has imported, so the child is told of none."""
    main = sys.modules["__main__"]
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        sys.modules["__main__"] = main


def warm_context(
    preload: Sequence[str], env: Mapping[str, str] | None = None
) -> multiprocessing.context.ForkServerContext:
    """The forkserver context, its server started (once per process) with ``preload``
    imported and ``env`` added to its environment."""
    global _CONTEXT
    if _CONTEXT is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(preload))
        with _environment(env or {}):
            multiprocessing.forkserver.ensure_running()
        _CONTEXT = ctx
    return _CONTEXT


def server_pid() -> int | None:
    """The forkserver's pid, if this process has started one."""
    pid = getattr(multiprocessing.forkserver._forkserver, "_forkserver_pid", None)
    return pid if isinstance(pid, int) else None


def stop_server() -> None:
    """Stop this process's forkserver and wait for it (no-op without one). Call it when
    every child has exited: the server waits for them (they hold its pipe open)."""
    global _CONTEXT
    server = multiprocessing.forkserver._forkserver
    stop = getattr(server, "_stop", None)  # CPython's, since 3.8 (its own tests use it)
    if _CONTEXT is not None and stop is not None:
        stop()
        _CONTEXT = None


def enter_child(log_file: str, env: Mapping[str, str] | None = None, title: str = "") -> None:
    """In a forked child: its own session, ``env`` added to its environment, the process
    title ``title``, stdin from /dev/null, stdout and stderr (Python's and the C
    libraries') to ``log_file``."""
    os.setsid()
    if title:  # before the environment changes (which can move it away from argv)
        setproctitle.setproctitle(title)
    if env:
        os.environ.update(env)
    fd = os.open(log_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    # line-buffered, as PYTHONUNBUFFERED makes a fresh interpreter's output
    sys.stdout = open(1, "w", encoding="utf-8", buffering=1, closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", encoding="utf-8", buffering=1, closefd=False)  # noqa: SIM115


def _child_main(
    entry: Callable[..., int], args: tuple[Any, ...], log_file: str, env: Any, title: str
) -> None:
    enter_child(log_file, env, title)
    code = 1
    try:
        code = entry(*args)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


class WarmChild:
    """A child forked from the warm server, running ``entry(*args)`` (a function of an
    importable module, not of ``__main__``, returning an exit code), in its own session
    once this returns."""

    def __init__(
        self,
        ctx: multiprocessing.context.ForkServerContext,
        entry: Callable[..., int],
        args: tuple[Any, ...],
        log_file: str,
        env: Mapping[str, str] | None = None,
        *,
        name: str = "child",
        title: str = "",
    ) -> None:
        self.name = name
        self._proc = ctx.Process(
            target=_child_main, args=(entry, args, log_file, dict(env or {}), title), daemon=False
        )
        with _main_hidden():
            self._proc.start()
        pid = self._proc.pid
        assert pid is not None
        self.pid: int = pid
        self._detached()

    def _detached(self, timeout: float = 10.0) -> None:
        """Wait until the child leads its own process group (a signal to the group must
        not miss it, nor reach the server's group)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if os.getpgid(self.pid) == self.pid:
                    return
            except ProcessLookupError:
                return  # already gone: poll() reports it
            if self.poll() is not None:
                return
            time.sleep(0.0005)
        raise RunError(f"{self.name}: the forked child did not start its session in {timeout} s")

    @property
    def returncode(self) -> int | None:
        code: int | None = self._proc.exitcode
        return code

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self._proc.exitcode is None:
            raise subprocess.TimeoutExpired(self.name, timeout or 0.0)
        return int(self._proc.exitcode)
