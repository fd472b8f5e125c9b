"""The ``fleet`` command line: help and version, bad input as one-line errors, warnings
for configs that cannot do what they ask, a closed pipe, tables that fit 100 columns,
and what sweeps and comparisons write."""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import shlex
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from fleet_agents.config import load_config, parse_config
from fleet_agents.errors import ConfigError
from orchestrator.cli import _aggregate_tables, _cmd_compare, build_parser, main
from orchestrator.sweep import HEADLINE_METRICS, load_sweep

ROOT = Path(__file__).parent.parent
PAPER = str(ROOT / "configs" / "paper.yaml")
FAST = ["--engine", "inprocess", "--set", "run.samples=10"]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """Every command and subcommand by its full name ("run", "bench mpc", ...)."""
    found = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():
                full = f"{parser.prog.removeprefix('fleet').strip()} {name}".strip()
                found[full] = child
                found.update(_subparsers(child))
    return found


def _parse_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """The one-line error argparse prints for ``argv`` (exit code 2, no traceback)."""
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err.strip().splitlines()[-1]


# -- help, version, no command ----------------------------------------------------------


def test_every_command_has_a_description_and_examples() -> None:
    commands = _subparsers(build_parser())
    assert {
        "run",
        "validate",
        "formation",
        "sweep",
        "compare",
        "plot",
        "bench",
        "bench mpc",
    } <= set(commands)
    for name, parser in commands.items():
        assert parser.description, name
        assert parser.epilog, name
        assert "example" in parser.epilog, name
        assert "fleet " in parser.epilog, name
        assert parser.formatter_class is argparse.RawDescriptionHelpFormatter, name


@pytest.mark.parametrize("command", [["run"], ["compare"], ["bench", "chaos"]])
def test_help_shows_the_examples_as_written(
    command: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main([*command, "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "\nexamples:\n  fleet " + " ".join(command) in out  # one example a line


def test_the_top_level_help_is_plain_text_with_examples(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "``" not in out  # not the module docstring's reST
    assert "glider fleets" in out
    assert "examples:\n  fleet " in out
    assert max(len(line) for line in out.splitlines()) <= 100


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"fleet {version('glider-fleet')}"


@pytest.mark.parametrize(
    ("argv", "usage"), [([], "usage: fleet "), (["bench"], "usage: fleet bench")]
)
def test_no_command_prints_the_help(
    argv: list[str], usage: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out.startswith(usage)
    assert "examples:" in captured.out
    assert "required" not in captured.out + captured.err


# -- bad command lines: one line, exit code 2, nothing started --------------------------


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("--port", "99999", "argument --port: expected a TCP port in 1..65535, got 99999"),
        ("--port", "0", "argument --port: expected a TCP port in 1..65535, got 0"),
        ("--port", "http", "argument --port: expected a TCP port in 1..65535, got 'http'"),
        (
            "--listen",
            "999.1.1.1",
            "argument --listen: expected an IPv4 address of this machine (127.0.0.1; 0.0.0.0 "
            "for all of them), got '999.1.1.1'",
        ),
        ("--listen", "localhost:7447", "got 'localhost:7447'"),
        # a documentation address (RFC 5737), no interface has it: the OS says why
        ("--listen", "192.0.2.1", "cannot listen on 192.0.2.1: Cannot assign requested address"),
        (
            "--out",
            "/proc/nope",
            "argument --out: cannot create the run folder /proc/nope: No such file or directory",
        ),
    ],
)
def test_bad_run_options_are_one_line_errors(
    option: str, value: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    line = _parse_error(["run", PAPER, option, value, *FAST], capsys)
    assert line.startswith("fleet run: error: ")
    assert message in line


def test_an_out_folder_under_a_file_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "file").write_text("")
    line = _parse_error(["run", PAPER, "--out", str(tmp_path / "file" / "run"), *FAST], capsys)
    assert "cannot create the run folder" in line
    assert line.endswith(": Not a directory")
    line = _parse_error(["run", PAPER, "--out", str(tmp_path / "file"), *FAST], capsys)
    assert line.endswith("exists and is not a folder")


def test_checking_the_out_folder_leaves_nothing_behind(tmp_path: Path) -> None:
    args = build_parser().parse_args(["run", PAPER, "--out", str(tmp_path / "a" / "b" / "run")])
    assert args.out == str(tmp_path / "a" / "b" / "run")
    assert list(tmp_path.iterdir()) == []


def test_a_good_port_and_address_pass() -> None:
    args = build_parser().parse_args(["run", PAPER, "--port", "7447", "--listen", "0.0.0.0"])
    assert (args.port, args.listen) == (7447, "0.0.0.0")


# -- a closed pipe ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [["formation", PAPER, "--json"], ["formation", PAPER], ["validate", PAPER], ["--help"]],
    ids=["print", "rich", "validate", "argparse"],
)
def test_a_closed_pipe_ends_the_command_quietly(argv: list[str]) -> None:
    """``fleet formation ... --json | head -c 10``, made deterministic: the reader is gone
    before the first byte is written."""
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "orchestrator.cli", *argv],
            cwd=ROOT,
            stdout=write,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
            check=False,
        )
    finally:
        os.close(write)
    assert proc.stderr == ""
    assert proc.returncode in (0, 141)


def test_head_of_the_json_formation() -> None:
    """The same through a real ``head -c 10``: ten bytes, no traceback."""
    proc = subprocess.run(
        f"{shlex.quote(sys.executable)} -m orchestrator.cli formation {shlex.quote(PAPER)} "
        "--json | head -c 10",
        shell=True,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.stdout == '{\n  "remov'
    assert proc.stderr == ""


# -- configs that are wrong, or cannot do what they ask ----------------------------------


@pytest.mark.parametrize("text", ["", "\n", "# only a comment\n"])
def test_an_empty_config_file_is_an_error(
    tmp_path: Path, text: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "empty.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="expected a mapping with keys among run, fleet"):
        load_config(path)
    assert main(["validate", str(path)]) == 2
    out = capsys.readouterr().out
    assert f"error: {path}: expected a mapping with keys among run, fleet, sensors" in out
    assert out.rstrip().endswith("got an empty file")
    assert len(out.strip().splitlines()) == 1


def test_an_explicit_empty_mapping_is_still_the_defaults(tmp_path: Path) -> None:
    path = tmp_path / "defaults.yaml"
    path.write_text("{}\n")
    assert load_config(path) == parse_config({})


def test_config_warnings_name_the_key_and_the_reason() -> None:
    config = parse_config(
        {
            "run": {"samples": 150, "transient_samples": 150},
            "faults": [
                {"vehicle": 2, "at_sample": 75, "kind": "kill"},
                {"vehicle": 3, "at_sample": 400, "kind": "kill"},
            ],
            "chaos": [
                {"kind": "blackout", "start_s": 10, "end_s": 20, "vehicle": 1},
                {"kind": "blackout", "start_s": 150, "end_s": 160, "vehicle": 1},
                {"kind": "blackout", "start_s": 30, "end_s": 30, "vehicle": 1},
            ],
        }
    )
    assert config.warnings() == [
        "faults.1.at_sample: 400 >= run.samples 150: it can never fire",
        "chaos.1.start_s: 150 s >= the run's end at 150 s (run.samples x run.sample_period_s): "
        "it can never act",
        "chaos.2: end_s = start_s = 30 s, an empty window: it can never act",
        "run.transient_samples: 150 >= run.samples 150: every sample is in the transient, so "
        "formation_rms_error and formation_max_error_after_transient come out empty",
    ]


@pytest.mark.parametrize(
    ("bitrate", "period", "every"), [(80.0, 1.0, 4), (260.0, 1.0, 2), (80.0, 2.0, 2)]
)
def test_a_modem_slower_than_a_broadcast_per_sample_is_warned_of(
    bitrate: float, period: float, every: int
) -> None:
    """A broadcast with the view a fault adds takes more than a sample on the air: the
    fleet judges silences in broadcasts of that many samples (the membership's pace),
    so a dead vehicle is found that many times later; the warning says so, and what
    would give a broadcast per sample. At 300 bps (or 80 bps every 4 s) there is
    nothing to say."""
    config = parse_config({"channel": {"bitrate_bps": bitrate}, "run": {"sample_period_s": period}})
    assert config.broadcast_pace() == every
    (warning,) = config.warnings()
    assert warning.startswith(f"channel.bitrate_bps: {bitrate:g} bps puts a state broadcast")
    assert f"broadcast only every {every} samples" in warning
    assert f"found {every}x later" in warning
    assert "(a broadcast per sample needs at least " in warning
    for fast in (
        parse_config({"channel": {"bitrate_bps": 300.0}, "run": {"sample_period_s": period}}),
        parse_config({"channel": {"bitrate_bps": 80.0}, "run": {"sample_period_s": 4.0}}),
    ):
        assert fast.warnings() == []
        assert fast.broadcast_pace() == 1


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_the_shipped_configs_have_no_warnings(path: Path) -> None:
    assert load_config(path).warnings() == []


def test_validate_prints_the_warnings_on_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", PAPER, "--set", "faults.0.at_sample=400"]) == 0
    captured = capsys.readouterr()
    assert f"warning: {PAPER}: faults.0.at_sample: 400 >= run.samples 150: it can never fire" in (
        captured.err
    )
    assert "valid (config hash" in captured.out
    assert main(["validate", PAPER]) == 0
    assert "warning" not in capsys.readouterr().err


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A 10-sample paper run in process (its fault at 75 and transient of 30 fall
    outside it), with what ``fleet run`` wrote on stderr."""
    out = tmp_path_factory.mktemp("runs") / "paper-short"
    proc = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "run", PAPER, *FAST, "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return out, proc.stderr


def test_run_warns_and_the_warned_figures_are_empty(short_run: tuple[Path, str]) -> None:
    out, err = short_run
    assert "warning:" in err
    assert "faults.0.at_sample: 75 >= run.samples 10: it can never fire" in err
    assert "run.transient_samples: 30 >= run.samples 10" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["substitutions"] == []
    assert summary["formation_rms_error"] is None
    assert summary["formation_max_error_after_transient"] is None


def test_run_on_a_sweep_file_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    sweep = str(ROOT / "configs" / "sweeps" / "loss.yaml")
    for command in (["run", sweep, *FAST], ["validate", sweep], ["formation", sweep]):
        assert main(command) == 2
        out = capsys.readouterr().out
        assert (
            f"error: {sweep}: this is a sweep file, not a run config: use fleet sweep {sweep}"
            in (out)
        )
        assert "unknown key" not in out


def test_sweep_on_a_run_config_says_so() -> None:
    with pytest.raises(ConfigError, match=r"this is a run config, not a sweep file: use fleet run"):
        load_sweep(PAPER)


def test_a_typo_in_a_run_config_is_not_called_a_sweep(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "typo.yaml"
    path.write_text("runn: {samples: 3}\n")
    assert main(["validate", str(path)]) == 2
    out = capsys.readouterr().out
    assert "runn: unknown key (did you mean 'run'?)" in out
    assert "sweep" not in out


# -- tables at 100 columns ----------------------------------------------------------------


def _render(tables: list[Any], width: int) -> str:
    buf = io.StringIO()
    console = Console(file=buf, width=width, force_terminal=False, color_system=None)
    for table in tables:
        console.print(table)
    return buf.getvalue()


def _loss_aggregate() -> list[dict[str, Any]]:
    """Six points of a loss sweep, every headline metric, realistic magnitudes."""
    scale = {"msgs_delivered": 3123.0, "solver_ms_p99": 17.9, "wall_s": 31.4}
    agg = []
    for i in range(6):
        for metric in HEADLINE_METRICS:
            mean = scale.get(metric, 0.1234567) * (1 + i / 7)
            agg.append(
                {
                    "point": f"p{i:03d}-loss_rate=0.{i}",
                    "channel.loss.loss_rate": 0.1 * i,
                    "metric": metric,
                    "n": 3,
                    "mean": mean,
                    "std": mean / 9.0,
                    "min": mean * 0.81234,
                    "max": mean * 1.23456,
                }
            )
    return agg


def test_the_sweep_table_fits_100_columns_and_cuts_no_number() -> None:
    agg = _loss_aggregate()
    text = _render(_aggregate_tables(agg, ["channel.loss.loss_rate"], "loss", 100), 100)
    assert max(len(line) for line in text.splitlines()) <= 100
    assert "…" not in text
    lines = text.splitlines()
    for a in agg:  # every number whole, on one line of the table
        mean = f"{a['mean']:.3g} ± {a['std']:.2g}"
        spread = f"({a['min']:.3g}..{a['max']:.3g})"
        assert any(mean in line for line in lines), mean
        assert any(spread in line for line in lines), spread
    for word in ("formation", "RMS", "transient", "substitutions", "wall"):
        assert word in text  # the headers wrap at spaces, whole words
    assert "p005" in text
    # wide enough: one table, as before
    assert len(_aggregate_tables(agg, ["channel.loss.loss_rate"], "loss", 200)) == 1


def _fake_run(folder: Path, **summary: Any) -> Path:
    folder.mkdir(parents=True)
    figures = {
        "n_vehicles": 5,
        "samples": 150,
        "samples_completed": 150,
        "engine": "inprocess",
        "clock": "lockstep",
        "seed": 1,
        "formation_rms_error": 0.123456,
        "formation_max_error_after_transient": 0.5,
        "msgs_delivered": 2900,
        "channel_decisions": 3000,
        "solver_ms_median": 0.25,
        "solver_ms_p99": 0.9,
        "wall_s": 4.5,
        "msgs_sent": 750,
        "substitutions": [{"faulty": 2}],
        **summary,
    }
    (folder / "summary.json").write_text(json.dumps(figures))
    return folder


def _compare(argv: list[str], width: int = 100) -> str:
    buf = io.StringIO()
    console = Console(file=buf, width=width, force_terminal=False, color_system=None)
    assert _cmd_compare(build_parser().parse_args(["compare", *argv]), console) == 0
    return buf.getvalue()


def test_the_compare_table_fits_100_columns(tmp_path: Path) -> None:
    names = [f"paper-20261217-10150{i}-1a2b" for i in range(5)]
    runs = [str(_fake_run(tmp_path / name)) for name in names]
    text = _compare(runs)
    assert max(len(line) for line in text.splitlines()) <= 100
    assert "…" not in text
    for key in ("formation_max_error_after_transient", "loss_rate_measured", "deadline_misses"):
        assert key in text  # the figures keep their summary.json names
    assert "0.1235" in text
    assert "0.03333" in text  # measured loss: 1 - 2900 / 3000


def test_compare_warns_about_different_lengths_and_clocks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _fake_run(tmp_path / "a")
    b = _fake_run(tmp_path / "b", samples=300, samples_completed=300, clock="realtime")
    assert main(["compare", str(a), str(b)]) == 0
    err = capsys.readouterr().err
    assert "warning: the runs differ in length: 150 samples: a; 300 samples: b" in err
    assert "warning: the runs differ in clock: lockstep: a; realtime: b" in err
    c = _fake_run(tmp_path / "c")
    assert main(["compare", str(a), str(c)]) == 0
    assert "warning" not in capsys.readouterr().err


def test_compare_warns_about_runs_on_other_software(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Another BLAS kernel or package version: the same config and seed may not give
    the same record. A record from before the environment was kept is left out."""
    from orchestrator.environment import record_facts, run_environment

    here = run_environment()
    other = {
        **here,
        "packages": {**here["packages"], "numpy": "1.26.4"},
        "blas": [{"library": "openblas", "version": "0.3.27", "kernel": "SkylakeX", "threads": 2}],
    }
    a = _fake_run(tmp_path / "a", environment=here)
    b = _fake_run(tmp_path / "b", environment=other)
    old = _fake_run(tmp_path / "old")
    assert main(["compare", str(a), str(b), str(old)]) == 0
    err = capsys.readouterr().err
    numpy = here["packages"]["numpy"]
    assert f"warning: the runs differ in numpy: {numpy}: a; 1.26.4: b" in err
    kernel = record_facts(here)["BLAS kernel"]  # one per library and kernel: "openblas Haswell"
    assert f"the runs differ in BLAS kernel: {kernel}: a; openblas SkylakeX: b" in err
    assert "python" not in err
    assert "old" not in err
    c = _fake_run(tmp_path / "c", environment=here)
    assert main(["compare", str(a), str(c), str(old)]) == 0
    assert "warning" not in capsys.readouterr().err
    # another program loaded another BLAS library beside numpy's, with the same kernel
    more = here["blas"] + [{**lib, "version": "0.0.1"} for lib in here["blas"]]
    d = _fake_run(tmp_path / "d", environment={**here, "blas": more[::-1]})
    assert main(["compare", str(a), str(d)]) == 0
    assert "warning" not in capsys.readouterr().err


def test_a_run_records_what_it_ran_on(short_run: tuple[Path, str]) -> None:
    """The run_started event and summary.json give the same environment, with numpy's
    BLAS kernel in it (the one fleet_agents pins on x86-64 machines with AVX2)."""
    from fleet_agents.reproducible import BLAS_CORE, cpu_flags

    run, _ = short_run
    summary = json.loads((run / "summary.json").read_text())
    events = [json.loads(line) for line in (run / "events.jsonl").open()]
    (started,) = [e for e in events if e["event"] == "run_started"]
    env = summary["environment"]
    assert started["environment"] == env
    assert env["packages"]["numpy"] == version("numpy")
    assert env["packages"]["glider-fleet"] is not None
    kernels = {b["kernel"] for b in env["blas"] if b["library"] == "openblas"}
    if "avx2" in cpu_flags() and os.environ.get("OPENBLAS_CORETYPE", BLAS_CORE) == BLAS_CORE:
        assert kernels == {BLAS_CORE}


def test_compare_writes_csv_and_json(tmp_path: Path, short_run: tuple[Path, str]) -> None:
    run, _ = short_run
    other = _fake_run(tmp_path / "other")
    table, report = tmp_path / "compare.csv", tmp_path / "compare.json"
    args = [str(run), str(other), "--csv", str(table), "--json", str(report)]
    assert main(["compare", *args]) == 0
    rows = list(csv.DictReader(table.open()))
    value = {(r["source"], r["figure"]): r["value"] for r in rows}
    assert value[(str(run), "samples_completed")] == "10"
    assert value[(str(other), "formation_rms_error")] == "0.123456"
    assert value[(str(run), "formation_rms_error")] == ""
    assert value[(str(other), "seed")] == "1"
    data = json.loads(report.read_text())
    assert [r["path"] for r in data["runs"]] == [str(run), str(other)]
    assert data["runs"][0]["figures"]["engine"] == "inprocess"
    assert data["runs"][1]["figures"]["n_substitutions"] == 1
    assert data["warnings"] == [
        "the runs differ in length: 10 samples: paper-short; 150 samples: "
        "other (counts and times grow with it)"
    ]


def test_compare_reports_an_unwritable_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _fake_run(tmp_path / "a")
    (tmp_path / "file").write_text("")
    assert main(["compare", str(a), "--csv", str(tmp_path / "file" / "x.csv")]) == 2
    assert "error: --csv: cannot write" in capsys.readouterr().out


# -- sweeps: ids, resume ------------------------------------------------------------------


@pytest.mark.processes
def test_a_resumed_sweep_says_what_it_skipped_and_seeds_are_integers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(
        f"name: tiny\nbase: {PAPER}\n"
        'set: ["run.samples=6", "faults=[]", "run.transient_samples=2"]\n'
        "grid: {controller.horizon: [3]}\nseeds: 2\njobs: 2\nengine: inprocess\n"
    )
    out = tmp_path / "out"
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0
    first = capsys.readouterr().out
    assert "2 of 2 runs finished in" in first
    assert "skipped" not in first
    with (out / "results.csv").open() as fh:
        assert [r["seed"] for r in csv.DictReader(fh)] == ["1", "2"]
    assert main(["sweep", str(sweep), "--out", str(out)]) == 0
    again = capsys.readouterr().out
    assert "resuming: 2 of 2 runs already finished, skipped" in again
    assert "2 of 2 runs finished (2 already done: skipped) in" in again


def test_a_sweep_prints_the_warnings_of_its_points(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from orchestrator.sweep import sweep_warnings

    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(
        f"name: w\nbase: {PAPER}\nset: ['run.samples=50']\n"
        "grid: {run.transient_samples: [5, 60]}\n"
    )
    assert sweep_warnings(*load_sweep(sweep)) == [
        "faults.0.at_sample: 75 >= run.samples 50: it can never fire (every point)",
        "run.transient_samples: 60 >= run.samples 50: every sample is in the transient, so "
        "formation_rms_error and formation_max_error_after_transient come out empty (point 1)",
    ]
    assert main(["sweep", str(sweep), "--out", "/proc/nope/sweep"]) == 2
    captured = capsys.readouterr()
    assert f"warning: {sweep}: faults.0.at_sample: 75" in captured.err
    assert "error: /proc/nope/sweep: cannot create the sweep folder: No such file or directory" in (
        captured.out
    )
