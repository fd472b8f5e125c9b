"""The ``fleet`` command line."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from fleet_agents.errors import FleetError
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


def _cmd_bench_mpc(args: argparse.Namespace, console: Console) -> int:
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
        )
    console.print(_mpc_table(report))
    console.print(_separation_table(report["separation"]))
    t = TARGETS_MPC
    c = report["controller"]
    checks = [
        (f"median <= {t['median_ms']} ms", c["median_ms"] <= t["median_ms"]),
        (f"p99 <= {t['p99_ms']} ms", c["p99_ms"] <= t["p99_ms"]),
        (f"speedup >= {t['speedup']:.0f}x", report["speedup_median"] >= t["speedup"]),
        ("cost gap <= 1%", report["cost_gap_max_rel"] <= t["gap"]),
    ]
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
    for label in ("without", "with"):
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
    from fleet_agents.config import load_config

    sets = list(getattr(args, "set", None) or [])
    if getattr(args, "engine", None):
        sets.append(f"run.engine={args.engine}")
    return load_config(args.config, sets)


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
    table = Table(title=f"Run {summary.get('run_id', '')}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key in (
        "n_vehicles",
        "samples_completed",
        "clock",
        "seed",
        "wall_s",
        "formation_rms_error",
        "formation_max_error_after_transient",
        "constraint_violations",
        "min_separation",
        "msgs_sent",
        "msgs_delivered",
        "bytes_per_msg_max",
        "solver_ms_median",
        "solver_ms_p99",
        "deadline_misses",
        "barrier_missing",
        "telemetry_rows",
    ):
        value = summary.get(key)
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        table.add_row(key, text)
    return table


def _cmd_run(args: argparse.Namespace, console: Console) -> int:
    from pathlib import Path

    from orchestrator.run import default_run_dir, run_fleet

    config = _load(args)
    run_dir = Path(args.out) if args.out else default_run_dir(config)
    with _progress(console) as bar:
        task = bar.add_task(
            f"{config.run.name}: {config.fleet.vehicles} vehicles", total=config.run.samples
        )

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done)

        outcome = run_fleet(
            config,
            run_dir,
            progress,
            log=lambda text: console.print(text, markup=False),
            port=args.port,
            listen=args.listen,
            remote=frozenset(int(v) for v in args.remote.split(",") if v)
            if args.remote
            else frozenset(),
        )
    console.print(_summary_table(outcome.summary))
    console.print(f"record: {outcome.run_dir}", markup=False)
    return 0


def _cmd_formation(args: argparse.Namespace, console: Console) -> int:
    import json

    from fleet_agents.errors import ArgumentError
    from fleet_agents.formation.hierarchy import formation_for

    config = _load(args)
    try:
        failed = {int(v) for v in args.fail.split(",") if v.strip()} if args.fail else set()
    except ValueError:
        raise ArgumentError(f"--fail: expected vehicle ids like 2,5, got {args.fail!r}") from None
    formation = formation_for(config.shape_set(), failed)
    data = formation.as_dict()
    rows: list[dict[str, Any]] = data["vehicles"]  # type: ignore[assignment]
    subs: list[dict[str, Any]] = data["substitutions"]  # type: ignore[assignment]
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    table = Table(
        title=f"Formation with {sorted(failed) or 'no'} failed "
        f"({len(formation.assignment)} vehicles)"
    )
    for col in ("vehicle", "slot", "leader", "target (x, y, θ)"):
        table.add_column(col, justify="right")
    for row in rows:
        leader = "V0" if row["leader"] == 0 else f"V{row['leader']}"
        target = ", ".join(f"{x:g}" for x in row["target"])
        table.add_row(f"V{row['vehicle']}", str(row["slot"]), leader, target)
    console.print(table)
    for s in subs:
        who = f"V{s['substitute']} takes its slot" if s["substitute"] else "a leaf: nobody moves"
        console.print(f"V{s['faulty']} out of slot {s['slot']}: {who}", markup=False)
    return 0


def _cmd_plot(args: argparse.Namespace, console: Console) -> int:
    import json
    from pathlib import Path

    from orchestrator.plots import plot_run

    summary_file = Path(args.run_dir) / "summary.json"
    faulty: dict[int, int] = {}
    if summary_file.is_file():
        subs = json.loads(summary_file.read_text()).get("substitutions", [])
        faulty = {s["faulty"]: s["k_fault"] or s["k_detected"] for s in subs}
    for path in plot_run(args.run_dir, faulty=faulty):
        console.print(f"wrote {path}", markup=False)
    return 0


def _cmd_bench_fleet(args: argparse.Namespace, console: Console) -> int:
    from pathlib import Path

    from orchestrator.bench.fleet import run_fleet_benchmark

    sizes = [int(x) for x in args.sizes.split(",")]
    report = run_fleet_benchmark(
        Path(args.config), sizes, args.samples, log=lambda text: console.print(text, markup=False)
    )
    table = Table(title=f"Fleet in real time (1 s samples, time scale 1, {args.samples} samples)")
    for col in (
        "vehicles",
        "agent-samples",
        "deadline misses",
        "miss %",
        "agent RSS max MiB",
        "CPU ms / agent-sample",
        "orchestrator CPU %",
        "solver ms median",
        "solver ms p99",
        "wall s",
    ):
        table.add_column(col, justify="right")
    for r in report["sizes"]:
        table.add_row(
            str(r["vehicles"]),
            f"{r['agent_samples']} of {r['agent_samples_expected']}",
            str(r["deadline_misses"]),
            f"{r['deadline_miss_pct']:.3f}",
            f"{r['agent_rss_max_mb']:.1f}",
            f"{r['cpu_ms_per_agent_sample']:.2f}",
            f"{r['orchestrator_cpu_pct']:.0f}",
            f"{r['solver_ms_median']:.3f}",
            f"{r['solver_ms_p99']:.3f}",
            f"{r['wall_s']:.1f}",
        )
    console.print(table)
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


def _cmd_bench_chaos_random(args: argparse.Namespace, console: Console) -> int:
    import json
    from pathlib import Path

    from fleet_agents.errors import ArgumentError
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
        return _cmd_bench_chaos_random(args, console)
    from orchestrator.chaos import run_chaos_benchmark

    rows = run_chaos_benchmark(args.seeds, log=lambda text: console.print(text, markup=False))
    table = Table(title="Chaos scenarios (paper fleet, p = 5; delays in samples)")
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

    from orchestrator.sweep import load_sweep, run_sweep

    spec, base = load_sweep(args.sweep)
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
    console.print(_aggregate_table(result["aggregate"], result["keys"], spec.name))
    console.print(
        f"{len(rows) - len(failed)} of {len(rows)} runs finished in "
        f"{time.monotonic() - t0:.1f} s; results: {out}",
        markup=False,
    )
    for r in failed:
        console.print(f"failed: {r['point']} seed {r['seed']}: {r['reason']}", markup=False)
    return 0 if not failed else 1


def _aggregate_table(agg: list[dict[str, Any]], keys: list[str], title: str) -> Table:
    from orchestrator.sweep import HEADLINE_METRICS

    table = Table(title=f"{title}: mean ± std over seeds (min..max)")
    table.add_column("point")
    for key in keys:
        table.add_column(key.split(".")[-1], justify="right")
    shown = [m for m in HEADLINE_METRICS if any(a["metric"] == m for a in agg)]
    for metric in shown:
        table.add_column(metric, justify="right")
    by_point: dict[str, dict[str, Any]] = {}
    for a in agg:
        by_point.setdefault(a["point"], {"keys": a}).update({a["metric"]: a})
    for point, entries in by_point.items():
        cells = [point, *(str(entries["keys"].get(k, ""))[:30] for k in keys)]
        for metric in shown:
            entry = entries.get(metric)
            cells.append(
                "-"
                if entry is None
                else f"{entry['mean']:.3g} ± {entry['std']:.2g} "
                f"({entry['min']:.3g}..{entry['max']:.3g})"
            )
        table.add_row(*cells)
    return table


def _cmd_compare(args: argparse.Namespace, console: Console) -> int:
    import json
    from pathlib import Path

    from orchestrator.sweep import HEADLINE_METRICS, load_aggregate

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
    if runs:
        summaries = [json.loads((p / "summary.json").read_text()) for p in runs]
        table = Table(title="Runs side by side")
        table.add_column("figure")
        for p in runs:
            table.add_column(p.name, justify="right")
        keys = [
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
        ]
        for key in keys:
            values = []
            for s in summaries:
                v = len(s.get("substitutions", [])) if key == "n_substitutions" else s.get(key)
                values.append(f"{v:.4g}" if isinstance(v, float) else str(v))
            table.add_row(key, *values)
        console.print(table)
    for p in sweeps:
        agg, keys = load_aggregate(p)
        console.print(_aggregate_table(agg, keys, p.name))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fleet", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a fleet from a config and record it")
    run.add_argument("config", help="a YAML run config (see configs/)")
    run.add_argument("--out", help="run folder (default runs/<name>-<time>-<id>)")
    run.add_argument(
        "--engine",
        choices=["process", "inprocess"],
        help="process: one OS process per glider over Zenoh (default); inprocess: the same "
        "code in this process, in virtual time (same record, several times faster)",
    )
    run.add_argument("--port", type=int, help="the embedded router's port (default: a free one)")
    run.add_argument(
        "--listen",
        default="127.0.0.1",
        help="address the router listens on (0.0.0.0 to accept other hosts)",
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
    compare.set_defaults(func=_cmd_compare)
    plot = sub.add_parser("plot", help="redraw a run folder's figures")
    plot.add_argument("run_dir")
    plot.set_defaults(func=_cmd_plot)
    bench = sub.add_parser("bench", help="benchmarks that print side-by-side tables")
    bench_sub = bench.add_subparsers(dest="bench", required=True)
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
    mpc.set_defaults(func=_cmd_bench_mpc)
    wire = bench_sub.add_parser("wire", help="bytes per message, codec time, quantization")
    wire.add_argument("--json", metavar="FILE", help="write the report as JSON")
    wire.add_argument("--repeats", type=int, default=2000, help="timed calls per message type")
    wire.set_defaults(func=_cmd_bench_wire)
    fleet = bench_sub.add_parser("fleet", help="fleets of N processes in real time")
    fleet.add_argument("--json", metavar="FILE", help="write the report as JSON")
    fleet.add_argument("--sizes", default="5,20,50,100", help="fleet sizes (default 5,20,50,100)")
    fleet.add_argument("--samples", type=int, default=60, help="samples per size (default 60)")
    fleet.add_argument("--config", default="configs/paper.yaml", help="the base config")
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
    soak = bench_sub.add_parser("soak", help="a long lossy mission in process, no fault injected")
    soak.add_argument("--samples", type=int, default=100_000, help="samples (default 100000)")
    soak.add_argument("--loss", type=float, default=0.4, help="Gilbert-Elliott loss rate")
    soak.add_argument("--burst", type=float, default=3.0, help="mean burst length (packets)")
    soak.add_argument("--seed", type=int, default=1, help="run seed (default 1)")
    soak.add_argument("--json", metavar="FILE", help="write the report as JSON")
    soak.set_defaults(func=_cmd_bench_soak)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``fleet`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    console = Console()
    if not console.is_terminal:  # a file or a pipe: do not squeeze tables into 80 columns
        console = Console(width=160)
    try:
        code: int = args.func(args, console)
    except FleetError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    except KeyboardInterrupt:
        console.print("[yellow]interrupted[/yellow]")
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
