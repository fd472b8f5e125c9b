"""``docs/PROTOCOL.md`` is what a stranger builds a client from: these tests fail when
the page and the code part ways.

What is derived from the code and compared with the page (keep these structures when
the protocol changes; the page's "Keeping this page true" section says the same):

- every registered message type (``MESSAGE_TYPES``) has a section ``### Type <code>:
  <Name>`` with a table ``| field | type | default | meaning |`` listing exactly the
  model's fields (``kind`` is never sent), each type in the notation of
  :func:`wire_type`, derived from the pydantic annotation and its bounds;
- each acoustic type also has a table ``| bits | field | repeat | encoding |`` whose
  widths, expanded for several horizons and view sizes, are the codec's packing
  (``Codec._field_widths``) and whose field names cover the model's;
- the named types: ``| named type | type | meaning |`` (``Pose``, ``Input``), the
  ``ChannelRow`` columns, the ``ViewEntry`` fields and the enum codes;
- the key table ``| key expression | payload | publisher | subscribers |`` holds
  exactly the key expressions :class:`FleetKeys` produces: its members, with the names
  the packages pass to ``keys.control(...)`` and ``keys.record(...)``;
- the worked examples: each JSON message encodes, with the documented key and fleet
  parameters, to the documented hex, which decodes back to it; the frame's bit
  breakdown is its bytes cut by the page's own bit table, and the annotated control
  bytes spell the message; the epoch and incarnation examples are the code's.

The last tests change the page's text and check that each check then fails.
"""

from __future__ import annotations

import ast
import enum
import functools
import inspect
import json
import re
import types
import typing
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import annotated_types as at
import pytest
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from fleet_agents.comm.bus import FleetKeys
from fleet_agents.comm.shim import ShimRecord
from fleet_agents.control.params import InputLimits
from fleet_agents.health.membership import epoch_of, newer, next_incarnation
from fleet_agents.wire import messages as m
from fleet_agents.wire.codec import ACOUSTIC_TAG_BYTES, Codec, ProtocolError

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "PROTOCOL.md"
PACKAGES = ("fleet_agents", "orchestrator")
TEXT = DOC.read_text(encoding="utf-8")

NAMED_TUPLES: dict[str, Any] = {"Pose": m.Pose, "Input": m.Input}
"""Named types of the page, written by name in the field tables."""
NAMED_ROWS: dict[str, Any] = {"ChannelRow": m.ChannelRow}
NAMED_MODELS: dict[str, type[BaseModel]] = {"ViewEntry": m.ViewEntry}
ENUMS: tuple[type[enum.IntEnum], ...] = (m.FaultStatus, m.MemberState)
FRAMING = frozenset({"version", "type", "n_view", "padding", "tag"})
"""Bit-table rows that are framing, not a model field."""
REPEATS = ("", "p", "n_view")

FIELDS_HEADER = ("field", "type", "default", "meaning")
BITS_HEADER = ("bits", "field", "repeat", "encoding")
KEYS_HEADER = ("key expression", "payload", "publisher", "subscribers")
NAMED_HEADER = ("named type", "type", "meaning")
ROW_HEADER = ("index", "column", "type", "meaning")
ENUM_HEADER = ("code", "name", "meaning")
PARAMS_HEADER = ("parameter", "value")
BREAKDOWN_HEADER = ("field", "bits", "raw", "value")
EPOCH_HEADER = ("held out R", "largest vehicle", "epoch")
SERIAL_HEADER = ("a", "b", "a newer than b", "next(a)")
TYPE_HEADING = re.compile(r"^Type (\d+): (\w+)$")


# -- the notation of the page's type column ------------------------------------------


def _number(value: Any) -> str:
    """``2^32-1``, ``2^31``, ``255``, ``1e9``, ``0.5``: bounds as the page writes them."""
    if isinstance(value, int) and not isinstance(value, bool):
        for exp in range(16, 65):
            if value == 1 << exp:
                return f"2^{exp}"
            if value == (1 << exp) - 1:
                return f"2^{exp}-1"
        return str(value)
    text = format(value, "g")
    return text.replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def _constraints(metadata: Iterable[Any]) -> list[Any]:
    out: list[Any] = []
    for item in metadata:
        if isinstance(item, FieldInfo):
            out.extend(item.metadata)
        else:
            out.append(item)
    return out


def _interval(constraints: Sequence[Any]) -> str:
    low, high, left, right = "-inf", "inf", "(", ")"
    for c in constraints:
        if isinstance(c, at.Ge):
            low, left = _number(c.ge), "["
        elif isinstance(c, at.Gt):
            low, left = _number(c.gt), "("
        elif isinstance(c, at.Le):
            high, right = _number(c.le), "]"
        elif isinstance(c, at.Lt):
            high, right = _number(c.lt), ")"
    return f"{left}{low}, {high}{right}"


def _length(constraints: Sequence[Any]) -> str:
    low = next((c.min_length for c in constraints if isinstance(c, at.MinLen)), 0)
    high = next((c.max_length for c in constraints if isinstance(c, at.MaxLen)), None)
    if high is None:
        return "" if low == 0 else f" len [{low}, inf)"
    return f" len [{low}, {_number(high)}]"


def wire_type(tp: Any, metadata: Iterable[Any] = (), *, named: bool = True) -> str:
    """The page's notation for annotation ``tp`` with pydantic ``metadata``:
    ``int [1, 255]``, ``float (0, 3600]``, ``bool``, ``str len [0, 200]``,
    ``bin len [1, 256]``, ``enum "a", "b"``, ``array len [0, 256] of T``, ``[T, T]``,
    ``T or null``, and by name the enums and the named types."""
    constraints = _constraints(metadata)
    if typing.get_origin(tp) is Annotated:
        base, *extra = typing.get_args(tp)
        return wire_type(base, [*constraints, *_constraints(extra)], named=named)
    if named and not constraints:
        for name, alias in {**NAMED_TUPLES, **NAMED_ROWS}.items():
            if tp == alias:
                return name
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType) and len(args) == 2 and type(None) in args:
        inner = args[0] if args[1] is type(None) else args[1]
        return f"{wire_type(inner, constraints)} or null"
    if origin is Literal:
        return "enum " + ", ".join(json.dumps(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"array{_length(constraints)} of {wire_type(args[0])}"
        return "[" + ", ".join(wire_type(a) for a in args) + "]"
    if tp is bool:
        return "bool"
    if tp is int or tp is float:
        return f"{tp.__name__} {_interval(constraints)}"
    if tp is str:
        return f"str{_length(constraints)}"
    if tp is bytes:
        return f"bin{_length(constraints)}"
    if isinstance(tp, type) and issubclass(tp, enum.IntEnum | BaseModel):
        return tp.__name__
    raise AssertionError(f"no notation for {tp!r}: extend wire_type and the page's conventions")


def _plain(value: Any) -> Any:
    if isinstance(value, enum.IntEnum):
        return int(value)
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value


def wire_default(info: FieldInfo) -> str:
    """``required``, or the default as JSON (an enum as its code)."""
    return "required" if info.is_required() else json.dumps(_plain(info.default))


def model_fields(model: type[BaseModel]) -> dict[str, tuple[str, str]]:
    """Field name: (type, default) of ``model`` as the page writes them (no ``kind``)."""
    return {
        name: (wire_type(info.annotation, info.metadata), wire_default(info))
        for name, info in model.model_fields.items()
        if name != "kind"
    }


# -- reading the page ----------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    heading: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Block:
    heading: str
    lang: str
    body: str


def _cell(text: str) -> str:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] == "`" and text.count("`") == 2:
        return text[1:-1]
    return text


def _cells(line: str) -> tuple[str, ...]:
    return tuple(_cell(c) for c in line.strip().strip("|").split("|"))


def parse(text: str) -> tuple[list[Table], list[Block], list[str]]:
    """The page's tables and fenced blocks (each with its nearest heading), and its
    headings."""
    tables: list[Table] = []
    blocks: list[Block] = []
    headings: list[str] = []
    heading = ""
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("```"):
            end = next((j for j in range(i + 1, len(lines)) if lines[j].startswith("```")), None)
            end = len(lines) if end is None else end
            blocks.append(Block(heading, line[3:].strip(), "\n".join(lines[i + 1 : end])))
            i = end + 1
            continue
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
            headings.append(heading)
        elif line.startswith("|") and i + 1 < len(lines) and set(lines[i + 1]) <= set("|-: "):
            header = _cells(line)
            rows = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(_cells(lines[i]))
                i += 1
            tables.append(Table(heading, header, tuple(rows)))
            continue
        i += 1
    return tables, blocks, headings


def _table(
    tables: list[Table], header: tuple[str, ...], heading: str | None = None
) -> Table | None:
    return next(
        (t for t in tables if t.header == header and heading in (None, t.heading)),
        None,
    )


def _row_problems(label: str, table: Table) -> list[str]:
    width = len(table.header)
    return [
        f"{label}: a row of the table under '{table.heading}' has {len(r)} cells, not {width}"
        for r in table.rows
        if len(r) != width
    ]


def field_problems(label: str, table: Table | None, model: type[BaseModel]) -> list[str]:
    """Each difference between a ``| field | type | default | meaning |`` table and
    ``model``, naming ``label`` and the field."""
    if table is None:
        return [f"{label}: no table {' | '.join(FIELDS_HEADER)}"]
    problems = _row_problems(label, table)
    want = model_fields(model)
    doc: dict[str, tuple[str, ...]] = {}
    for row in table.rows:
        if row[0] in doc:
            problems.append(f"{label}: field {row[0]!r} is listed twice")
        doc[row[0]] = row
    for name, (tp, default) in want.items():
        if name not in doc:
            problems.append(
                f"{label}: field {name!r} is missing from the page (the model: {tp}, "
                f"default {default})"
            )
            continue
        row = doc[name]
        if len(row) < 4:
            continue
        if row[1] != tp:
            problems.append(
                f"{label}: field {name!r}: the page says type {row[1]!r}, the model {tp!r}"
            )
        if row[2] != default:
            problems.append(
                f"{label}: field {name!r}: the page says default {row[2]!r}, the model {default!r}"
            )
        if not row[3]:
            problems.append(f"{label}: field {name!r} has no meaning on the page")
    problems.extend(
        f"{label}: field {name!r} is on the page but not in the model"
        for name in doc.keys() - want.keys()
    )
    return problems


# -- the checks ----------------------------------------------------------------------


def message_problems(text: str) -> list[str]:
    """Every registered type has its section and an exact field table."""
    tables, _, headings = parse(text)
    problems: list[str] = []
    found: dict[int, str] = {}
    for heading in headings:
        match = TYPE_HEADING.match(heading)
        if match:
            code = int(match.group(1))
            if code in found:
                problems.append(f"type {code}: documented twice")
            found[code] = match.group(2)
    for code, cls in sorted(m.MESSAGE_TYPES.items()):
        label = f"{cls.__name__} (type {code})"
        name = found.get(code)
        if name is None:
            problems.append(f"{label}: no section '### Type {code}: {cls.__name__}'")
            continue
        if name != cls.__name__:
            problems.append(f"type {code}: the page calls it {name}, the code {cls.__name__}")
        heading = f"Type {code}: {name}"
        problems.extend(field_problems(label, _table(tables, FIELDS_HEADER, heading), cls))
    for code in sorted(found.keys() - m.MESSAGE_TYPES.keys()):
        problems.append(f"the page documents type {code} ({found[code]}), which is not registered")
    return problems


@dataclass(frozen=True)
class BitRow:
    bits: str
    name: str
    repeat: str


def bit_rows(table: Table) -> list[BitRow]:
    return [BitRow(r[0], r[1], r[2].replace("×", "").strip()) for r in table.rows if len(r) >= 3]


def expand(rows: Sequence[BitRow], horizon: int, n_view: int) -> list[BitRow]:
    """The rows of one frame: each run of rows with the same repeat, repeated as a block
    (``p`` times, ``n_view`` times, or once)."""
    counts = {"": 1, "p": horizon, "n_view": n_view}
    out: list[BitRow] = []
    i = 0
    while i < len(rows):
        j = i + 1
        while rows[i].repeat and j < len(rows) and rows[j].repeat == rows[i].repeat:
            j += 1
        out.extend(list(rows[i:j]) * counts.get(rows[i].repeat, 1))
        i = j
    return out


def layout_problems(label: str, code: int, rows: Sequence[BitRow]) -> list[str]:
    """The page's bit table against the codec's packing, for several frame shapes."""
    problems = [
        f"{label}: bit row {r.name!r}: repeat {r.repeat!r} is none of {REPEATS}"
        for r in rows
        if r.repeat not in REPEATS
    ]
    fields = [r for r in rows if r.name not in ("padding", "tag")]
    bad = [r.name for r in fields if not r.bits.isdigit()]
    if bad or problems:
        return [*problems, *(f"{label}: bit row {n!r}: bits must be a number" for n in bad)]
    tail = [r.name for r in rows[len(fields) :]]
    if tail != ["padding", "tag"] or [r.name for r in rows[:2]] != ["version", "type"]:
        return [f"{label}: the bit table must open with version, type and end with padding, tag"]
    if (rows[0].bits, rows[1].bits) != ("3", "5"):
        problems.append(f"{label}: the header is version (3 bits) and type (5 bits)")
    if rows[-1].bits != str(8 * ACOUSTIC_TAG_BYTES):
        problems.append(
            f"{label}: the tag is {8 * ACOUSTIC_TAG_BYTES} bits, the page says {rows[-1].bits}"
        )
    shapes = [(h, n) for h in (1, 5, 15) for n in (0, 1, m.MAX_VIEW)]
    for horizon, n_view in shapes if code == m.StateBroadcast.TYPE else [(5, 0)]:
        frame = expand(fields, horizon, n_view)
        widths = [int(frame[0].bits) + int(frame[1].bits)] + [int(r.bits) for r in frame[2:]]
        packed = Codec(b"k" * 16, horizon)._field_widths(code, n_view)
        shape = f"p={horizon}, n_view={n_view}"
        if widths != packed:
            i = next(i for i in range(len(widths) + 1) if widths[i : i + 1] != packed[i : i + 1])
            name = frame[i + 1].name if i + 1 < len(frame) else "(end)"
            mine = str(widths[i]) if i < len(widths) else "no"
            theirs = str(packed[i]) if i < len(packed) else "no"
            problems.append(
                f"{label} ({shape}): field {i} ({name}): the page packs {mine} bits, "
                f"the codec {theirs}"
            )
            break
        pad = (-sum(widths)) % 8
        if rows[-2].bits != "0..7" and rows[-2].bits != str(pad):
            problems.append(
                f"{label} ({shape}): padding is {pad} bits, the page says {rows[-2].bits}"
            )
    names = {r.name.split(".")[0].split("[")[0] for r in fields} - FRAMING
    model = m.MESSAGE_TYPES[code]
    want = model_fields(model).keys()
    problems.extend(f"{label}: field {n!r} has no bits on the page" for n in sorted(want - names))
    problems.extend(
        f"{label}: bit row {n!r} is no field of the model" for n in sorted(names - want)
    )
    return problems


def bit_problems(text: str) -> list[str]:
    tables, _, _ = parse(text)
    problems: list[str] = []
    for code in sorted(m.ACOUSTIC_TYPES):
        cls = m.MESSAGE_TYPES[code]
        label = f"{cls.__name__} (type {code})"
        table = _table(tables, BITS_HEADER, f"Type {code}: {cls.__name__}")
        if table is None:
            problems.append(f"{label}: no table {' | '.join(BITS_HEADER)}")
            continue
        problems.extend(_row_problems(label, table))
        problems.extend(layout_problems(label, code, bit_rows(table)))
    return problems


def named_problems(text: str) -> list[str]:
    """Pose and Input, the ChannelRow columns, ViewEntry and the enum codes."""
    tables, _, _ = parse(text)
    problems: list[str] = []
    named = _table(tables, NAMED_HEADER)
    doc = {} if named is None else {r[0]: r[1] for r in named.rows if len(r) >= 2}
    for name, alias in NAMED_TUPLES.items():
        want = wire_type(alias, named=False)
        if doc.get(name) != want:
            problems.append(
                f"named type {name}: the page says {doc.get(name)!r}, the code {want!r}"
            )
    problems.extend(f"named type {n}: not in the code" for n in doc.keys() - NAMED_TUPLES.keys())
    for name, row_type in NAMED_ROWS.items():
        table = _table(tables, ROW_HEADER, name)
        columns = ShimRecord._fields[:-1]  # the receiver is the message's, not the row's
        items = typing.get_args(row_type)
        if len(columns) != len(items):
            problems.append(
                f"{name}: {len(items)} items, but ShimRecord has {len(columns)} columns"
            )
        want_rows = [
            (str(i), col, wire_type(t))
            for i, (col, t) in enumerate(zip(columns, items, strict=False))
        ]
        got = [] if table is None else [r[:3] for r in table.rows]
        for i in range(max(len(got), len(want_rows))):
            a = got[i] if i < len(got) else None
            b = want_rows[i] if i < len(want_rows) else None
            if a != b:
                problems.append(f"{name} column {i}: the page says {a}, the code {b}")
    for name, model in NAMED_MODELS.items():
        problems.extend(field_problems(name, _table(tables, FIELDS_HEADER, name), model))
    for cls in ENUMS:
        table = _table(tables, ENUM_HEADER, cls.__name__)
        got_codes = {} if table is None else {r[0]: r[1] for r in table.rows if len(r) >= 2}
        want_codes = {str(int(e)): e.name for e in cls}
        if got_codes != want_codes:
            problems.append(
                f"{cls.__name__}: the page's codes {got_codes}, the code's {want_codes}"
            )
    return problems


# -- key expressions -----------------------------------------------------------------

_RUN = "RUN"


def _placeholder(node: ast.expr) -> str | None:
    if isinstance(node, ast.Name):
        return f"<{node.id}>"
    if isinstance(node, ast.Attribute):
        return f"<{node.attr}>"
    return None


def _literal(node: ast.expr) -> str | None:
    """A key argument as the page writes it: a string, or an f-string whose fields are
    named by their last identifier (``f"ack/{self.vehicle}"`` is ``ack/<vehicle>``)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        parts = []
        for value in node.values:
            if isinstance(value, ast.Constant) and isinstance(value.value, str):
                parts.append(value.value)
            elif isinstance(value, ast.FormattedValue) and _placeholder(value.value):
                parts.append(_placeholder(value.value) or "")
            else:
                return None
        return "".join(parts)
    return None


@functools.cache
def _key_calls(label: str, source: str) -> tuple[tuple[str, int, str | None], ...]:
    """(method, line, literal argument or None) of every ``keys.<method>(...)`` call."""
    calls: list[tuple[str, int, str | None]] = []
    if "keys." not in source:  # (parsing only the files that can call one: fast)
        return ()
    for node in ast.walk(ast.parse(source, label)):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
            continue
        owner = node.func.value
        if (isinstance(owner, ast.Name) and owner.id == "keys") or (
            isinstance(owner, ast.Attribute) and owner.attr == "keys"
        ):
            arg = _literal(node.args[0]) if len(node.args) == 1 else None
            calls.append((node.func.attr, node.lineno, arg))
    return tuple(calls)


def key_arguments(sources: Iterable[tuple[str, str]], method: str) -> tuple[set[str], list[str]]:
    """The names passed to ``keys.<method>(...)`` in ``sources`` ((label, text) pairs),
    and a problem for each call whose argument is not a literal."""
    names: set[str] = set()
    problems: list[str] = []
    for label, source in sources:
        for name, line, arg in _key_calls(label, source):
            if name != method:
                continue
            if arg is None:
                problems.append(f"{label}:{line}: keys.{method}(...) with no literal name")
            else:
                names.add(arg)
    return names, problems


@functools.cache
def package_sources() -> tuple[tuple[str, str], ...]:
    files = sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))
    return tuple((str(p.relative_to(ROOT)), p.read_text(encoding="utf-8")) for p in files)


def produced_keys(sources: Iterable[tuple[str, str]]) -> tuple[set[str], list[str]]:
    """Every key expression :class:`FleetKeys` produces, ``<run>`` and each integer
    argument written as ``<parameter name>``; string arguments are the literals the
    ``sources`` pass (a method the test cannot enumerate is a problem)."""
    sources = list(sources)
    keys = FleetKeys(_RUN)
    out: set[str] = set()
    problems: list[str] = []
    for name, member in vars(FleetKeys).items():
        if name.startswith("_") or name == "root":  # the root is every key's prefix
            continue
        if isinstance(member, property):
            out.add(getattr(keys, name))
            continue
        if not callable(member):
            continue
        params = list(inspect.signature(member, eval_str=True).parameters.values())[1:]
        if [p.annotation for p in params] == [str]:
            names, bad = key_arguments(sources, name)
            problems.extend(bad)
            out.update(getattr(keys, name)(arg) for arg in names)
        elif all(p.annotation is int for p in params):
            sentinels = {str(901 + i): f"<{p.name}>" for i, p in enumerate(params)}
            key = getattr(keys, name)(*(int(s) for s in sentinels))
            out.add("/".join(sentinels.get(c, c) for c in key.split("/")))
        else:
            problems.append(f"FleetKeys.{name}: cannot enumerate its key expressions")
    prefix = f"{keys.root}/"
    problems.extend(f"{k}: does not start with {prefix}" for k in out if not k.startswith(prefix))
    return {"fleet/<run>/" + k[len(prefix) :] for k in out}, problems


def key_problems(text: str, sources: Iterable[tuple[str, str]]) -> list[str]:
    tables, _, _ = parse(text)
    table = _table(tables, KEYS_HEADER)
    if table is None:
        return [f"no key table {' | '.join(KEYS_HEADER)}"]
    produced, problems = produced_keys(sources)
    problems.extend(_row_problems("key table", table))
    concrete = {k for k in produced if "*" not in k}
    listed = {r[0] for r in table.rows}
    mentioned = {
        token
        for row in table.rows
        for cell in row
        for token in re.findall(r"`(fleet/[^`]*)`", cell) + ([cell] if "`" not in cell else [])
        if token.startswith("fleet/")
    }
    problems.extend(
        f"key {k}: produced by the code, not in the key table" for k in sorted(concrete - listed)
    )
    problems.extend(
        f"key {k}: in the key table, produced by no code" for k in sorted(listed - concrete)
    )
    problems.extend(
        f"key expression {k}: subscribed by the code, not in the key table"
        for k in sorted(produced - concrete - mentioned)
    )
    problems.extend(
        f"key expression {k}: in the key table, produced by no code"
        for k in sorted(mentioned - produced)
    )
    names = {cls.__name__ for cls in m.MESSAGE_TYPES.values()}
    for row in table.rows:
        payload = row[1] if len(row) > 1 else ""
        for token in re.findall(r"`(\w+)`", payload) or re.findall(r"^\w+$", payload):
            if token not in names:
                problems.append(f"key {row[0]}: payload {token} is no registered message")
    return problems


# -- worked examples -----------------------------------------------------------------


def example_codec(tables: list[Table]) -> Codec | None:
    """The codec of the examples' fleet (the page's parameter table), if the page has one."""
    params = _table(tables, PARAMS_HEADER)
    values = {} if params is None else {r[0]: r[1] for r in params.rows if len(r) == 2}
    names = ("K", "p", "v_min", "v_max", "s_min", "s_max", "w_max")
    if any(n not in values for n in names):
        return None
    limits = InputLimits(**{n: float(values[n]) for n in names[2:]})
    return Codec(bytes.fromhex(values["K"]), int(values["p"]), limits)


def _hex(data: bytes) -> str:
    """Bytes as the page's hex blocks write them: 16 a line."""
    pairs = data.hex(" ").split()
    return "\n".join(" ".join(pairs[i : i + 16]) for i in range(0, len(pairs), 16))


def _decoded(
    codec: Codec, blocks: list[Block], heading: str
) -> tuple[bytes, m.Message | None, list[str]]:
    """The example's bytes, what they decode to, and each difference from the page: the
    bytes must decode to the JSON, re-encode to themselves, and be what the JSON's
    message encodes to (so an example is updated by editing its JSON and taking the hex
    from the failure)."""
    label = f"'{heading}'"
    hexes = [b for b in blocks if b.heading == heading and b.lang == "hex"]
    docs = [b for b in blocks if b.heading == heading and b.lang == "json"]
    if len(hexes) != 1 or len(docs) != 1:
        return b"", None, [f"{label}: expected one hex and one json block"]
    data = bytes.fromhex("".join(hexes[0].body.split()))
    want = json.loads(docs[0].body)
    problems = []
    body = {k: v for k, v in want.items() if k != "type"}
    cls = m.MESSAGE_TYPES.get(want.get("type"))
    try:
        wire = None if cls is None else codec.encode(cls.model_validate_json(json.dumps(body)))
    except (ValidationError, ProtocolError) as exc:
        problems.append(f"{label}: the page's JSON is no message of this fleet: {exc}")
    else:
        if wire is None:
            problems.append(f"{label}: the JSON's type {want.get('type')!r} is not registered")
        elif wire != data:
            problems.append(f"{label}: the page's JSON encodes to\n{_hex(wire)}")
    try:
        msg = codec.decode(data)
    except ProtocolError as exc:
        return data, None, [*problems, f"{label}: the frame does not decode: {exc!r}"]
    got = {"type": msg.TYPE, **msg.model_dump(mode="json", exclude={"kind"})}
    if got != want:
        diff = sorted(k for k in want.keys() | got.keys() if want.get(k) != got.get(k))
        problems.append(f"{label}: decodes to {got}, the page says {want} (differ: {diff})")
    if codec.encode(msg) != data:
        problems.append(f"{label}: the decoded message re-encodes to other bytes")
    return data, msg, problems


def _cut(data: bytes, rows: Sequence[BitRow]) -> list[tuple[str, str, int]]:
    """(name, bits, raw value) of each field of frame ``data``, cut by ``rows`` (one
    frame's rows: :func:`expand`); the padding is what is left before the tag."""
    fields = [r for r in rows if r.name not in ("padding", "tag")]
    tag = 8 * ACOUSTIC_TAG_BYTES
    widths = [int(r.bits) for r in fields]
    widths += [8 * len(data) - sum(widths) - tag, tag]
    value, left = int.from_bytes(data, "big"), 8 * len(data)
    out = []
    for row, width in zip([*fields, *rows[-2:]], widths, strict=True):
        left -= width
        out.append((row.name, str(width), (value >> left) & ((1 << width) - 1)))
    return out


def _breakdown_problems(
    label: str, tables: list[Table], heading: str, data: bytes, msg: m.Message, horizon: int
) -> list[str]:
    """The breakdown table is the frame cut by the page's own bit table."""
    layout = _table(tables, BITS_HEADER, f"Type {msg.TYPE}: {type(msg).__name__}")
    breakdown = _table(tables, BREAKDOWN_HEADER, heading)
    if layout is None or breakdown is None:
        return [f"{label}: no bit table or no breakdown table"]
    n_view = len(msg.view) if isinstance(msg, m.StateBroadcast) else 0
    cut = _cut(data, expand(bit_rows(layout), horizon, n_view))
    got = [(r[0], r[1], int(r[2], 0)) for r in breakdown.rows if len(r) == 4]
    for i in range(max(len(got), len(cut))):
        a = got[i] if i < len(got) else None
        b = cut[i] if i < len(cut) else None
        if a != b:
            rows = "\n".join(f"| `{n}` | {w} | {v} | |" for n, w, v in cut)
            return [
                f"{label} breakdown row {i}: the page says {a}, the frame {b}; the frame's "
                f"rows (field, bits, raw):\n{rows}"
            ]
    return []


def _annotation_problems(label: str, blocks: list[Block], heading: str, data: bytes) -> list[str]:
    """The annotated bytes (a ``text`` block: bytes, two spaces, a comment) spell the frame."""
    spelled = "".join(
        re.split(r"\s{2,}", line.strip())[0].replace(" ", "")
        for b in blocks
        if b.heading == heading and b.lang == "text"
        for line in b.body.splitlines()
        if line.strip()
    )
    if spelled != data.hex():
        return [f"{label}: the annotated bytes are {spelled}, the frame {data.hex()}"]
    return []


def example_problems(text: str) -> list[str]:
    """Example 1 (an acoustic frame) and Example 2 (a control message)."""
    tables, blocks, headings = parse(text)
    codec = example_codec(tables)
    if codec is None:
        return [f"no example parameter table {' | '.join(PARAMS_HEADER)} (K, p, the bounds)"]
    problems: list[str] = []
    for number, acoustic in ((1, True), (2, False)):
        heading = next((h for h in headings if h.startswith(f"Example {number}:")), None)
        if heading is None:
            problems.append(f"no section '### Example {number}: ...'")
            continue
        label = f"'{heading}'"
        data, msg, more = _decoded(codec, blocks, heading)
        problems.extend(more)
        if msg is None or more:
            continue
        if acoustic:
            problems.extend(_breakdown_problems(label, tables, heading, data, msg, codec.horizon))
        else:
            problems.extend(_annotation_problems(label, blocks, heading, data))
    return problems


def _ints(cell: str) -> list[int]:
    return [int(x) for x in re.findall(r"\d+", cell)]


def arithmetic_problems(text: str) -> list[str]:
    """The epoch and incarnation examples are the code's."""
    tables, _, _ = parse(text)
    problems: list[str] = []
    epochs = _table(tables, EPOCH_HEADER)
    serials = _table(tables, SERIAL_HEADER)
    if epochs is None or serials is None:
        return ["no epoch or incarnation example table"]
    for r in epochs.rows:
        want = epoch_of(_ints(r[0]), int(r[1]))
        if int(r[2]) != want:
            problems.append(
                f"epoch of {r[0]} (largest {r[1]}): the page says {r[2]}, the code {want}"
            )
    for r in serials.rows:
        a, b = int(r[0]), int(r[1])
        verdict = "yes" if newer(a, b) else "no"
        if r[2] != verdict or int(r[3]) != next_incarnation(a):
            problems.append(
                f"incarnations {a}, {b}: the page says {r[2]}, next {r[3]}; the code "
                f"{verdict}, next {next_incarnation(a)}"
            )
    return problems


def path_problems(text: str) -> list[str]:
    """Every source file the page names exists."""
    paths = sorted(set(re.findall(r"`([\w/]+\.py)`", text)))
    return [f"{p}: the page names it, no such file" for p in paths if not (ROOT / p).is_file()]


CHECKS: dict[str, Callable[[str], list[str]]] = {
    "messages": message_problems,
    "bits": bit_problems,
    "named": named_problems,
    "keys": lambda text: key_problems(text, package_sources()),
    "examples": example_problems,
    "arithmetic": arithmetic_problems,
    "paths": path_problems,
}


# -- the tests -----------------------------------------------------------------------


@pytest.mark.parametrize("check", list(CHECKS))
def test_the_page_matches_the_code(check: str) -> None:
    problems = CHECKS[check](TEXT)
    assert not problems, "docs/PROTOCOL.md drifted:\n" + "\n".join(problems)


@pytest.mark.parametrize(
    ("tp", "expected"),
    [
        (m.VehicleId, "int [1, 255]"),
        (m.Sample | None, "int [0, 2^32-1] or null"),
        (Annotated[float, at.Gt(0.0), at.Le(3600.0)], "float (0, 3600]"),
        (Annotated[float, at.Ge(-1e7), at.Le(1e7)], "float [-1e7, 1e7]"),
        (tuple[m.VehicleId, ...], "array of int [1, 255]"),
        (Annotated[tuple[m.Pose, ...], at.MaxLen(3)], "array len [0, 3] of Pose"),
        (Literal["a", "b"], 'enum "a", "b"'),
        (Annotated[bytes, at.MinLen(1), at.MaxLen(256)], "bin len [1, 256]"),
        (m.Status, "FaultStatus"),
    ],
)
def test_the_notation(tp: Any, expected: str) -> None:
    assert wire_type(tp) == expected


def test_the_keys_are_derived_from_the_code() -> None:
    """Known answers: the derivation finds the keys the agents and the recorder use."""
    produced, problems = produced_keys(package_sources())
    assert not problems
    assert {
        "fleet/<run>/acoustic/<sender>",
        "fleet/<run>/acoustic/*",
        "fleet/<run>/control/ack/<vehicle>",
        "fleet/<run>/control/ack/*",
        "fleet/<run>/record/channel",
        "fleet/<run>/record/events",
        "fleet/<run>/chaos",
    } <= produced


def _section(text: str, heading: str) -> tuple[int, int]:
    start = text.index(f"# {heading}\n")
    end = text.find("\n#", start + len(heading) + 2)
    return start, len(text) if end < 0 else end


def _mutate(text: str, heading: str, old: str, new: str) -> str:
    start, end = _section(text, heading)
    part = text[start:end]
    assert old in part, f"the mutation's text {old!r} is not under {heading!r}"
    return text[:start] + part.replace(old, new, 1) + text[end:]


MUTATIONS = [
    ("messages", "Type 37: Telemetry", "| `target` |", "| `targte` |", "field 'target' is missing"),
    ("messages", "Type 37: Telemetry", "| `target` |", "| `targte` |", "'targte' is on the page"),
    (
        "messages",
        "Type 34: Ack",
        "`int [0, 256]`",
        "`int [0, 255]`",
        "Ack (type 34): field 'missing'",
    ),
    ("messages", "Type 34: Ack", "`false`", "`true`", "field 'deadline_missed': the page says"),
    (
        "messages",
        "Type 38: V0State",
        "Type 38: V0State",
        "Type 41: V0State",
        "no section '### Type 38",
    ),
    ("messages", "Type 40: FleetEvent", "Type 40: FleetEvent", "Type 40: Event", "calls it Event"),
    (
        "bits",
        "Type 1: StateBroadcast",
        "| 14 | `pose.heading`",
        "| 13 | `pose.heading`",
        "(pose.heading)",
    ),
    ("bits", "Type 1: StateBroadcast", "| 8 | `epoch` |", "| 8 | `epocj` |", "'epoch' has no bits"),
    (
        "bits",
        "Type 2: VehicleFaultNotice",
        "| 3 | `padding`",
        "| 4 | `padding`",
        "padding is 3 bits",
    ),
    (
        "named",
        "FaultStatus",
        "| 6 | `REJOINING`",
        "| 6 | `REJOIN`",
        "FaultStatus: the page's codes",
    ),
    ("named", "Named types", "`Pose` | `[float [-1e7", "`Pose` | `[float [-1e6", "named type Pose"),
    ("named", "ChannelRow", "| 12 | `per` |", "| 12 | `p` |", "ChannelRow column 12"),
    (
        "keys",
        "Key expressions",
        "`fleet/<run>/record/events`",
        "`fleet/<run>/record/<name>`",
        "record/events: produced",
    ),
    (
        "keys",
        "Key expressions",
        "`fleet/<run>/control/ack/*`",
        "`fleet/<run>/control/ack`",
        "ack/*: subscribed",
    ),
    ("keys", "Key expressions", "| `Telemetry` |", "| `Telemetri` |", "payload Telemetri"),
    ("examples", "Example 1: an acoustic frame", "21 03", "21 04", "does not decode"),
    ("examples", "Example 1: an acoustic frame", '"epoch": 2', '"epoch": 3', "differ: ['epoch']"),
    (
        "examples",
        "Example 1: an acoustic frame",
        "| `sender` | 8 | 3 |",
        "| `sender` | 8 | 4 |",
        "breakdown row 2",
    ),
    (
        "examples",
        "Type 1: StateBroadcast",
        "| 22 | `pose.x` |",
        "| 22 | `pose.X` |",
        "breakdown row 4",
    ),
    ("examples", "Example 2: a control message", "e1", "e2", "does not decode"),
    ("examples", "Example 2: a control message", '"sample": 41', '"sample": 42', "JSON encodes to"),
    (
        "examples",
        "Example 2: a control message",
        "a4 74 79 70 65                    fixstr",  # the annotated block's, not the hex's
        "a4 74 79 70 66                    fixstr",
        "annotated",
    ),
    ("paths", "Wire protocol, version 1", "wire/codec.py", "wire/codecs.py", "codecs.py: the"),
    ("arithmetic", "Epochs", "| `{2}` | 5 | 2 |", "| `{2}` | 5 | 4 |", "epoch of {2}"),
    ("arithmetic", "Incarnations", "| 0 | 255 | yes |", "| 0 | 255 | no |", "incarnations 0, 255"),
]


@pytest.mark.parametrize(("check", "heading", "old", "new", "expected"), MUTATIONS)
def test_a_drifted_page_fails(check: str, heading: str, old: str, new: str, expected: str) -> None:
    """Each check fails, naming what drifted, when the page is changed under it."""
    assert not CHECKS[check](TEXT)
    problems = CHECKS[check](_mutate(TEXT, heading, old, new))
    assert any(expected in p for p in problems), problems


def test_a_new_key_in_the_code_fails() -> None:
    """A key the code starts to use (``keys.record("v0")``) and the page does not list."""
    extra = ("new.py", 'bus.publish(self.keys.record("v0"), b"")\n')
    problems = key_problems(TEXT, [*package_sources(), extra])
    assert problems == ["key fleet/<run>/record/v0: produced by the code, not in the key table"]
    bad = ("new.py", "bus.publish(keys.control(name), b'')\n")
    assert "new.py:1: keys.control(...) with no literal name" in key_problems(TEXT, [bad])


def test_a_new_field_in_a_model_fails() -> None:
    """A field added to a model and not to the page (the next protocol change adds one)."""

    class Ack(m.Ack):
        seq: m.Sample = 0

    tables, _, _ = parse(TEXT)
    problems = field_problems("Ack", _table(tables, FIELDS_HEADER, "Type 34: Ack"), Ack)
    assert problems == [
        "Ack: field 'seq' is missing from the page (the model: int [0, 2^32-1], default 0)"
    ]
