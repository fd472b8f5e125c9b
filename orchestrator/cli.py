"""The ``fleet`` command line."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from fleet_agents.errors import ArgumentError, FleetError
from orchestrator.files import write_json_atomic

__all__ = ["main"]

TARGETS_MPC = {"median_ms": 0.3, "p99_ms": 1.0, "speedup": 50.0, "gap": 0.01}


def _progress(console: Console) -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    )


def _mpc_table(report: dict[str, Any]) -> Table:
    table = Table(title="D-MPC step: controller (Gauss-Newton SQP on OSQP) vs reference (SLSQP)")
    for col in (
        "set",
        "instances",
        "ctrl median ms",
        "ctrl p99 ms",
        "iterations",
        "ref median ms",
        "ref p99 ms",
        "speedup (median)",
        "cost gap max",
        "violation max",
    ):
        table.add_column(col, justify="right")
    rows = [*report["sets"].items(), ("all", report)]
    for name, part in rows:
        c, r = part["controller"], part["reference"]
        table.add_row(
            name,
            str(part["instances"]),
            f"{c['median_ms']:.3f}",
            f"{c['p99_ms']:.3f}",
            f"{c['mean_iterations']:.2f}",
            f"{r['median_ms']:.2f}",
            f"{r['p99_ms']:.2f}",
            f"{part['speedup_median']:.0f}x",
            f"{part['cost_gap_max_rel']:.2e}",
            f"{part['constraint_violation_max']:.1e}",
        )
    return table


def _ipopt_table(report: dict[str, Any]) -> Table:
    iters = report["settings"]["max_iterations"]
    mode = "RTI: one QP per sample" if iters == 1 else f"up to {iters} Gauss-Newton iterations"
    table = Table(title=f"Controller ({mode}) vs IPOPT with exact derivatives (casadi)")
    for col in (
        "set",
        "ctrl median ms",
        "IPOPT median ms",
        "IPOPT p99 ms",
        "speedup vs IPOPT",
        "gap vs IPOPT max",
        "gap median",
        "IPOPT failed",
    ):
        table.add_column(col, justify="right")
    for name, part in [*report["sets"].items(), ("all", report)]:
        ip = part["ipopt"]
        table.add_row(
            name,
            f"{part['controller']['median_ms']:.3f}",
            f"{ip['median_ms']:.2f}",
            f"{ip['p99_ms']:.2f}",
            f"{ip['speedup_median']:.1f}x",
            f"{ip['cost_gap_max_rel']:.2e}",
            f"{ip['cost_gap_median_rel']:.1e}",
            str(ip["failed"]),
        )
    return table


def _cmd_bench_mpc(args: argparse.Namespace, console: Console) -> int:
    from fleet_agents.control.params import MpcSettings
    from orchestrator.bench.mpc import run_mpc_benchmark

    dump: list[dict[str, Any]] | None = [] if args.dump else None
    with _progress(console) as bar:
        tasks: dict[str, Any] = {}

        def progress(label: str, done: int, total: int) -> None:
            if label not in tasks:
                tasks[label] = bar.add_task(label, total=total)
            bar.update(tasks[label], completed=done)

        report = run_mpc_benchmark(
            instances=args.instances,
            seed=args.seed,
            repeats=args.repeats,
            samples=args.samples,
            progress=progress,
            dump=dump,
            settings=MpcSettings()
            if args.iterations is None
            else MpcSettings(max_iterations=args.iterations),
            use_ipopt=not args.no_ipopt,
        )
    console.print(_mpc_table(report))
    if report["ipopt"] is not None:
        console.print(_ipopt_table(report))
    elif not args.no_ipopt:
        console.print("IPOPT left out: casadi is not installed (pip install -e '.[bench]')")
    console.print(_separation_table(report["separation"]))
    t = TARGETS_MPC
    c = report["controller"]
    checks = [
        (f"median <= {t['median_ms']} ms", c["median_ms"] <= t["median_ms"]),
        (f"p99 <= {t['p99_ms']} ms", c["p99_ms"] <= t["p99_ms"]),
        (f"speedup >= {t['speedup']:.0f}x", report["speedup_median"] >= t["speedup"]),
        ("cost gap <= 1%", report["cost_gap_max_rel"] <= t["gap"]),
    ]
    if report["ipopt"] is not None:
        for name, part in report["sets"].items():
            ip = part["ipopt"]
            ok = ip["speedup_median"] >= 10 and ip["cost_gap_max_rel"] <= 0.01
            checks.append((f">= 10x IPOPT at <= 1% gap ({name})", ok))
    console.print(
        "targets (all instances): "
        + ", ".join(f"{name} ({'met' if ok else 'MISSED'})" for name, ok in checks)
        + f"; the paper: {report['paper_ms_per_step']:.0f} ms per sample per agent",
        markup=False,
    )
    if args.json:
        write_json_atomic(args.json, report)
        console.print(f"report: {args.json}")
    if dump is not None:
        payload = {"settings": report["settings"], "instances": dump}
        write_json_atomic(args.dump, payload, indent=None)
        console.print(f"instances and solutions: {args.dump}")
    return 0


def _separation_table(sep: dict[str, Any]) -> Table:
    table = Table(
        title=f"Separation constraints: {sep['instances']} random instances with 1-3 crossing "
        f"neighbours, x{sep['repeats']}"
    )
    cols = (
        "constraints",
        "median ms",
        "p99 ms",
        "steps constrained",
        "separation kept",
        "worst shortfall (m)",
        "(1a)-(1b) max",
    )
    for col in cols:
        table.add_column(col, justify="right")
    for label in ("without", "with", "with, no consistency rule"):
        if label not in sep:  # a report written before the rule
            continue
        r = sep[label]
        table.add_row(
            label,
            f"{r['median_ms']:.2f}",
            f"{r['p99_ms']:.2f}",
            str(r["constrained_steps"]),
            f"{r['separation_kept']} / {sep['instances']}",
            f"{r['worst_shortfall_m']:.3f}",
            f"{r['constraint_violation_max']:.1e}",
        )
    return table


def _cmd_bench_soak(args: argparse.Namespace, console: Console) -> int:
    from orchestrator.soak import run_soak, soak_config

    config = soak_config(args.samples, args.loss, args.burst, args.seed)
    with _progress(console) as bar:
        task = bar.add_task("soak", total=args.samples)
        report = run_soak(config, lambda done, _n: bar.update(task, completed=done))
    table = Table(title=f"Soak: {args.samples} samples, paper fleet, GE loss {args.loss}")
    for col in ("measure", "value"):
        table.add_column(col, justify="right")
    rows = [
        ("samples / s", f"{report['samples_per_s']:.1f}"),
        (
            "RSS start / end / peak (MiB)",
            f"{report['rss_start_mib']:.1f} / "
            f"{report['rss_end_mib']:.1f} / {report['rss_peak_mib']:.1f}",
        ),
        ("false substitutions", str(report["false_substitutions"])),
        ("  per 10,000 samples", f"{report['false_substitutions_per_10000']:.2f}"),
        ("false verdicts (one holds another out)", str(report["false_verdicts"])),
        ("views at the end (removed: vehicles)", str(report["views_at_end"])),
        ("out of the plane at the end", str(report["out_of_plane_at_end"] or "-")),
    ]
    for row in rows:
        table.add_row(*row)
    console.print(table)
    if args.json:
        write_json_atomic(args.json, report)
        console.print(f"report: {args.json}")
    return 0


def _cmd_bench_wire(args: argparse.Namespace, console: Console) -> int:
    from orchestrator.bench.wire import run_wire_benchmark

    report = run_wire_benchmark(repeats=args.repeats)
    table = Table(title="Wire protocol: bytes and codec time per message type")
    for col in ("message", "path", "bytes", "encode us", "decode us"):
        table.add_column(col, justify="right")
    for row in report["types"]:
        path = "acoustic frame" if row["acoustic"] else "control (msgpack)"
        table.add_row(
            row["type"],
            path,
            str(row["bytes"]),
            f"{row['encode_us']:.1f}",
            f"{row['decode_us']:.1f}",
        )
    console.print(table)
    console.print(
        f"state broadcast, p=5: {report['state_broadcast_bytes']} B (Micro-Modem frame: "
        f"{report['micromodem_frame_bytes']} B); same content as JSON {report['json_bytes']} B, "
        f"as plain msgpack (float64) {report['msgpack_f64_bytes']} B",
        markup=False,
    )
    q = report["quantization"]
    err = q["max_error"]
    qt = Table(title="Quantization over the paper scenario (seed 1)")
    for col in ("quantity", "exact", "through the codec"):
        qt.add_column(col, justify="right")
    qt.add_row(
        "formation RMS error after k=20 (m)",
        f"{q['formation_rms_exact_m']:.4f}",
        f"{q['formation_rms_quantized_m']:.4f}",
    )
    qt.add_row(
        "formation max error after k=20 (m)",
        f"{q['formation_max_exact_m']:.4f}",
        f"{q['formation_max_quantized_m']:.4f}",
    )
    console.print(qt)
    console.print(
        f"largest quantization error: position {err['position_m'] * 1000:.2f} mm, heading "
        f"{err['heading_rad'] * 1000:.3f} mrad, v {err['v'] * 1000:.2f} mm, s "
        f"{err['s'] * 1000:.2f} mm, w {err['w'] * 1000:.3f} mrad",
        markup=False,
    )
    if args.json:
        write_json_atomic(args.json, report)
        console.print(f"report: {args.json}")
    return 0


def _load(args: argparse.Namespace) -> Any:
    """The command's run config; ``fleet run`` and ``fleet validate`` print its warnings."""
    from fleet_agents.config import load_config
    from fleet_agents.errors import ConfigError

    sets = list(getattr(args, "set", None) or [])
    if getattr(args, "engine", None):
        sets.append(f"run.engine={args.engine}")
    try:
        config = load_config(args.config, sets)
    except ConfigError:
        from orchestrator.sweep import is_sweep_file

        if is_sweep_file(args.config):
            raise ConfigError(
                f"{args.config}: this is a sweep file, not a run config: "
                f"use fleet sweep {args.config}"
            ) from None
        raise
    if getattr(args, "command", None) in ("run", "validate"):
        for text in config.warnings():
            _warn(f"{args.config}: {text}")
    return config


def _cmd_validate(args: argparse.Namespace, console: Console) -> int:
    from fleet_agents.config import config_hash

    config = _load(args)
    console.print(
        f"{args.config}: valid (config hash {config_hash(config)}, "
        f"{config.fleet.vehicles} vehicles, {config.run.samples} samples, "
        f"{config.run.clock})",
        markup=False,
    )
    return 0


def _summary_table(summary: dict[str, Any]) -> Table:
    from orchestrator.report import figure_rows

    title = f"Run {summary.get('run_id', '')}"
    if summary.get("cut"):
        title += " (cut: rebuilt from its journal)"
    elif summary.get("interrupted"):
        title += " (interrupted)"
    table = Table(title=title)
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("unit")
    for label, value, unit in figure_rows(summary):
        table.add_row(label, value, unit)
    return table


def _print_outcome(console: Console, summary: dict[str, Any], period_s: float | None) -> None:
    """The figures with their units, then the fault timeline."""
    from orchestrator.report import fault_timeline

    console.print(_summary_table(summary))
    for line in fault_timeline(summary, period_s):
        console.print(line, markup=False, highlight=False)


def _cmd_run(args: argparse.Namespace, console: Console) -> int:
    import contextlib
    import json
    from pathlib import Path

    from orchestrator.launch import default_run_dir, run_fleet

    config = _load(args)
    run_dir = Path(args.out) if args.out else default_run_dir(config)
    # --json: stdout carries the summary and nothing else
    out = Console(stderr=True) if args.json else console
    quiet = args.quiet or args.json
    with contextlib.ExitStack() as stack:
        progress = None
        if not quiet:
            bar = stack.enter_context(_progress(console))
            task = bar.add_task(
                f"{config.run.name}: {config.fleet.vehicles} vehicles", total=config.run.samples
            )

            def progress(done: int, total: int) -> None:
                bar.update(task, completed=done)

        outcome = run_fleet(
            config,
            run_dir,
            progress,
            log=lambda text: out.print(text, markup=False, soft_wrap=True),  # commands whole
            port=args.port,
            listen=args.listen,
            remote=frozenset(int(v) for v in args.remote.split(",") if v)
            if args.remote
            else frozenset(),
        )
    if args.json:
        print(json.dumps({**outcome.summary, "run_dir": str(outcome.run_dir)}, indent=2))
        return 0
    if not args.quiet:
        _print_outcome(console, outcome.summary, config.run.sample_period_s)
    console.print(f"record: {outcome.run_dir}", markup=False)
    return 0


def _cmd_summarize(args: argparse.Namespace, console: Console) -> int:
    from pathlib import Path

    from orchestrator.runfolder import summarize_folder

    outcome = summarize_folder(Path(args.run_dir), log=lambda t: console.print(t, markup=False))
    summary = outcome.summary
    _print_outcome(console, summary, None)
    if summary.get("cut"):
        console.print(
            f"{outcome.run_dir}: the run was cut after {summary['samples_completed']} of "
            f"{summary['samples']} samples; the record was rebuilt from its journal "
            f"({summary['telemetry_rows']} telemetry rows)",
            markup=False,
        )
    else:
        console.print(f"{outcome.run_dir}: the record is complete; figures redrawn", markup=False)
    return 0


def _cmd_router(args: argparse.Namespace, console: Console) -> int:
    import signal
    import threading

    from orchestrator.router import EmbeddedRouter

    router = EmbeddedRouter(host=args.listen, port=args.port, connect=args.connect or []).start()
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        peers = ", ".join(args.connect) if args.connect else "nobody yet (others connect here)"
        console.print(
            f"router on tcp/{args.listen}:{router.port}, peered with {peers}; "
            f"vehicles of this host connect to {router.endpoint}",
            markup=False,
            soft_wrap=True,
        )
        print("ready", flush=True)
        stop.wait()
    finally:
        router.close()
    return 0


def _cmd_formation(args: argparse.Namespace, console: Console) -> int:
    import json

    from fleet_agents.formation.hierarchy import formation_for
    from fleet_agents.formation.shapes import slot_demand

    config = _load(args)
    failed = set(_vehicle_ids("--fail", args.fail, "2,5")) if args.fail else set()
    formation = formation_for(config.shape_set(), failed)
    data = formation.as_dict()
    rows: list[dict[str, Any]] = data["vehicles"]  # type: ignore[assignment]
    subs: list[dict[str, Any]] = data["substitutions"]  # type: ignore[assignment]
    limits = config.controller.settings().limits
    if formation.shape is not None:
        plan = config.reference_inputs()[: config.run.samples]
        demand = slot_demand(formation.shape, plan, limits)
        for row in rows:
            row["demand"] = demand[row["slot"] - 1]
    data["bounds"] = {"v_min": limits.v_min, "v_max": limits.v_max, "s_max": limits.s_max}
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    table = Table(
        title=f"Formation with {sorted(failed) or 'no'} failed "
        f"({len(formation.assignment)} vehicles)"
    )
    columns = ("vehicle", "slot", "leader", "target (x, y, θ)", "surge (m/s)", "|sway| (m/s)")
    for col in (*columns, "samples off v bounds"):
        table.add_column(col, justify="right")
    off, sliding = [], []
    for row in rows:
        leader = "V0" if row["leader"] == 0 else f"V{row['leader']}"
        target = ", ".join(f"{x:g}" for x in row["target"])
        need = row["demand"]
        table.add_row(
            f"V{row['vehicle']}",
            str(row["slot"]),
            leader,
            target,
            f"{need['surge_min']:.3f} - {need['surge_max']:.3f}",
            f"{need['sway_max']:.3f}",
            str(need["samples_off_v_bounds"]),
        )
        if need["samples_off_v_bounds"]:
            off.append(f"slot {row['slot']} at {need['samples_off_v_bounds']}")
        if need["sway_max"] > limits.s_max:
            sliding.append(str(row["slot"]))
    console.print(table)
    for s in subs:
        who = f"V{s['substitute']} takes its slot" if s["substitute"] else "a leaf: nobody moves"
        console.print(f"V{s['faulty']} out of slot {s['slot']}: {who}", markup=False)
    console.print(
        f"surge, sway: what holding the shape asks of each slot over the {config.run.samples} "
        f"samples of V0's plan (the shape turning with V0 as one body); the bounds (1a): "
        f"v {limits.v_min:g}-{limits.v_max:g} m/s, |s| <= {limits.s_max:g} m/s",
        markup=False,
    )
    if off:
        _warn(
            f"in V0's turns the shape asks a surge outside {limits.v_min:g}-"
            f"{limits.v_max:g} m/s of {', '.join(off)} of the {config.run.samples} samples: "
            "there their vehicles fall behind or ahead (a glider loses ground only by "
            "turning away)"
        )
    if sliding:
        console.print(
            f"slots {', '.join(sliding)} slide sideways faster than s_max in the turns: "
            "their vehicles make it up with a heading offset, at a cost in formation error",
            markup=False,
        )
    return 0


def _cmd_plot(args: argparse.Namespace, console: Console) -> int:

    from orchestrator.animate import animate_run, replay_frame
    from orchestrator.plots import plot_run

    if args.animate or args.frame is not None:
        if args.animate:
            replay = animate_run(args.run_dir, args.out, fps=args.fps, every=args.every)
        else:
            replay = replay_frame(args.run_dir, args.frame, args.out)
        console.print(f"wrote {replay}", markup=False)
        return 0
    if args.out is not None:
        raise ArgumentError(
            "--out: expected with --animate or --frame (the figures go into the run folder), "
            f"got --out {args.out}"
        )
    for path in plot_run(args.run_dir):  # the moments and the faulty from summary.json
        console.print(f"wrote {path}", markup=False)
    return 0


def _vehicle_ids(option: str, text: str, example: str) -> list[int]:
    """Vehicle ids from ``2,5`` (empty: none)."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        expected = f"expected vehicle ids like {example}"
        raise ArgumentError(f"{option}: {expected}, got {text!r}") from None


def _sizes(option: str, text: str) -> list[int]:
    """Fleet sizes from ``5,100,250`` (empty: none)."""
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ArgumentError(f"{option}: expected sizes like 5,100,250, got {text!r}") from None
    if any(n < 1 for n in sizes):
        raise ArgumentError(f"{option}: expected sizes of at least 1, got {text!r}")
    return sizes


def _cmd_bench_fleet(args: argparse.Namespace, console: Console) -> int:
    from pathlib import Path

    from orchestrator.bench.fleet import run_fleet_benchmark

    sizes = _sizes("--sizes", args.sizes)
    report = run_fleet_benchmark(
        Path(args.config),
        sizes,
        args.samples,
        log=lambda text: console.print(text, markup=False),
        memory_sizes=_sizes("--memory-sizes", args.memory_sizes),
        memory_samples=args.memory_samples,
        density_config=Path(args.density_config),
        density_sizes=_sizes("--density-sizes", args.density_sizes),
    )
    console.print(
        _rows_table(
            f"Fleet in real time (1 s samples, time scale 1, {args.samples} samples)",
            [
                *_REALTIME_COLUMNS[:4],
                ("agent RSS max MiB", lambda r: f"{r['agent_rss_max_mb']:.1f}"),
                *_REALTIME_COLUMNS[4:],
                ("solver ms p99", lambda r: f"{r['solver_ms_p99']:.3f}"),
                ("wall s", lambda r: f"{r['wall_s']:.1f}"),
            ],
            report["sizes"],
        )
    )
    if report["memory"]:
        memory = Table(
            title=f"Memory and start-up by agent start ({report['memory_samples']} lockstep "
            "samples; MiB per agent, median / max)"
        )
        for col in ("vehicles", "agents by", "start-up s", "start-up CPU s", "RSS", "PSS", "USS"):
            memory.add_column(col, justify="right")
        for r in report["memory"]:
            memory.add_row(
                str(r["vehicles"]),
                r["agent_start"],
                f"{r['startup_s']:.2f}",
                f"{r['agent_startup_cpu_s']:.1f}",
                *(
                    f"{r[f'agent_{kind}_median_mb']:.1f} / {r[f'agent_{kind}_max_mb']:.1f}"
                    for kind in ("rss", "pss", "uss")
                ),
            )
        console.print(memory)
    if report["density"]:
        _print_density(report["density"], args.samples, console)
    console.print(
        f"paper run ({report['paper_vehicles']} vehicles, {report['paper_samples']} "
        f"samples) in lockstep, end to end: {report['paper_lockstep_wall_s']:.2f} s "
        f"(target <= 10 s)",
        markup=False,
    )
    if args.json:
        write_json_atomic(args.json, report)
        console.print(f"report: {args.json}", markup=False)
    return 0


Row = dict[str, Any]
_REALTIME_COLUMNS: list[tuple[str, Callable[[Row], str]]] = [
    ("vehicles", lambda r: str(r["vehicles"])),
    ("agent-samples", lambda r: f"{r['agent_samples']} of {r['agent_samples_expected']}"),
    ("deadline misses", lambda r: str(r["deadline_misses"])),
    ("miss %", lambda r: f"{r['deadline_miss_pct']:.3f}"),
    ("CPU ms / agent-sample", lambda r: f"{r['cpu_ms_per_agent_sample']:.2f}"),
    ("orchestrator CPU %", lambda r: f"{r['orchestrator_cpu_pct']:.0f}"),
    ("solver ms median", lambda r: f"{r['solver_ms_median']:.3f}"),
]
"""The columns of a real-time fleet run, as ``fleet bench fleet`` prints them."""


def _rows_table(
    title: str, columns: list[tuple[str, Callable[[Row], str]]], rows: list[Row]
) -> Table:
    """A right-aligned table: a column per (header, cell of a row)."""
    table = Table(title=title)
    for header, _ in columns:
        table.add_column(header, justify="right")
    for r in rows:
        table.add_row(*(cell(r) for _, cell in columns))
    return table


def _print_density(density: dict[str, Any], samples: int, console: Console) -> None:
    """The fixed-density tables of ``fleet bench fleet``."""
    cells: tuple[str, Callable[[Row], str]] = ("cells", lambda r: "on" if r["cells"] else "off")
    decided: tuple[str, Callable[[Row], str]] = (
        "packets decided / agent-sample",
        lambda r: f"{r['decided_per_agent_sample']:.1f}",
    )
    console.print(
        _rows_table(
            f"Fixed density ({density['config']}), real time, {samples} samples: "
            "cells on, then the largest fleet with every packet to every modem",
            [
                _REALTIME_COLUMNS[0],
                cells,
                *_REALTIME_COLUMNS[1:4],
                decided,
                *_REALTIME_COLUMNS[4:],
                ("wall s", lambda r: f"{r['wall_s']:.1f}"),
            ],
            density["realtime"],
        )
    )
    console.print(
        _rows_table(
            "The same fleets in process (virtual time, one process)",
            [
                _REALTIME_COLUMNS[0],
                cells,
                decided,
                ("ms / agent-sample", lambda r: f"{r['ms_per_agent_sample']:.2f}"),
            ],
            density["inprocess"],
        )
    )
    on = {r["vehicles"]: r for r in density["realtime"] if r["cells"]}
    if on:
        small, large = on[min(on)], on[max(on)]
        ratio = large["cpu_ms_per_agent_sample"] / small["cpu_ms_per_agent_sample"]
        console.print(
            f"CPU per agent-sample, {large['vehicles']} against {small['vehicles']} vehicles: "
            f"{ratio:.2f}x (target <= 1.5x); misses at {large['vehicles']}: "
            f"{large['deadline_miss_pct']:.3f}% (target <= 0.1%)",
            markup=False,
        )


def _cmd_bench_engines(args: argparse.Namespace, console: Console) -> int:
    import json
    from pathlib import Path

    from orchestrator.bench.engines import run_engines_benchmark

    report = run_engines_benchmark(
        Path(args.config),
        None if args.no_sweep else Path(args.sweep),
        repeats=args.repeats,
        log=lambda text: console.print(text, markup=False),
    )
    table = Table(title=f"engines, median of {report['repeats']} paper runs (s)")
    for col in ("measure", "process", "inprocess", "process / inprocess"):
        table.add_column(col, justify="right" if col != "measure" else "left")
    paper = report["paper"]
    for key, label in (
        ("sim_s", "paper run: sim_s"),
        ("wall_s", "paper run: fleet run, end to end"),
    ):
        a, b = paper["process"][key], paper["inprocess"][key]
        table.add_row(label, f"{a:.3f}", f"{b:.3f}", f"{a / b:.2f}x")
    if report["sweep_s"]:
        a, b = report["sweep_s"]["process"], report["sweep_s"]["inprocess"]
        table.add_row("loss sweep (18 runs): fleet sweep", f"{a:.1f}", f"{b:.1f}", f"{a / b:.2f}x")
    console.print(table)
    console.print(f"records byte-identical between the engines: {report['records_identical']}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2), encoding="utf-8")
    return 0 if report["records_identical"] else 1


def _cmd_bench_rti(args: argparse.Namespace, console: Console) -> int:
    import json
    from pathlib import Path

    from orchestrator.bench.rti import run_rti_benchmark

    report = run_rti_benchmark(
        [Path(c) for c in args.configs],
        seeds=args.seeds,
        log=lambda t: console.print(t, markup=False),
    )
    table = Table(
        title=f"RTI (one QP per sample) vs converged, closed loop, {args.seeds} seeds (mean)"
    )
    for col in (
        "config",
        "mode",
        "RMS error (m)",
        "before fault (m)",
        "after re-form (m)",
        "max after transient (m)",
        "min separation (m)",
        "step median ms",
        "step p99 ms",
    ):
        table.add_column(col, justify="right")

    def f(v: Any, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    for e in report["table"]:
        table.add_row(
            e["config"],
            e["mode"],
            f(e["formation_rms_error"], ".4f"),
            f(e["formation_rms_before_fault"], ".4f"),
            f(e["formation_rms_after_reform"], ".4f"),
            f(e["formation_max_error_after_transient"], ".3f"),
            f(e["min_separation"], ".3f"),
            f(e["solver_ms_median"], ".3f"),
            f(e["solver_ms_p99"], ".3f"),
        )
    console.print(table)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2), encoding="utf-8")
    return 0


def _cmd_bench_reform(args: argparse.Namespace, console: Console) -> int:
    import json
    from dataclasses import asdict
    from pathlib import Path

    from orchestrator.bench.reform_bound import reform_bound

    vehicles = _vehicle_ids("--vehicles", args.vehicles, "4,5")
    out = reform_bound(
        args.run_dir,
        args.start,
        vehicles,
        separation_m=args.separation,
        error_m=args.error,
        starts=args.starts,
        log=None if args.quiet else lambda t: console.print(t, markup=False),
    )
    table = Table(
        title=f"Back in the slots from sample {out.start}: V{', V'.join(map(str, out.vehicles))} "
        f"(within {out.error_m:g} m, {out.separation_m:g} m apart)"
    )
    for col in ("", "first sample all are in their slots", "samples from the start"):
        table.add_column(col, justify="right")

    def row(label: str, k: int | None) -> None:
        table.add_row(label, "-" if k is None else str(k), "-" if k is None else str(k - out.start))

    row("controller (recorded)", out.recorded)
    row("joint plan (IPOPT, a witness)", out.bound)
    console.print(table)
    if args.json:
        report = asdict(out)
        report["plan"] = {str(v): p.tolist() for v, p in out.plan.items()}
        Path(args.json).write_text(json.dumps(report, indent=2), encoding="utf-8")
    return 0


def _cmd_bench_crash(args: argparse.Namespace, console: Console) -> int:
    import json
    from pathlib import Path

    from orchestrator.bench.crash import run_crash_benchmark

    overrides = tuple(args.set or ())
    report = run_crash_benchmark(
        Path(args.config),
        kills=args.kills,
        seed=args.seed,
        overrides=overrides,
        log=lambda text: console.print(text, markup=False),
    )
    table = Table(title=f"fleet run killed (SIGKILL) {len(report['kills'])} times: {args.config}")
    for col in ("kill", "sample seen", "recovered", "rows lost", "partial rows", "orphans"):
        table.add_column(col, justify="right")
    for i, r in enumerate(report["kills"], 1):
        table.add_row(
            str(i),
            str(r["seen"]),
            str(r["recovered"]),
            str(r["rows_lost"]),
            str(r["partial_rows"]),
            str(r["orphans"]),
        )
    console.print(table)
    console.print(
        f"rows lost in all: {report['rows_lost']}; orphan processes: {report['orphans']}",
        markup=False,
    )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2), encoding="utf-8")
    return 0 if report["rows_lost"] == 0 and report["orphans"] == 0 else 1


def _cmd_bench_chaos_random(args: argparse.Namespace, console: Console) -> int:
    import json
    from pathlib import Path

    from orchestrator.random_chaos import run_random

    if args.jobs < 1:
        raise ArgumentError(f"--jobs: expected at least 1 worker, got {args.jobs}")
    report = run_random(
        args.random,
        args.first_seed,
        log=lambda text: console.print(text, markup=False),
        jobs=args.jobs,
    )
    table = Table(title=f"Random fault schedules on the in-process engine, {args.jobs} job(s)")
    cols = (
        "schedules",
        "violations",
        "schedules / min",
        "min separation (m)",
        "error >= 3 m at the end",
    )
    for col in cols:
        table.add_column(col, justify="right")
    sep = report["min_separation_m"]
    table.add_row(
        str(report["schedules"]),
        str(report["violations"]),
        f"{report['schedules_per_minute']:.1f}",
        "-" if sep is None else f"{sep:.3f}",
        str(report["not_reformed"]),
    )
    console.print(table)
    for failure in report["failures"][:5]:
        console.print(f"seed {failure['seed']}: {failure['problems'][0]}", markup=False)
        console.print(f"  replay: {failure['replay']}", markup=False)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2), encoding="utf-8")
    return 0 if report["violations"] == 0 else 1


def _cmd_bench_chaos(args: argparse.Namespace, console: Console) -> int:
    if args.random:
        if args.config is not None:
            raise ArgumentError(
                "--config: the random schedules are written on the paper config; expected "
                f"--config without --random, got --config {args.config} --random {args.random}"
            )
        return _cmd_bench_chaos_random(args, console)
    from orchestrator.chaos import PAPER, run_chaos_benchmark, scenario_config

    if args.seeds < 1:
        raise ArgumentError(f"--seeds: expected at least 1 seed per scenario, got {args.seeds}")
    path, config = scenario_config(PAPER if args.config is None else args.config)
    rows = run_chaos_benchmark(
        args.seeds, log=lambda text: console.print(text, markup=False), config=path
    )
    table = Table(
        title=f"Chaos scenarios ({path.name}, fleet of 5, p = {config.controller.horizon}; "
        "delays in samples)"
    )
    for col in (
        "scenario",
        "seeds",
        "passed",
        "detection delay (median / max)",
        "time to re-form (median / max)",
        "min separation (m)",
        "false substitutions",
    ):
        table.add_column(col, justify="right")

    def pair(a: Any, b: Any) -> str:
        return "-" if a is None else f"{a:g} / {b:g}"

    for r in rows:
        table.add_row(
            r["scenario"],
            str(r["seeds"]),
            str(r["passed"]),
            pair(r["detection_delay_median"], r["detection_delay_max"]),
            pair(r["reform_samples_median"], r["reform_samples_max"]),
            "-" if r["min_separation_m"] is None else f"{r['min_separation_m']:.2f}",
            str(r["false_substitutions"]),
        )
    console.print(table)
    for r in rows:
        for problem in r["problems"][:3]:
            console.print(f"{r['scenario']}: {problem}", markup=False)
    if args.json:
        write_json_atomic(args.json, {"scenarios": rows})
    return 0 if all(r["passed"] == r["seeds"] for r in rows) else 1


def _cmd_sweep(args: argparse.Namespace, console: Console) -> int:
    from pathlib import Path

    from orchestrator.sweep import load_sweep, run_sweep, sweep_warnings

    spec, base = load_sweep(args.sweep)
    for text in sweep_warnings(spec, base):
        _warn(f"{args.sweep}: {text}")
    out = Path(args.out) if args.out else Path("runs") / f"sweep-{spec.name}"
    t0 = time.monotonic()
    with _progress(console) as bar:
        task = bar.add_task(f"sweep {spec.name}", total=None)

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        result = run_sweep(
            spec,
            base,
            out,
            jobs=args.jobs,
            progress=progress,
            log=lambda text: console.print(text, markup=False),
        )
    rows = result["rows"]
    failed = [r for r in rows if r["status"] != "finished"]
    for table in _aggregate_tables(result["aggregate"], result["keys"], spec.name, console.width):
        console.print(table)
    skipped = result["skipped"]
    resumed = f" ({skipped} already done: skipped)" if skipped else ""
    console.print(
        f"{len(rows) - len(failed)} of {len(rows)} runs finished{resumed} in "
        f"{time.monotonic() - t0:.1f} s; results: {out}",
        markup=False,
    )
    for r in failed:
        console.print(f"failed: {r['point']} seed {r['seed']}: {r['reason']}", markup=False)
    return 0 if not failed else 1


_METRIC_LABELS = {
    "formation_rms_error": "formation RMS error (m)",
    "formation_max_error_after_transient": "max error after transient (m)",
    "msgs_delivered": "msgs delivered",
    "solver_ms_median": "solver median (ms)",
    "solver_ms_p99": "solver p99 (ms)",
    "n_substitutions": "substitutions",
    "loss_rate_measured": "measured loss",
    "wall_s": "wall (s)",
}
"""Table headers of the headline metrics: short, with spaces to wrap at (the CSV files
keep the full names)."""


def _spread(entry: dict[str, Any] | None) -> str:
    if entry is None:
        return "-"
    return f"{entry['mean']:.3g} ± {entry['std']:.2g}\n({entry['min']:.3g}..{entry['max']:.3g})"


def _label(metric: str) -> str:
    return _METRIC_LABELS.get(metric, metric.replace("_", " "))


def _content_width(header: str, cells: list[str]) -> int:
    """What a column needs not to break a number: its widest cell line or header word."""
    words = [len(w) for w in header.split()]
    lines = [len(line) for cell in cells for line in cell.split("\n")]
    return max([*words, *lines, 1])


_Column = tuple[str, list[str], int]
"""A table column: header, cells (one per row), width in characters."""


def _split_tables(title: str, first: list[_Column], rest: list[_Column], width: int) -> list[Table]:
    """Tables of the ``first`` columns and as many of the ``rest`` as fit in ``width``
    characters, then the same rows with the next ones: no number is ever cut or
    squeezed (a header longer than its column wraps, or folds if it has no spaces)."""
    rule = 3  # per column: its padding and rule; and one for the table's edge
    fixed = 1 + sum(w + rule for _, _, w in first)
    groups: list[list[_Column]] = [[]]
    used = fixed
    for column in rest:
        if groups[-1] and used + column[2] + rule > width:
            groups.append([])
            used = fixed
        groups[-1].append(column)
        used += column[2] + rule
    tables = []
    for i, group in enumerate(groups, 1):
        table = Table(title=title + (f", {i} of {len(groups)}" if len(groups) > 1 else ""))
        columns = [*first, *group]
        for n, (header, _, w) in enumerate(columns):
            table.add_column(header, justify="right" if n else "left", width=w, overflow="fold")
        for row in range(len(columns[0][1])):
            table.add_row(*(Text(cells[row]) for _, cells, _ in columns))
        tables.append(table)
    return tables


def _aggregate_tables(
    agg: list[dict[str, Any]], keys: list[str], title: str, width: int
) -> list[Table]:
    """A sweep's aggregate, one row per point: its swept values, then per headline metric
    the mean ± std over seeds with (min..max) under it, in as many tables as ``width``
    columns take."""
    from orchestrator.sweep import HEADLINE_METRICS

    shown = [m for m in HEADLINE_METRICS if any(a["metric"] == m for a in agg)]
    by_point: dict[str, dict[str, Any]] = {}
    for a in agg:
        by_point.setdefault(a["point"], {"keys": a}).update({a["metric"]: a})
    points = list(by_point)
    # the swept values name a point: its id is enough (p003), the full one is in the CSV
    first = [("point", [p.split("-")[0] if keys else p for p in points])]
    first += [
        (k.split(".")[-1], [str(by_point[p]["keys"].get(k, ""))[:30] for p in points]) for k in keys
    ]
    metrics = [(_label(m), [_spread(by_point[p].get(m)) for p in points]) for m in shown]
    return _split_tables(
        f"{title}: mean ± std over seeds (min..max)",
        [(h, c, _content_width(h, c)) for h, c in first],
        [(h, c, _content_width(h, c)) for h, c in metrics],
        width,
    )


def _runs_tables(
    names: list[str], figures: list[dict[str, Any]], keys: Sequence[str], width: int
) -> list[Table]:
    """Runs side by side, one column per run (a long name folds), one row per figure."""
    first = [("figure", list(keys), max(len(k) for k in keys))]
    runs = []
    for name, row in zip(names, figures, strict=True):
        cells = [f"{row[k]:.4g}" if isinstance(row[k], float) else str(row[k]) for k in keys]
        runs.append((name, cells, max(_content_width("", cells), min(len(name), 12))))
    return _split_tables("Runs side by side", first, runs, width)


def _compared_figures() -> tuple[str, ...]:
    from orchestrator.sweep import HEADLINE_METRICS

    return (
        "n_vehicles",
        "samples_completed",
        "engine",
        "clock",
        "seed",
        *HEADLINE_METRICS,
        "constraint_violations",
        "min_separation",
        "msgs_sent",
        "deadline_misses",
    )


def _names(labels: list[str]) -> str:
    """``a, b, sweep-x (12 runs)``: the runs of a sweep go by the sweep's name."""
    counts = {label: labels.count(label) for label in labels}
    names = [f"{k} ({n} runs)" if n > 1 else k for k, n in counts.items()]
    more = f" and {len(names) - 3} more" if len(names) > 3 else ""
    return ", ".join(names[:3]) + more


def _compare_warnings(summaries: list[tuple[str, dict[str, Any]]]) -> list[str]:
    """Why the figures of these runs (label, summary) may not compare: they differ in
    length, in clock, or in what they ran on (versions, BLAS kernel; records older than
    the ``environment`` key are left out of that)."""
    from orchestrator.environment import record_facts

    lengths: dict[Any, list[str]] = {}
    clocks: dict[Any, list[str]] = {}
    facts: dict[str, dict[str, list[str]]] = {}
    for label, s in summaries:
        lengths.setdefault(s.get("samples_completed", s.get("samples")), []).append(label)
        clocks.setdefault(s.get("clock"), []).append(label)
        if s.get("environment"):
            for fact, value in record_facts(s["environment"]).items():
                facts.setdefault(fact, {}).setdefault(value, []).append(label)
    out = []
    if len(lengths) > 1:
        out.append(
            "the runs differ in length: "
            + "; ".join(f"{n} samples: {_names(names)}" for n, names in lengths.items())
            + " (counts and times grow with it)"
        )
    if len(clocks) > 1:
        out.append(
            "the runs differ in clock: "
            + "; ".join(f"{c}: {_names(names)}" for c, names in clocks.items())
            + " (lockstep waits for every vehicle at every sample, realtime does not)"
        )
    for fact, values in facts.items():
        if len(values) > 1:
            out.append(
                f"the runs differ in {fact}: "
                + "; ".join(f"{v}: {_names(names)}" for v, names in values.items())
                + " (the same config and seed may not give the same record)"
            )
    return out


def _compare_csv(
    figures: dict[str, dict[str, Any]], sweeps: list[tuple[str, list[dict[str, Any]]]]
) -> str:
    """One row per run and figure (value), and per sweep point and figure (value: the
    mean over seeds, with std, min, max and n)."""
    import csv
    import io

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["source", "point", "figure", "value", "std", "min", "max", "n"])
    for source, row in figures.items():
        for figure, value in row.items():
            writer.writerow([source, "", figure, "" if value is None else value, "", "", "", 1])
    for source, agg in sweeps:
        for a in agg:
            writer.writerow(
                [source, a["point"], a["metric"], a["mean"], a["std"], a["min"], a["max"], a["n"]]
            )
    return buf.getvalue()


def _write_output(option: str, path: str, write: Callable[[], object]) -> None:

    try:
        write()
    except OSError as exc:
        raise ArgumentError(f"{option}: cannot write {path}: {exc.strerror or exc}") from None


def _cmd_compare(args: argparse.Namespace, console: Console) -> int:
    import json
    from pathlib import Path

    from orchestrator.files import write_text_atomic
    from orchestrator.sweep import derived_figures, finished_summaries, load_aggregate

    runs, sweeps = [], []
    for item in args.paths:
        path = Path(item)
        if (path / "aggregate.csv").is_file():
            sweeps.append(path)
        elif (path / "summary.json").is_file():
            runs.append(path)
        else:
            raise FleetError(
                f"{path}: neither a run folder (summary.json) nor a sweep folder (aggregate.csv)"
            )
    summaries = {str(p): json.loads((p / "summary.json").read_text()) for p in runs}
    keys = _compared_figures()
    figures = {
        source: {k: {**s, **derived_figures(s)}.get(k) for k in keys}
        for source, s in summaries.items()
    }
    aggregates = [(p, *load_aggregate(p)) for p in sweeps]
    every = [(Path(source).name, s) for source, s in summaries.items()]
    every += [(p.name, s) for p in sweeps for s in finished_summaries(p).values()]
    warnings = _compare_warnings(every)
    for text in warnings:
        _warn(text)
    if runs:
        rows = [figures[str(p)] for p in runs]
        for table in _runs_tables([p.name for p in runs], rows, keys, console.width):
            console.print(table)
    for p, agg, swept in aggregates:
        for part in _aggregate_tables(agg, swept, p.name, console.width):
            console.print(part)
    sweep_rows = [(str(p), agg) for p, agg, _ in aggregates]
    if args.csv:
        text = _compare_csv(figures, sweep_rows)
        _write_output("--csv", args.csv, lambda: write_text_atomic(args.csv, text))
        console.print(f"csv: {args.csv}", markup=False)
    if args.json:
        report = {
            "runs": [{"path": source, "figures": row} for source, row in figures.items()],
            "sweeps": [
                {"path": str(p), "keys": swept, "aggregate": agg} for p, agg, swept in aggregates
            ],
            "warnings": warnings,
        }
        _write_output("--json", args.json, lambda: write_json_atomic(args.json, report))
        console.print(f"json: {args.json}", markup=False)
    return 0


_DESCRIPTION = """\
Simulated underwater glider fleets: cooperative, fault-tolerant decentralized MPC
over Zenoh. Run a fleet from a config and record it, sweep configs and seeds,
compare runs, redraw figures, benchmark."""

_EPILOG = """examples:
  fleet validate configs/paper.yaml
  fleet run configs/paper.yaml --engine inprocess
  fleet formation configs/paper.yaml --fail 2
  fleet sweep configs/sweeps/loss.yaml
  fleet compare runs/sweep-loss runs/paper-20261217-101500-1a2b

'fleet COMMAND --help' describes a command, its options and examples."""


def _examples(*lines: str) -> str:
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


_COMMANDS = {
    "run": (
        "Run a fleet from a run config and record it in a run folder (config, telemetry, "
        "channel record, summary.json, figures). The process engine starts one OS process "
        "per glider around an embedded Zenoh router; the inprocess engine runs the same "
        "code in this process, in virtual time. Warnings about the config (a fault that "
        "can never fire, a figure that will come out empty) go to stderr.",
        _examples(
            "fleet run configs/paper.yaml",
            "fleet run configs/paper.yaml --engine inprocess --set run.samples=300 --out runs/long",
            "fleet run configs/fleet20.yaml --set run.clock=realtime --set run.time_scale=10",
            "fleet run configs/paper.yaml --listen 0.0.0.0 --port 7447 --remote 4,5",
        ),
    ),
    "validate": (
        "Read a run config, apply the --set overrides and validate it strictly, without "
        "running anything: prints its hash, fleet size, samples and clock. Warnings (a "
        "fault that can never fire, a figure that will come out empty) go to stderr.",
        _examples(
            "fleet validate configs/lossy.yaml",
            "fleet validate configs/paper.yaml --set controller.horizon=8",
        ),
    ),
    "formation": (
        "The formation after some vehicles fail: each vehicle's slot, leader and target, "
        "and which vehicle takes the slot of each failed one. Nothing runs.",
        _examples(
            "fleet formation configs/paper.yaml --fail 2",
            "fleet formation configs/fleet10.yaml --fail 2,5 --json",
        ),
    ),
    "sweep": (
        "Run a sweep file: every point of its grid (or list of points) and every seed as "
        "an ordinary run folder in the sweep folder, several at a time. Run it again to "
        "resume: finished runs are skipped, broken or interrupted ones redone. Writes "
        "results.csv (one row per run), aggregate.csv (mean, std, min, max over seeds) and "
        "one figure per headline metric.",
        _examples(
            "fleet sweep configs/sweeps/loss.yaml",
            "fleet sweep configs/sweeps/horizon.yaml --out runs/horizon --jobs 1",
        ),
    ),
    "compare": (
        "The key figures of run folders side by side, and the aggregates of sweep "
        "folders. Warns when the runs differ in length (samples) or clock. --csv and "
        "--json write what is compared.",
        _examples(
            "fleet compare runs/paper-20261217-101500-1a2b runs/paper-20261217-102000-3c4d",
            "fleet compare runs/sweep-loss runs/paper-20261217-101500-1a2b --csv compare.csv",
        ),
    ),
    "plot": (
        "Redraw a run folder's figures from its record; the faulty vehicles of its "
        "summary.json are marked.",
        _examples("fleet plot runs/long"),
    ),
    "bench": (
        "Benchmarks that print side-by-side tables; each can write its report as JSON.",
        _examples(
            "fleet bench mpc --instances 100 --json mpc.json",
            "fleet bench chaos --random 100 --jobs 2",
            "fleet bench mpc --help",
        ),
    ),
}
"""Each command's description and examples (``fleet COMMAND --help``)."""

_BENCH_COMMANDS = {
    "mpc": (
        "Time the D-MPC step (Gauss-Newton SQP on OSQP) against a reference solver "
        "(SLSQP) and IPOPT with exact derivatives (with the bench extra) on seeded random "
        "instances and on the closed-loop paper scenario, with the cost gaps, the "
        "constraint violations and the separation constraints; --iterations 1: RTI.",
        _examples(
            "fleet bench mpc",
            "fleet bench mpc --instances 50 --repeats 1 --json mpc.json",
            "fleet bench mpc --iterations 1",
        ),
    ),
    "wire": (
        "Bytes per message type, encode and decode time, and what quantization does to "
        "the formation error of the paper scenario.",
        _examples("fleet bench wire", "fleet bench wire --repeats 500 --json wire.json"),
    ),
    "fleet": (
        "Fleets of N agent processes in real time (1 s samples, time scale 1): deadline "
        "misses, memory and CPU per agent, solver times; and the paper run in lockstep, "
        "end to end.",
        _examples("fleet bench fleet --sizes 5,20 --samples 30"),
    ),
    "engines": (
        "The same paper runs (and a sweep) on the process and on the in-process engine: "
        "times side by side, and whether the records are byte-identical.",
        _examples("fleet bench engines", "fleet bench engines --no-sweep --repeats 1"),
    ),
    "chaos": (
        "The chaos scenarios over several seeds: detection delay, time to re-form, "
        "separation, false substitutions. With --random N instead: N random fault "
        "schedules on the in-process engine, the invariants checked.",
        _examples(
            "fleet bench chaos --seeds 3",
            "fleet bench chaos --random 200 --jobs 2 --json chaos.json",
        ),
    ),
    "crash": (
        "Kill fleet run at random samples, rebuild each record, count the rows lost and "
        "the processes left behind.",
        _examples("fleet bench crash --kills 5 --seed 1"),
    ),
    "reform": (
        "How fast could the movers have been back in their slots? The earliest sample for "
        "which IPOPT finds a joint plan from their recorded states (the run's bounds and "
        "rates, its separation from each other and from the others' recorded paths), beside "
        "the controller's. A plan found is a witness; none found proves nothing.",
        _examples(
            "fleet bench reform runs/paper-X --from 83 --vehicles 4,5",
            "fleet bench reform runs/paper-X --from 83 --vehicles 4,5 --json bound.json",
        ),
    ),
    "rti": (
        "One QP per sample (RTI, controller.max_iterations 1) against the converged "
        "controller, closed loop on the in-process engine: formation error and step time "
        "per config and seed.",
        _examples("fleet bench rti", "fleet bench rti --configs configs/paper.yaml --seeds 1"),
    ),
    "soak": (
        "A long lossy mission on the in-process engine with no fault injected: "
        "throughput, memory, false substitutions and false verdicts.",
        _examples("fleet bench soak --samples 10000 --loss 0.3"),
    ),
}


def _describe(
    parsers: Mapping[str, argparse.ArgumentParser], texts: dict[str, tuple[str, str]]
) -> None:
    """Give the commands in ``texts`` their description and examples (a command that has
    a description of its own keeps it)."""
    import textwrap

    for name, parser in parsers.items():
        if name in texts and parser.description is None:
            description, epilog = texts[name]
            parser.description = textwrap.fill(description, 80)
            parser.epilog = epilog
            parser.formatter_class = argparse.RawDescriptionHelpFormatter


def _show_help(parser: argparse.ArgumentParser) -> Callable[[argparse.Namespace, Console], int]:
    """A command for a command line that names no subcommand: its help, exit code 2."""

    def show(_args: argparse.Namespace, _console: Console) -> int:
        parser.print_help()
        return 2

    return show


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("glider-fleet")
    except PackageNotFoundError:
        return "(version unknown: the package is not installed)"


def _port(text: str) -> int:
    """``--port``: a TCP port, checked when the command line is read."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port in 1..65535, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port in 1..65535, got {port}")
    return port


def _listen_address(text: str) -> str:
    """``--listen``: an IPv4 address of this machine (the router listens on IPv4)."""
    import ipaddress
    import socket

    try:
        ipaddress.IPv4Address(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected an IPv4 address of this machine (127.0.0.1; 0.0.0.0 for all of "
            f"them), got {text!r}"
        ) from None
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind((text, 0))
        except OSError as exc:
            raise argparse.ArgumentTypeError(
                f"cannot listen on {text}: {exc.strerror or exc}"
            ) from None
    return text


def _endpoint(text: str) -> str:
    """``--connect``: ``tcp/ADDR:PORT`` with an IPv4 address and a port."""
    import ipaddress

    proto, _, rest = text.partition("/")
    host, _, port = rest.rpartition(":")
    try:
        ipaddress.IPv4Address(host)
        ok = proto == "tcp" and 1 <= int(port) <= 65535
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(f"expected tcp/ADDR:PORT (IPv4), got {text!r}")
    return text


def _run_folder(text: str) -> str:
    """``--out``: a folder that can be made, checked before anything starts (the folders
    the check makes, it removes)."""
    import contextlib
    from pathlib import Path

    path = Path(text)
    if path.exists():
        if not path.is_dir():
            raise argparse.ArgumentTypeError(f"{text} exists and is not a folder")
        return text
    missing = [path, *(p for p in path.parents if not p.exists())]
    made: list[Path] = []
    try:
        for folder in reversed(missing):
            try:
                folder.mkdir()
            except FileExistsError:  # made meanwhile by another run: not ours to remove
                continue
            made.append(folder)
    except OSError as exc:
        raise argparse.ArgumentTypeError(
            f"cannot create the run folder {text}: {exc.strerror or exc}"
        ) from None
    finally:
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()
    return text


def _warn(text: str) -> None:
    """A warning on stderr (stdout keeps the command's output: tables, JSON)."""
    Console(stderr=True, soft_wrap=True).print(Text.assemble(("warning:", "yellow"), " ", text))


class _Console(Console):
    """A console that reports a closed pipe as :class:`BrokenPipeError` to ``main``
    (rich's own answer is to exit with code 1)."""

    def on_broken_pipe(self) -> None:
        self.quiet = True
        raise BrokenPipeError


def _discard_stdout() -> None:
    """After a broken pipe: stdout to the null device, so that the interpreter's last
    flush has nowhere to fail."""
    import contextlib

    with contextlib.suppress(OSError, ValueError):  # no descriptor: captured, nothing to do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fleet",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command")  # none: the help (see main)
    run = sub.add_parser("run", help="run a fleet from a config and record it")
    run.add_argument("config", help="a YAML run config (see configs/)")
    run.add_argument("--out", type=_run_folder, help="run folder (default runs/<name>-<time>-<id>)")
    run.add_argument(
        "--engine",
        choices=["process", "inprocess"],
        help="process: one OS process per glider over Zenoh (default); inprocess: the same "
        "code in this process, in virtual time (same record, several times faster)",
    )
    run.add_argument(
        "--port", type=_port, help="the embedded router's port, 1..65535 (default: a free one)"
    )
    run.add_argument(
        "--listen",
        default="127.0.0.1",
        type=_listen_address,
        help="IPv4 address the router listens on (0.0.0.0 to accept other hosts)",
    )
    run.add_argument(
        "--remote",
        metavar="IDS",
        help="vehicle ids started on other hosts (comma separated); the command "
        "to run there is printed",
    )
    run.add_argument(
        "--set",
        action="append",
        metavar="KEY.PATH=VALUE",
        help="override a config value (repeatable)",
    )
    run.add_argument(
        "--quiet", action="store_true", help="no progress bar, no table: only the record path"
    )
    run.add_argument(
        "--json", action="store_true", help="print the summary as JSON on stdout (nothing else)"
    )
    run.set_defaults(func=_cmd_run)
    validate = sub.add_parser("validate", help="check a config file and exit")
    validate.add_argument("config")
    validate.add_argument("--set", action="append", metavar="KEY.PATH=VALUE")
    validate.set_defaults(func=_cmd_validate)
    formation = sub.add_parser("formation", help="the formation after some vehicles fail")
    formation.add_argument("config")
    formation.add_argument("--fail", default="", help="failed vehicle ids, e.g. 2,5")
    formation.add_argument("--json", action="store_true", help="print JSON")
    formation.add_argument("--set", action="append", metavar="KEY.PATH=VALUE")
    formation.set_defaults(func=_cmd_formation)
    sweep = sub.add_parser("sweep", help="run a sweep of configs and seeds (resumable)")
    sweep.add_argument("sweep", help="a sweep file (see configs/sweeps/)")
    sweep.add_argument("--out", help="sweep folder (default runs/sweep-<name>)")
    sweep.add_argument("--jobs", type=int, help="runs at once (default: the sweep's, or CPUs)")
    sweep.set_defaults(func=_cmd_sweep)
    compare = sub.add_parser("compare", help="key figures of runs or sweeps side by side")
    compare.add_argument("paths", nargs="+", help="run folders and/or sweep folders")
    compare.add_argument(
        "--csv", metavar="FILE", help="write the compared figures as CSV (one row per figure)"
    )
    compare.add_argument("--json", metavar="FILE", help="write the compared figures as JSON")
    compare.set_defaults(func=_cmd_compare)
    plot = sub.add_parser("plot", help="redraw a run folder's figures, or replay the run")
    plot.add_argument("run_dir")
    replay = plot.add_mutually_exclusive_group()
    replay.add_argument(
        "--animate",
        action="store_true",
        help="write the replay instead: a GIF (default replay.gif in the run folder) or, "
        "with --out FILE.mp4, an MP4 (needs ffmpeg)",
    )
    replay.add_argument(
        "--frame",
        type=int,
        metavar="SAMPLE",
        help="write the replay's frame at SAMPLE as a PNG instead (default replay-SAMPLE.png)",
    )
    plot.add_argument("--out", metavar="FILE", help="the file --animate or --frame writes")
    plot.add_argument("--fps", type=int, default=10, help="replay frames per second (default 10)")
    plot.add_argument(
        "--every", type=int, default=1, metavar="N", help="replay every N-th sample (default 1)"
    )
    plot.set_defaults(func=_cmd_plot)
    router = sub.add_parser(
        "router",
        help="a Zenoh router for the vehicles of another host, peered with the run's",
        description="Run a Zenoh router on this host (multicast scouting off) until Ctrl-C "
        "or SIGTERM, listening on --listen:--port and connected to the routers named by "
        "--connect (the orchestrator's, started with fleet run --listen ADDR --port P "
        "--remote IDS). The vehicles of this host then connect to this router: one router "
        "per host, the routers peered. Prints 'ready' once it listens.",
        epilog="example (on the vehicles' host, the orchestrator's at 10.0.0.1):\n"
        "  fleet router --listen 10.0.0.2 --port 7447 --connect tcp/10.0.0.1:7447",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    router.add_argument(
        "--listen", type=_listen_address, default="127.0.0.1", help="address to listen on"
    )
    router.add_argument("--port", type=_port, help="port (default: a free one)")
    router.add_argument(
        "--connect",
        action="append",
        metavar="tcp/ADDR:PORT",
        type=_endpoint,
        help="a router to peer with (repeatable)",
    )
    router.set_defaults(func=_cmd_router)
    summarize = sub.add_parser(
        "summarize",
        help="rebuild the record, summary and figures of a run that was cut",
        description="Rebuild the record files, summary.json and the figures of a run whose "
        "orchestrator was killed, from the journal it wrote as it went (at most the sample "
        "in progress is lost). On a complete run folder it only redraws the figures.",
        epilog="example:\n  fleet summarize runs/paper-20261217-101500-1a2b",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    summarize.add_argument("run_dir", help="a run folder")
    summarize.set_defaults(func=_cmd_summarize)
    bench = sub.add_parser("bench", help="benchmarks that print side-by-side tables")
    bench_sub = bench.add_subparsers(dest="bench")
    bench.set_defaults(func=_show_help(bench))
    mpc = bench_sub.add_parser("mpc", help="controller vs reference solver on seeded instances")
    mpc.add_argument("--json", metavar="FILE", help="write the report as JSON")
    mpc.add_argument("--dump", metavar="FILE", help="write every instance and both solutions")
    mpc.add_argument("--instances", type=int, default=300, help="random instances (default 300)")
    mpc.add_argument("--repeats", type=int, default=3, help="timing passes over the random set")
    mpc.add_argument(
        "--samples",
        type=int,
        default=150,
        help="samples of the closed-loop paper scenario (default 150)",
    )
    mpc.add_argument("--seed", type=int, default=0)
    mpc.add_argument(
        "--iterations",
        type=int,
        help="the controller's Gauss-Newton iterations at most (default: the settings', 10;"
        " 1: RTI, one QP per sample linearized at the shifted previous profile)",
    )
    mpc.add_argument("--no-ipopt", action="store_true", help="leave IPOPT out")
    mpc.set_defaults(func=_cmd_bench_mpc)
    wire = bench_sub.add_parser("wire", help="bytes per message, codec time, quantization")
    wire.add_argument("--json", metavar="FILE", help="write the report as JSON")
    wire.add_argument("--repeats", type=int, default=2000, help="timed calls per message type")
    wire.set_defaults(func=_cmd_bench_wire)
    fleet = bench_sub.add_parser("fleet", help="fleets of N processes in real time")
    fleet.add_argument("--json", metavar="FILE", help="write the report as JSON")
    fleet.add_argument(
        "--sizes", default="5,20,50,100", help="real-time fleet sizes (default 5,20,50,100)"
    )
    fleet.add_argument(
        "--memory-sizes",
        default="5,100,250",
        help="fleet sizes of the memory and start-up table, each run with agents by exec "
        "and by fork (default 5,100,250; empty: none)",
    )
    fleet.add_argument(
        "--memory-samples", type=int, default=20, help="lockstep samples per memory run"
    )
    fleet.add_argument("--samples", type=int, default=60, help="samples per size (default 60)")
    fleet.add_argument("--config", default="configs/paper.yaml", help="the base config")
    fleet.add_argument(
        "--density-sizes",
        default="50,100,250",
        help="fleet sizes at fixed density, in real time with spatial cells, the largest "
        "also without (default 50,100,250; empty: none)",
    )
    fleet.add_argument(
        "--density-config",
        default="configs/spread.yaml",
        help="the fixed-density config: its spacing and range (default configs/spread.yaml)",
    )
    fleet.set_defaults(func=_cmd_bench_fleet)
    engines = bench_sub.add_parser(
        "engines", help="the process and in-process engines side by side, same runs"
    )
    engines.add_argument("--config", default="configs/paper.yaml", help="the run to time")
    engines.add_argument("--sweep", default="configs/sweeps/loss.yaml", help="the sweep to time")
    engines.add_argument("--no-sweep", action="store_true", help="time the runs only")
    engines.add_argument("--repeats", type=int, default=3, help="runs per engine (default 3)")
    engines.add_argument("--json", metavar="FILE", help="write the report as JSON")
    engines.set_defaults(func=_cmd_bench_engines)
    chaos = bench_sub.add_parser("chaos", help="the chaos scenarios over several seeds")
    chaos.add_argument("--seeds", type=int, default=3, help="seeds per scenario (default 3)")
    chaos.add_argument(
        "--config",
        help="the scenarios' base config, a fleet of 5 (default: the project's "
        "configs/paper.yaml, wherever this is run from)",
    )
    chaos.add_argument("--json", metavar="FILE", help="write the table as JSON")
    chaos.add_argument(
        "--random",
        type=int,
        default=0,
        metavar="N",
        help="instead: N random fault schedules on the in-process engine, invariants checked",
    )
    chaos.add_argument("--first-seed", type=int, default=1, help="first random schedule seed")
    chaos.add_argument(
        "--jobs", type=int, default=1, help="random schedules run at once (default 1)"
    )
    chaos.set_defaults(func=_cmd_bench_chaos)
    rti = bench_sub.add_parser(
        "rti", help="one QP per sample (RTI) vs the converged controller, closed loop"
    )
    rti.add_argument(
        "--configs",
        nargs="+",
        default=["configs/paper.yaml", "configs/lossy.yaml"],
        help="configs to run (default: paper and lossy)",
    )
    rti.add_argument("--seeds", type=int, default=3, help="seeds per config (default 3)")
    rti.add_argument("--json", metavar="FILE", help="write the report as JSON")
    rti.set_defaults(func=_cmd_bench_rti)
    crash = bench_sub.add_parser(
        "crash", help="kill fleet run at random samples, rebuild, count the rows lost"
    )
    crash.add_argument("--config", default="configs/paper.yaml", help="the run to kill")
    crash.add_argument("--kills", type=int, default=20, help="kills (default 20)")
    crash.add_argument("--seed", type=int, default=0, help="seed of the kill samples")
    crash.add_argument("--set", action="append", metavar="KEY.PATH=VALUE")
    crash.add_argument("--json", metavar="FILE", help="write the report as JSON")
    crash.set_defaults(func=_cmd_bench_crash)
    reform = bench_sub.add_parser(
        "reform", help="a run's re-formation time against a joint plan's (IPOPT)"
    )
    reform.add_argument("run_dir", help="a run folder")
    reform.add_argument("--from", dest="start", type=int, required=True, help="start sample")
    reform.add_argument(
        "--vehicles", required=True, help="the vehicles that move to new slots, e.g. 4,5"
    )
    reform.add_argument(
        "--separation", type=float, help="m between vehicles (default: the run's setting)"
    )
    reform.add_argument(
        "--error", type=float, help="m from the slot that counts as in it (default: the run's)"
    )
    reform.add_argument("--starts", type=int, default=12, help="initial guesses per sample")
    reform.add_argument("--quiet", action="store_true", help="no line per sample tried")
    reform.add_argument("--json", metavar="FILE", help="write the result and plan as JSON")
    reform.set_defaults(func=_cmd_bench_reform)
    soak = bench_sub.add_parser("soak", help="a long lossy mission in process, no fault injected")
    soak.add_argument("--samples", type=int, default=100_000, help="samples (default 100000)")
    soak.add_argument("--loss", type=float, default=0.4, help="Gilbert-Elliott loss rate")
    soak.add_argument("--burst", type=float, default=3.0, help="mean burst length (packets)")
    soak.add_argument("--seed", type=int, default=1, help="run seed (default 1)")
    soak.add_argument("--json", metavar="FILE", help="write the report as JSON")
    soak.set_defaults(func=_cmd_bench_soak)
    _describe(sub.choices, _COMMANDS)
    _describe(bench_sub.choices, _BENCH_COMMANDS)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fleet`` console script; returns the exit code."""
    parser = build_parser()
    try:
        try:
            args = parser.parse_args(argv)
        except SystemExit:
            sys.stdout.flush()  # --help, --version: into a pipe that may be closed
            raise
        if args.command is None:  # a bare `fleet`: what it can do
            parser.print_help()
            return 2
        console = _Console()
        if not console.is_terminal:  # a file or a pipe: do not squeeze tables into 80 columns
            console = _Console(width=160)
        try:
            code: int = args.func(args, console)
        except FleetError as exc:  # one line stays one line, whatever the width
            console.print(Text.assemble(("error:", "red"), f" {exc}"), soft_wrap=True)
            return 2
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/yellow]")
            return 130
        sys.stdout.flush()
        return code
    except BrokenPipeError:  # the reader stopped early (| head): stop quietly, like cat
        _discard_stdout()
        return 141  # 128 + SIGPIPE: what a shell reports for a writer its pipe stopped


if __name__ == "__main__":
    sys.exit(main())
