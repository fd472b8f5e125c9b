"""``fleet bench crash``: kill ``fleet run`` at random samples and count the rows lost.

One undisturbed run of the config is the reference. Then, ``kills`` times: ``fleet run``
starts the same config and seed in a fresh interpreter, as a user starts it; when its
``status.json`` reaches a random sample the orchestrator is killed with SIGKILL (the
agents, on the process engine, see their parent gone and exit on their own); then
``fleet summarize`` rebuilds the record from the journal. For each kill:

- ``seen``: the samples the status said were complete when the kill was sent;
- ``recovered``: the complete samples the rebuilt record says it has;
- ``rows_lost``: rows of ``telemetry.csv``, ``channel.csv`` and ``telemetry_v0.csv`` of
  the samples before ``seen`` that the reference has and the rebuilt record does not
  have byte for byte (the target: 0; lockstep records are deterministic, so any
  difference is a loss);
- ``partial_rows``: rows kept of the sample in progress (kept, not counted as lost);
- ``orphans``: processes of the run still alive 5 s after the kill.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fleet_agents.errors import RunError
from fleet_agents.process.agent import running

__all__ = ["FILES", "compare_records", "kill_and_recover", "run_crash_benchmark"]

FILES = ("telemetry.csv", "channel.csv", "telemetry_v0.csv")


def _fleet(*args: str, **kwargs: Any) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "orchestrator.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
        **kwargs,
    )


def _rows(path: Path) -> list[list[str]]:
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.reader(fh))[1:]


def compare_records(reference: Path, cut: Path, before: int) -> tuple[int, int]:
    """``(rows_lost, partial_rows)``: rows of samples ``< before`` in ``reference`` not
    in ``cut`` byte for byte, and rows of ``cut`` from sample ``before`` on."""
    lost = partial = 0
    for name in FILES:
        want = [r for r in _rows(reference / name) if int(r[0]) < before]
        got = _rows(cut / name)
        kept = {tuple(r) for r in got}
        lost += sum(1 for r in want if tuple(r) not in kept)
        partial += sum(1 for r in got if int(r[0]) >= before)
    return lost, partial


def _status_sample(run_dir: Path) -> int:
    try:
        return int(json.loads((run_dir / "status.json").read_text())["sample"])
    except (OSError, ValueError, KeyError):
        return -1


def _children(run_dir: Path) -> list[int]:
    """The pids of the run's agents and of the warm server they fork from, as its
    ``status.json`` names them (read before the kill)."""
    try:
        children = json.loads((run_dir / "status.json").read_text())["children"]
    except (OSError, ValueError, KeyError):
        return []
    return [int(pid) for pid in children.values()]


def kill_and_recover(
    config: Path,
    run_dir: Path,
    at_sample: int,
    overrides: tuple[str, ...] = (),
    jitter_s: float = 0.0,
) -> dict[str, Any]:
    """Start ``fleet run``, SIGKILL it ``jitter_s`` after ``status.json`` says
    ``at_sample`` samples are complete (so the kill falls anywhere in a sample), wait
    for its processes to go, run ``fleet summarize``."""
    sets = [a for o in overrides for a in ("--set", o)]
    proc = _fleet("run", str(config), "--out", str(run_dir), *sets)
    deadline = time.monotonic() + 120.0
    seen = -1
    while (seen := _status_sample(run_dir)) < at_sample:
        if proc.poll() is not None:
            err = proc.stderr.read().decode(errors="replace")[-400:] if proc.stderr else ""
            raise RunError(f"fleet run ended before sample {at_sample}: {err}")
        if time.monotonic() > deadline:
            proc.kill()
            raise RunError(f"fleet run did not reach sample {at_sample} in 120 s")
        time.sleep(0.002)
    time.sleep(jitter_s)
    seen = _status_sample(run_dir)
    children = _children(run_dir)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    t_kill = time.monotonic()
    while [p for p in children if running(p)] and time.monotonic() - t_kill < 5.0:
        time.sleep(0.05)
    orphans = [p for p in children if running(p)]
    for pid in orphans:  # reported, and not left behind
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    summarize = _fleet("summarize", str(run_dir))
    _, stderr = summarize.communicate(timeout=120)
    if summarize.returncode != 0:
        raise RunError(f"fleet summarize failed: {stderr.decode(errors='replace')[-400:]}")
    summary = json.loads((run_dir / "summary.json").read_text())
    return {
        "at_sample": at_sample,
        "seen": seen,
        "recovered": summary["samples_completed"],
        "orphans": len(orphans),
        "cut": bool(summary.get("cut")),
    }


def run_crash_benchmark(
    config: Path,
    kills: int = 20,
    seed: int = 0,
    overrides: tuple[str, ...] = (),
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Kill ``fleet run`` ``kills`` times at random samples; the report of every kill."""
    rng = random.Random(seed)
    with tempfile.TemporaryDirectory(prefix="fleet-crash-") as tmp:
        root = Path(tmp)
        reference = root / "reference"
        sets = [a for o in overrides for a in ("--set", o)]
        ref = _fleet("run", str(config), "--out", str(reference), *sets)
        _, err = ref.communicate(timeout=600)
        if ref.returncode != 0:
            raise RunError(f"the reference run failed: {err.decode(errors='replace')[-400:]}")
        samples = json.loads((reference / "summary.json").read_text())["samples"]
        rows = []
        for i in range(kills):
            at = rng.randrange(1, samples - 1)
            run_dir = root / f"kill-{i}"
            row = kill_and_recover(config, run_dir, at, overrides, rng.uniform(0.0, 0.02))
            row["rows_lost"], row["partial_rows"] = compare_records(reference, run_dir, row["seen"])
            rows.append(row)
            log(
                f"kill {i + 1}/{kills} at sample {row['seen']}: recovered {row['recovered']}, "
                f"rows lost {row['rows_lost']}, orphans {row['orphans']}"
            )
    return {
        "config": str(config),
        "overrides": list(overrides),
        "kills": rows,
        "rows_lost": sum(r["rows_lost"] for r in rows),
        "orphans": sum(r["orphans"] for r in rows),
    }
