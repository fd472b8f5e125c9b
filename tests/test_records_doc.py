"""``docs/RECORDS.md`` documents every record a run writes, and every column keeps its dtype.

Two short in-process runs (the paper's fault, which V4 substitutes; a lossy channel
with a partition, duplicates, corruption, reordering, a stop and a kill) are checked
against the tables of the data dictionary: every CSV column (exactly, in order) with the
dtype ``pandas.read_csv`` gives it, every ``summary.json`` and ``status.json`` key
(nested ones too) with its JSON type, every ``events.jsonl`` field and event kind, every
enumerated value that occurred. Event kinds and enumerated values the code can write but
these runs did not are collected from the code and must be documented too (there is no
registry of event kinds: the emitting sites are read). The checks are plain functions,
so a test can show that they fail on a doc with a row taken out.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from channel_models import REASONS
from fleet_agents.comm import shim
from fleet_agents.config import load_config
from fleet_agents.control.mpc import SolveStatus
from fleet_agents.errors import ProtocolError, RecordError
from fleet_agents.node import _COUNTED
from fleet_agents.wire.messages import MESSAGE_TYPES, ChaosCommand, FaultStatus
from orchestrator.inprocess import run_inprocess
from orchestrator.record import parse_removed
from orchestrator.resources import ResourceMonitor

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "RECORDS.md"
FILES = ("RUN_DIR/",)
CSV_FILES = ("telemetry.csv", "telemetry_v0.csv", "channel.csv", "timing.csv")
JSON_FILES = ("summary.json", "status.json")
EVENTS = "events.jsonl"

# a lossy run with chaos: a partition (views of several vehicles), duplicates (replays),
# corruption (rejections), reordering, a stop (resumed) and a kill
CHAOS = (
    "chaos=[{kind: partition, start_s: 10, end_s: 25, groups: [[1, 2], [3, 4, 5]]},"
    " {kind: duplicate, start_s: 30, end_s: 40, probability: 0.5},"
    " {kind: corrupt, start_s: 40, end_s: 50, probability: 0.5},"
    " {kind: reorder, start_s: 50, end_s: 55, max_delay_s: 2.0}]"
)
PROCESS_FAULTS = (
    "faults=[{vehicle: 4, at_sample: 52, kind: stop, duration: 2},"
    " {vehicle: 5, at_sample: 58, kind: kill}]"
)
RUNS = {
    "paper": ("paper.yaml", ("run.samples=90",), True),
    "lossy_chaos": ("lossy.yaml", ("run.samples=66", CHAOS, PROCESS_FAULTS), False),
}


def _quiet(_text: str) -> None:
    pass


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for name, (config, overrides, figures) in RUNS.items():
        folder = tmp_path_factory.mktemp("records") / name
        cfg = load_config(ROOT / "configs" / config, list(overrides))
        run_inprocess(cfg, folder, log=_quiet, figures=figures)
        out[name] = folder
    return out


# -- the doc's tables -------------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    """One table of the doc: its header and its rows by the name in their first cell."""

    header: tuple[str, ...]
    rows: dict[str, dict[str, str]]

    def names(self) -> list[str]:
        return list(self.rows)

    def cell(self, name: str, column: str) -> str:
        return self.rows[name][column]


_NAME = re.compile(r"^`([^`]+)`$")


def doc_tables(text: str) -> dict[tuple[str, ...], Table]:
    """Every table of the doc under its heading's id: the backticked words of the
    heading (see "How this page is checked" in the doc)."""
    tables: dict[tuple[str, ...], Table] = {}
    heading: tuple[str, ...] = ()
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#"):
            heading = tuple(re.findall(r"`([^`]+)`", line))
        elif line.startswith("|"):
            block = []
            while i < len(lines) and lines[i].startswith("|"):
                block.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            if heading:
                assert heading not in tables, f"two tables under the heading {heading}"
                header = tuple(block[0])
                rows: dict[str, dict[str, str]] = {}
                for cells in block[2:]:
                    assert len(cells) == len(header), f"{heading}: row {cells} has a stray |"
                    name = _NAME.match(cells[0])
                    assert name, f"{heading}: first cell {cells[0]!r} is not one `name`"
                    assert name.group(1) not in rows, f"{heading}: {name.group(1)} twice"
                    rows[name.group(1)] = dict(zip(header, cells, strict=True))
                tables[heading] = Table(header, rows)
            continue
        i += 1
    return tables


def _plain(cell: str) -> str:
    return cell.replace("`", "").strip()


# -- what a run folder holds against the doc ---------------------------------------------


def _dtype_ok(column: pd.Series, stated: str) -> bool:
    if stated == "str":  # pandas 3 reads strings as "str", pandas 2 as object
        strings = column.dtype == object or isinstance(column.dtype, pd.StringDtype)
        return bool(strings) and all(isinstance(v, str) and v != "" for v in column)
    return str(column.dtype) == stated


_JSON_TYPES: dict[str, type | tuple[type, ...]] = {
    "int": int,
    "float": float,
    "str": str,
    "bool": bool,
    "list": list,
    "object": dict,
    "map": dict,
}


def _type_ok(value: Any, stated: str) -> bool:
    base, nullable = stated.removesuffix(" or null"), stated.endswith(" or null")
    if value is None:
        return nullable
    if base not in _JSON_TYPES:
        return False
    if base in ("int", "float") and isinstance(value, bool):
        return False
    return isinstance(value, _JSON_TYPES[base])


def _check_values(
    tables: dict[tuple[str, ...], Table], where: tuple[str, ...], values: set[str], what: str
) -> list[str]:
    table = tables.get(where)
    if table is None:
        return [f"{' '.join(where)}: no table of values in the doc"]
    return [f"{what}: value {v!r} is not documented" for v in sorted(values - set(table.rows))]


def _check_json(
    tables: dict[tuple[str, ...], Table], where: tuple[str, ...], data: dict[str, Any]
) -> list[str]:
    """Every key of ``data`` documented under ``where`` with its type; nested objects
    and lists of objects under ``where + (key,)`` and ``where + (key + "[]",)``."""
    label = " ".join(where)
    table = tables.get(where)
    if table is None:
        return [f"{label}: no table in the doc"]
    problems = []
    for key, value in data.items():
        if key not in table.rows:
            problems.append(f"{label}: key {key!r} is not documented")
            continue
        stated = _plain(table.cell(key, "type"))
        if not _type_ok(value, stated):
            problems.append(f"{label}: {key!r} is {value!r}, the doc says {stated}")
        elif isinstance(value, dict) and stated.startswith("object"):
            problems += _check_json(tables, (*where, key), value)
        elif isinstance(value, list) and any(isinstance(e, dict) for e in value):
            for entry in value:
                problems += _check_json(tables, (*where, f"{key}[]"), entry)
    return problems


def undocumented(run_dir: Path, tables: dict[tuple[str, ...], Table]) -> list[str]:
    """Everything in the run folder the doc does not describe, or describes wrongly."""
    problems: list[str] = []
    files = tables.get(FILES)
    names = {p.name + ("/" if p.is_dir() else "") for p in run_dir.iterdir()}
    if files is None:
        problems.append("the doc has no table of the files of a run folder")
    else:
        problems += [f"file {n!r} is not documented" for n in sorted(names - set(files.rows))]
    for name in CSV_FILES:
        frame = pd.read_csv(run_dir / name)
        table = tables.get((name,))
        if table is None:
            problems.append(f"{name}: no table in the doc")
            continue
        columns = list(frame.columns)
        problems += [
            f"{name}: column {c} is not documented" for c in columns if c not in table.rows
        ]
        problems += [
            f"{name}: documented column {c} is not in the file"
            for c in table.rows
            if c not in columns
        ]
        if set(columns) == set(table.rows) and columns != table.names():
            problems.append(f"{name}: the file's columns are {columns}, the doc's order differs")
        for column in columns:
            if column not in table.rows:
                continue
            stated = _plain(table.cell(column, "dtype"))
            if not _dtype_ok(frame[column], stated):
                problems.append(
                    f"{name}: column {column} reads as {frame[column].dtype}, the doc says {stated}"
                )
            if (name, column) in tables:
                seen = {str(v) for v in frame[column].dropna()}
                problems += _check_values(tables, (name, column), seen, f"{name} {column}")
    for name in JSON_FILES:
        problems += _check_json(tables, (name,), json.loads((run_dir / name).read_text()))
    status = json.loads((run_dir / "status.json").read_text())
    problems += _check_values(
        tables, ("status.json", "state"), {status["state"]}, "status.json state"
    )
    events = [json.loads(line) for line in (run_dir / EVENTS).read_text().splitlines()]
    fields = tables.get((EVENTS,))
    keys = {k for e in events for k in e}
    if fields is None:
        problems.append(f"{EVENTS}: no table in the doc")
    else:
        problems += [
            f"{EVENTS}: key {k!r} is not documented" for k in sorted(keys - set(fields.rows))
        ]
    problems += _check_values(
        tables, (EVENTS, "event"), {e["event"] for e in events}, f"{EVENTS} event"
    )
    return list(dict.fromkeys(problems))  # once each (every entry of a list is checked)


def _tables() -> dict[tuple[str, ...], Table]:
    return doc_tables(DOC.read_text(encoding="utf-8"))


@pytest.mark.parametrize("name", sorted(RUNS))
def test_every_record_of_a_run_is_documented_with_its_dtype(
    runs: dict[str, Path], name: str
) -> None:
    assert undocumented(runs[name], _tables()) == []


def test_the_runs_write_what_the_checks_are_about(runs: dict[str, Path]) -> None:
    """The runs really hold the cases that used to change a column's dtype: no view, a
    view of one vehicle, of several; a channel without and with chaos."""
    views: set[tuple[int, ...]] = set()
    chaos: set[str] = set()
    for folder in runs.values():
        tel = pd.read_csv(folder / "telemetry.csv")
        views |= {parse_removed(v) for v in tel["removed"]}
        chaos |= set(pd.read_csv(folder / "channel.csv")["chaos"])
    assert () in views
    assert any(len(v) == 1 for v in views)
    assert any(len(v) > 1 for v in views)
    assert {"none", "partition", "duplicate", "corrupt", "reorder"} <= chaos
    paper = json.loads((runs["paper"] / "summary.json").read_text())
    assert [(s["faulty"], s["substitute"]) for s in paper["substitutions"]] == [(2, 4)]
    outcomes = set(pd.read_csv(runs["lossy_chaos"] / "channel.csv")["outcome"])
    assert {"accepted", "dropped", "replay"} <= outcomes
    assert any(o.startswith("rejected:") for o in outcomes)


def test_the_check_fails_on_an_undocumented_column_key_or_kind(runs: dict[str, Path]) -> None:
    text = DOC.read_text(encoding="utf-8")
    cuts = {
        "| `epoch` | int64 |": "telemetry.csv: column epoch is not documented",
        "| `outcome` | str |": "channel.csv: column outcome is not documented",
        "| `k_agreed` | int |": "summary.json substitutions[]: key 'k_agreed'",
        "| `msgs_sent` | int |": "summary.json: key 'msgs_sent'",
        "| `orchestrator_pid` | int |": "status.json: key 'orchestrator_pid'",
        "| `gone` | the vehicle judged |": "events.jsonl event: value 'gone'",
        "| `observer` | int |": "events.jsonl: key 'observer'",
        "| `4` | ESCAPING": "telemetry.csv fault: value '4'",
        "| `trajectories.png` |": "file 'trajectories.png'",
    }
    for row, expected in cuts.items():
        lines = [line for line in text.splitlines() if not line.startswith(row)]
        assert len(lines) == len(text.splitlines()) - 1, row
        problems = undocumented(runs["paper"], doc_tables("\n".join(lines)))
        assert any(p.startswith(expected) for p in problems), (row, problems)


def test_the_check_fails_on_a_wrong_dtype_or_type(runs: dict[str, Path]) -> None:
    text = DOC.read_text(encoding="utf-8")
    for before, after, expected in [
        ("| `removed` | str |", "| `removed` | float64 |", "telemetry.csv: column removed"),
        ("| `delivered` | bool |", "| `delivered` | str |", "channel.csv: column delivered"),
        ("| `snr_db` | float64 |", "| `snr_db` | str |", "channel.csv: column snr_db"),
        (
            "| `k_reformed` | int or null |",
            "| `k_reformed` | int |",
            "summary.json substitutions[]",
        ),
    ]:
        assert text.count(before) == 1, before
        problems = undocumented(runs["paper"], doc_tables(text.replace(before, after)))
        assert any(p.startswith(expected) for p in problems), (before, problems)


def test_the_check_catches_the_old_unstable_columns(runs: dict[str, Path], tmp_path: Path) -> None:
    """Written as before (``removed`` bare, ``2`` or empty; ``chaos`` empty without a
    rule), the paper run's columns read as floats, and the check says so."""
    folder = tmp_path / "old"
    shutil.copytree(runs["paper"], folder)
    for name, column, old in [
        ("telemetry.csv", "removed", lambda v: v.strip("[]")),
        ("channel.csv", "chaos", lambda v: "" if v == "none" else v),
    ]:
        frame = pd.read_csv(folder / name, dtype=str, keep_default_na=False)
        frame[column] = frame[column].map(old)
        frame.to_csv(folder / name, index=False)
    problems = undocumented(folder, _tables())
    for expected in (
        "telemetry.csv: column removed reads as float64",
        "channel.csv: column chaos reads as float64",
    ):
        assert any(p.startswith(expected) for p in problems), (expected, problems)


def test_the_doc_lists_the_engines_own_summary_keys() -> None:
    """The process engine's resource figures, which an in-process run does not write."""
    table = _tables()[("summary.json",)]
    assert set(ResourceMonitor().summary()) - set(table.rows) == set()


# -- what the code can write ---------------------------------------------------------------


def _source(relative: str) -> str:
    return (ROOT / relative).read_text(encoding="utf-8")


def _sources() -> dict[str, str]:
    paths = [*ROOT.glob("fleet_agents/**/*.py"), *ROOT.glob("orchestrator/**/*.py")]
    return {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8") for p in sorted(paths)}


_EMIT = re.compile(r"\b(NodeEvent|MembershipEvent|recorder\.event)\(\s*([^,]+?)\s*,", re.S)
_LITERAL = re.compile(r'^"(\w+)"$')
_EITHER = re.compile(r'^"(\w+)" if [^"]+ else "(\w+)"$')
_FDI = 'f"fdi_{verdict.status.name.lower()}"'


def emitted_event_kinds() -> tuple[set[str], list[str]]:
    """Every event kind the code can write to ``events.jsonl``, read from the places
    that make events (``NodeEvent``, ``MembershipEvent`` that the node logs, the
    recorder's own events, ``FleetEvent(event=...)``); and the places it cannot read."""
    kinds: set[str] = set()
    membership: set[str] = set()
    unread: list[str] = []
    fdi = set(
        re.findall(
            r"self\.status(?:, self\.detected_at)? = FaultStatus\.(\w+)",
            _source("fleet_agents/health/fdi.py"),
        )
    )
    assert fdi, "no FDI verdicts found in fleet_agents/health/fdi.py"
    for path, text in _sources().items():
        for call, arg in _EMIT.findall(text):
            target = membership if call == "MembershipEvent" else kinds
            if m := _LITERAL.match(arg):
                target.add(m.group(1))
            elif m := _EITHER.match(arg):
                target |= set(m.groups())
            elif call == "NodeEvent" and arg == "ev.kind":
                continue  # a membership event, logged unless counted (below)
            elif call == "NodeEvent" and arg == _FDI:
                kinds |= {f"fdi_{s.lower()}" for s in fdi}
            else:
                unread.append(f"{path}: {call}({arg}, ...)")
        for arg in re.findall(r"\bevent=([^,\n)]+)", text):
            if m := _LITERAL.match(arg.strip()):
                kinds.add(m.group(1))
            elif arg.strip() != "e.event":  # a NodeEvent handed on by the vehicle
                unread.append(f"{path}: event={arg}")
    return kinds | (membership - set(_COUNTED)), unread


def test_every_event_kind_the_code_emits_is_documented() -> None:
    kinds, unread = emitted_event_kinds()
    assert unread == [], "event kinds made in a way this test cannot read: document them here"
    assert {"fault_injected", "fdi_escaping", "faulty", "reformed", "run_started"} <= kinds
    assert not {"suspected", "ignored"} & kinds  # counted by the node, not logged
    documented = set(_tables()[(EVENTS, "event")].rows)
    assert sorted(kinds - documented) == []
    assert sorted(documented - kinds) == []  # no stale kind either


def _protocol_reasons() -> set[str]:
    out, todo = set(), [ProtocolError]
    while todo:
        cls = todo.pop()
        out.add(cls.reason)
        todo += cls.__subclasses__()
    return out


def code_values() -> dict[tuple[str, ...], set[str]]:
    """Every value the code can write in the enumerated columns and keys."""
    node, shim_src = _source("fleet_agents/node.py"), _source("fleet_agents/comm/shim.py")
    comm = set(re.findall(r'self\.comm(?:, self\.membership\.stepped_down)? = "(\w+)"', node))
    control = set(re.findall(r'_Control\(0, 0, 0, np\.zeros\(3\), u, None, 0\.0, "(\w+)"', node))
    default_kind = re.findall(r'_KINDS\.get\([^)]*?"([^"]+)"\)', shim_src)
    tags = set(re.findall(r'^\s*[\w, ]*\btag = .*"(\w+)"\s*$', shim_src, re.M))
    chaos_kinds = {
        cls.model_fields["kind"].default
        for cls in MESSAGE_TYPES.values()
        if issubclass(cls, ChaosCommand)
    }
    chaos_reasons = set(re.findall(r'^\s*[\w, ]*\breason\b.* = .*"(chaos_\w+)"', shim_src, re.M))
    returned = set(re.findall(r'return "([\w:]+)", ', shim_src))
    recorded = set(re.findall(r'self\._record\(.*"(\w+)"\)$', shim_src, re.M))
    assert 'f"rejected:{exc.reason}"' in shim_src
    states: set[str] = set()
    for path, text in _sources().items():
        if path.startswith("orchestrator"):
            for args in re.findall(r"(?:write_status|self\._status)\(([^()]*)\)", text):
                states |= set(re.findall(r'"(\w+)"', args))
    found = {
        "comm states": comm,
        "escaping status": control,
        "unknown frame kind": default_kind,
        "chaos tags": tags,
        "chaos reasons": chaos_reasons,
        "outcomes": returned,
        "dropped outcome": recorded,
        "status states": states,
    }
    for what, values in found.items():
        assert values, f"no {what} found in the code: the pattern needs updating"
    return {
        ("telemetry.csv", "fault"): {str(int(s)) for s in FaultStatus},
        ("telemetry.csv", "status"): {s.value for s in SolveStatus}
        | {f"comm_{c}" for c in comm if c}
        | control,
        ("channel.csv", "kind"): set(shim._KINDS.values()) | set(default_kind),
        ("channel.csv", "reason"): set(REASONS) | chaos_reasons,
        ("channel.csv", "chaos"): {"none"} | chaos_kinds | tags,
        ("channel.csv", "outcome"): returned
        | recorded
        | {f"rejected:{r}" for r in _protocol_reasons()},
        ("status.json", "state"): states,
    }


def test_every_value_the_code_can_write_is_documented() -> None:
    tables = _tables()
    for where, values in code_values().items():
        assert where in tables, where
        assert sorted(values - set(tables[where].rows)) == [], where


# -- the removed column -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("[]", ()),
        ("[2]", (2,)),
        ("[2;3]", (2, 3)),
        ("[1;10;12]", (1, 10, 12)),
        ("", ()),  # run folders written before the brackets
        ("2", (2,)),
        ("2;3", (2, 3)),
        (" [4] ", (4,)),
    ],
)
def test_parse_removed_reads_new_and_old_cells(text: str, expected: tuple[int, ...]) -> None:
    assert parse_removed(text) == expected


@pytest.mark.parametrize("text", ["2.0", "[2,3]", "[2;;3]", "[2", "nan", "[-1]", "[²]"])
def test_parse_removed_refuses_anything_else(text: str) -> None:
    with pytest.raises(RecordError, match=r"removed: expected vehicle ids like \[2;3\], got "):
        parse_removed(text)
