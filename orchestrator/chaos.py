"""Chaos scenarios: break a running fleet on purpose and check that it survives.

A :class:`Scenario` is a config (overrides of ``configs/paper.yaml`` by default) plus
actions on the processes at given samples (SIGKILL, SIGSTOP, SIGCONT, or any callable).
:func:`run_scenario` runs it as ``fleet run`` in a subprocess, acting when the
orchestrator's ``status.json`` reports the sample (a handshake, not a sleep), and
:func:`check_invariants` reads the record and lists every violation of:

- no survivor follows a vehicle it holds faulty, nor a dead vehicle for more than
  p + 2 samples (p of silence, one to hear the claim, one to act);
- all survivors agree on one hierarchy at the end;
- the survivors' formation error is under a threshold over the last 10 samples;
- only the processes the scenario killed died (no unhandled exception);
- every live vehicle is in the telemetry at every sample.

``fleet bench chaos`` runs the standard scenarios over several seeds and prints the
table: scenario, seeds, passed, detection delay, time to re-form, minimum separation of
the vehicles in the plane, and false substitutions (of a vehicle no fault touched).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet_agents.config import RunConfig, load_config
from fleet_agents.errors import ConfigError
from fleet_agents.wire.messages import OUT_OF_PLANE
from orchestrator.record import parse_removed

__all__ = [
    "PAPER",
    "Scenario",
    "check_invariants",
    "run_chaos_benchmark",
    "run_scenario",
    "scenario_config",
    "standard_scenarios",
]

Action = Callable[[dict[str, Any]], None]

PAPER = Path(__file__).resolve().parent.parent / "configs" / "paper.yaml"
"""The project's ``configs/paper.yaml``, found from this package, not the working
directory."""


def signal_vehicle(vehicle: int, sig: signal.Signals) -> Action:
    """An action sending ``sig`` to vehicle ``vehicle``'s agent process."""

    def act(status: dict[str, Any]) -> None:
        os.kill(status["children"][f"agent-{vehicle}"], sig)

    return act


@dataclass
class Scenario:
    name: str
    sets: list[str] = field(default_factory=list)
    actions: list[tuple[int, Action]] = field(default_factory=list)
    dead: set[int] = field(default_factory=set)
    gaps: set[int] = field(default_factory=set)
    error_m: float = 1.0
    expect_substitutions: int | None = None
    touched: set[int] | None = None
    """Vehicles a fault acts on (None: those dead or with gaps); the others' substitution
    is a false one."""

    def faulted(self) -> set[int]:
        return self.dead | self.gaps if self.touched is None else self.touched


def _broken_modem(vehicle: int, mode: str, name: str, samples: int | None = None) -> Scenario:
    """``vehicle``'s modem ``mode`` (dead, mute or deaf) for samples 20-49: it is
    substituted, then re-admitted."""
    sets = [
        f"faults=[{{vehicle: {vehicle}, at_sample: 20, kind: modem, mode: {mode}, duration: 30}}]"
    ]
    if samples is not None:
        sets.append(f"run.samples={samples}")
    return Scenario(name, sets=sets, expect_substitutions=1, touched={vehicle})


def standard_scenarios() -> list[Scenario]:
    """Eighteen scenarios on the paper's fleet (p = 5): the first eight of the chaos
    suite, and one per failure class of communication faults found since (one-way link,
    partitions with V1 alone and in three ways, a dead, a mute and a deaf modem, long
    bursty loss, a stop
    in real time, the paper's actuator fault with its re-formation across the wedge, a
    kill under loss)."""
    kill = signal.SIGKILL
    return [
        Scenario(
            "kill -9 a follower (V5)",
            actions=[(20, signal_vehicle(5, kill))],
            dead={5},
            expect_substitutions=1,
        ),
        Scenario(
            "kill -9 the formation leader (V1)",
            actions=[(20, signal_vehicle(1, kill))],
            dead={1},
            expect_substitutions=1,
        ),
        Scenario(
            "SIGSTOP V3 > p samples, then SIGCONT",
            actions=[
                (20, signal_vehicle(3, signal.SIGSTOP)),
                (40, signal_vehicle(3, signal.SIGCONT)),
            ],
            gaps={3},
            expect_substitutions=1,
        ),
        Scenario(
            "link V1->V2 blackout < p samples",
            sets=["chaos=[{kind: drop_link, start_s: 20, end_s: 23, src: 1, dst: 2}]"],
            expect_substitutions=0,
        ),
        Scenario(
            "partition {1,2} | {3,4,5}, then heal",
            sets=["chaos=[{kind: partition, start_s: 20, end_s: 40, groups: [[1, 2], [3, 4, 5]]}]"],
            touched={1, 2},
        ),
        Scenario(
            "Gilbert-Elliott 30% loss, mean burst 2 < p",
            sets=["channel.loss={kind: gilbert_elliott, loss_rate: 0.3, mean_burst: 2.0}"],
            error_m=1.5,
            expect_substitutions=0,
        ),
        Scenario(
            "corrupted, truncated, extended and replayed packets",
            sets=[
                "chaos=[{kind: corrupt, start_s: 10, end_s: 60, probability: 0.2, "
                "mode: any}, {kind: duplicate, start_s: 10, end_s: 60, "
                "probability: 0.5}]"
            ],
            error_m=1.5,
            expect_substitutions=0,
        ),
        Scenario(
            "two faults in a row: V1, then its substitute V2",
            sets=["run.samples=130"],
            actions=[(20, signal_vehicle(1, kill)), (40, signal_vehicle(2, kill))],
            dead={1, 2},
            expect_substitutions=2,
        ),
        Scenario(
            "one-way link: V4 cannot hear its leader V2 for 40 samples",
            sets=["chaos=[{kind: drop_link, start_s: 20, end_s: 60, src: 2, dst: 4}]"],
            expect_substitutions=0,
            touched={2, 4},
        ),
        Scenario(
            "partition {1} | {2,3,4,5} (V1 alone), then heal",
            sets=["chaos=[{kind: partition, start_s: 20, end_s: 40, groups: [[1], [2, 3, 4, 5]]}]"],
            error_m=3.0,
            touched={1},
        ),
        Scenario(
            "3-way partition {1,2} | {3,4} | {5}, then heal",
            sets=[
                "chaos=[{kind: partition, start_s: 20, end_s: 40, groups: [[1, 2], [3, 4], [5]]}]"
            ],
            expect_substitutions=0,  # no majority anywhere: everyone steps down
            touched={1, 2, 3, 4, 5},
        ),
        _broken_modem(3, "dead", "dead modem on V3 for 30 samples"),
        # 120 samples: two re-formations across the wedge at the speed bound
        _broken_modem(
            2,
            "mute",
            "mute modem on V2 for 30 samples (it hears, nobody hears it), 120 samples",
            samples=120,
        ),
        _broken_modem(
            4,
            "deaf",
            "deaf modem on V4 for 30 samples (it is heard, it hears nobody), 120 samples",
            samples=120,
        ),
        Scenario(
            "Gilbert-Elliott 40% loss, mean burst 3, 150 samples",
            sets=[
                "channel.loss={kind: gilbert_elliott, loss_rate: 0.4, mean_burst: 3.0}",
                "run.samples=150",
            ],
            error_m=1.5,
            expect_substitutions=0,
            touched=set(),
        ),
        Scenario(
            "real time: SIGSTOP V3 for 2 s, then SIGCONT",
            sets=["run.clock=realtime", "run.time_scale=10", "run.samples=100"],
            actions=[
                (20, signal_vehicle(3, signal.SIGSTOP)),
                (40, signal_vehicle(3, signal.SIGCONT)),
            ],
            gaps={3},
            error_m=1.5,
        ),
        Scenario(
            "the paper's fault: V2's actuator, V4 takes its slot, V5 crosses",
            sets=[
                "faults=[{vehicle: 2, at_sample: 75, kind: actuator, channel: w, mode: bias, "
                "value: 0.06, recoverable: false}]",
                "run.samples=150",
            ],
            error_m=1.5,
            expect_substitutions=1,
            touched={2},
        ),
        Scenario(
            "kill -9 V3 under 30% bursty loss",
            sets=[
                "channel.loss={kind: gilbert_elliott, loss_rate: 0.3, mean_burst: 2.0}",
                "run.samples=120",
            ],
            actions=[(20, signal_vehicle(3, kill))],
            dead={3},
            error_m=1.5,
            expect_substitutions=1,
        ),
    ]


def _status(run_dir: Path) -> dict[str, Any]:
    try:
        data: dict[str, Any] = json.loads((run_dir / "status.json").read_text())
        return data
    except (OSError, ValueError):
        return {}


def run_scenario(
    scenario: Scenario,
    run_dir: Path,
    *,
    seed: int | None = None,
    config: str | Path = PAPER,
    cwd: Path | None = None,
    timeout: float = 180.0,
) -> tuple[dict[str, Any], str]:
    """Run ``scenario`` into ``run_dir``; returns (summary, orchestrator output).

    The scheduled vehicle faults of the config are cleared (the scenario brings its own),
    the engine is the process engine (the actions signal processes), the lockstep tick
    timeout is 1 s and the run 90 samples unless the scenario says
    otherwise. Raises ``RuntimeError`` if the run fails or an action could not run.
    """
    args = [
        "run",
        str(config),
        "--out",
        str(run_dir),
        "--set",
        "faults=[]",
        "--set",
        "run.engine=process",
        "--set",
        "run.tick_timeout_s=1.0",
        "--set",
        "run.samples=90",
    ]
    if seed is not None:
        args += ["--set", f"run.seed={seed}"]
    for item in scenario.sets:
        args += ["--set", item]
    proc = subprocess.Popen(
        [sys.executable, "-m", "orchestrator.cli", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    pending = sorted(scenario.actions, key=lambda a: a[0])
    try:
        deadline = time.monotonic() + timeout
        while pending and time.monotonic() < deadline and proc.poll() is None:
            status = _status(run_dir)
            if status.get("state") == "running" and status.get("sample", -1) >= pending[0][0]:
                pending.pop(0)[1](status)
                continue
            time.sleep(0.02)  # polls the orchestrator's status file
        out, _ = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if proc.returncode != 0:
        raise RuntimeError(f"{scenario.name}: the run failed ({proc.returncode}):\n{out[-3000:]}")
    if pending:
        raise RuntimeError(f"{scenario.name}: the run ended before every action ran")
    summary: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    return summary, out


def read_telemetry(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "telemetry.csv").open() as fh:
        return list(csv.DictReader(fh))


def removed_of(row: dict[str, str]) -> set[int]:
    """The vehicles a telemetry row's agent holds out (its ``removed`` cell)."""
    return set(parse_removed(row["removed"]))


OUT_OF_PLANE_CODES = {str(int(s)) for s in OUT_OF_PLANE}  # the telemetry's fault column


def check_invariants(
    run_dir: Path, summary: dict[str, Any], scenario: Scenario, horizon: int = 5
) -> list[str]:
    """Every violation of the invariants (see the module docstring); empty if none."""
    problems: list[str] = []
    rows = read_telemetry(run_dir)
    if not rows:
        return ["no telemetry"]
    samples = sorted({int(r["sample"]) for r in rows})
    last = samples[-1]
    for r in rows:
        if int(r["followed"]) in removed_of(r):
            problems.append(
                f"V{r['vehicle']} follows V{r['followed']}, which it holds faulty "
                f"(sample {r['sample']})"
            )
            break
    for d in scenario.dead:
        seen = [int(r["sample"]) for r in rows if int(r["vehicle"]) == d]
        died = max(seen) + 1 if seen else 0
        late = [
            r for r in rows if int(r["followed"]) == d and int(r["sample"]) > died + horizon + 2
        ]
        if late:
            problems.append(
                f"V{late[0]['vehicle']} still follows dead V{d} at sample {late[0]['sample']}"
            )
    final = [r for r in rows if int(r["sample"]) == last and r["fault"] not in OUT_OF_PLANE_CODES]
    if len({parse_removed(r["removed"]) for r in final}) != 1:
        problems.append(f"no agreement at the end: {[r['removed'] for r in final]}")
    tail = [
        float(r["err_xy"])
        for r in rows
        if int(r["sample"]) > last - 10
        and r["fault"] not in OUT_OF_PLANE_CODES
        and r["err_xy"] != ""
    ]
    if not tail or max(tail) >= scenario.error_m:
        problems.append(
            f"formation error over the last 10 samples {max(tail, default=None)} "
            f">= {scenario.error_m} m"
        )
    crashed = {c["vehicle"] for c in summary["crashed"]}
    if crashed != scenario.dead or any(
        c["exit_code"] != -signal.SIGKILL for c in summary["crashed"]
    ):
        problems.append(f"processes died that should not have: {summary['crashed']}")
    have = {(int(r["sample"]), int(r["vehicle"])) for r in rows}
    vehicles = {int(r["vehicle"]) for r in rows}
    for v in sorted(vehicles - scenario.dead - scenario.gaps):
        missing = [k for k in samples if (k, v) not in have]
        if missing:
            problems.append(f"V{v} missing from the telemetry at {len(missing)} samples")
    expected = scenario.expect_substitutions
    if expected is not None and len(summary["substitutions"]) != expected:
        problems.append(f"expected {expected} substitutions, got {summary['substitutions']}")
    return problems


SCENARIO_FLEET = 5
"""The fleet size the standard scenarios are written for (their kills, partitions and
links name V1-V5)."""


def scenario_config(path: str | Path) -> tuple[Path, RunConfig]:
    """``path`` as an absolute path (the runs are subprocesses and may not share the
    caller's directory) and its config, checked to be valid and of the paper's fleet
    size; raises :class:`ConfigError` before anything runs."""

    file = Path(path).resolve()
    config = load_config(file)
    if config.fleet.vehicles != SCENARIO_FLEET:
        raise ConfigError(
            f"{path}: the chaos scenarios are written for a fleet of {SCENARIO_FLEET} "
            f"(they name V1-V{SCENARIO_FLEET}); expected fleet.vehicles = "
            f"{SCENARIO_FLEET}, got {config.fleet.vehicles}"
        )
    return file, config


def run_chaos_benchmark(
    seeds: int, log: Callable[[str], None] = print, config: str | Path = PAPER
) -> list[dict[str, Any]]:
    """Every standard scenario over seeds 1..``seeds`` on ``config`` (checked first, see
    :func:`scenario_config`): one row per scenario with how many runs passed, detection
    delays and re-form times (samples), and the problems."""
    import statistics
    import tempfile

    base = str(scenario_config(config)[0])
    rows = []
    with tempfile.TemporaryDirectory(prefix="fleet-chaos-") as tmp:
        for i, scenario in enumerate(standard_scenarios()):
            passed, delays, reform, problems = 0, [], [], []
            separations: list[float] = []
            false_subs = 0
            for seed in range(1, seeds + 1):
                run_dir = Path(tmp) / f"s{i}-{seed}"
                log(f"{scenario.name}, seed {seed} ...")
                try:
                    summary, _ = run_scenario(scenario, run_dir, seed=seed, config=base)
                    found = check_invariants(run_dir, summary, scenario)
                except RuntimeError as exc:
                    found = [str(exc)[:300]]
                    summary = {"substitutions": []}
                passed += not found
                problems += found
                if summary.get("min_separation") is not None:
                    separations.append(float(summary["min_separation"]))
                false_subs += sum(
                    1 for sub in summary["substitutions"] if sub["faulty"] not in scenario.faulted()
                )
                for sub in summary["substitutions"]:
                    if sub.get("k_fault") is not None and sub.get("k_detected") is not None:
                        delays.append(sub["k_detected"] - sub["k_fault"])
                    if sub.get("k_reformed") is not None and sub.get("k_detected") is not None:
                        reform.append(sub["k_reformed"] - sub["k_detected"])
            rows.append(
                {
                    "scenario": scenario.name,
                    "seeds": seeds,
                    "passed": passed,
                    "detection_delay_median": statistics.median(delays) if delays else None,
                    "detection_delay_max": max(delays) if delays else None,
                    "reform_samples_median": statistics.median(reform) if reform else None,
                    "reform_samples_max": max(reform) if reform else None,
                    "min_separation_m": min(separations) if separations else None,
                    "false_substitutions": false_subs,
                    "problems": problems,
                }
            )
    return rows
