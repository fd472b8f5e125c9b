"""The recorder: everything a run publishes, and the run folder it writes.

Files (CSV with a header row; pandas reads them with ``pd.read_csv`` and nothing else):

- ``telemetry.csv``: one row per vehicle and sample, true and measured pose, input,
  cost, solver status and iterations, leader, slot, target displacement, fault state and
  the formation error computed from ground truth. Deterministic in lockstep mode.
- ``telemetry_v0.csv``: the virtual leader's pose per sample.
- ``channel.csv``: every channel decision at every receiver (delivered or dropped and
  why, bytes, delay, outcome of decoding). Deterministic in lockstep mode.
- ``timing.csv``: wall-clock figures (solver time, deadline misses, barrier shortfall),
  kept apart so the deterministic files can be compared byte for byte.
- ``events.jsonl``, ``summary.json``, and the plots.

Rows are sorted (by sample then vehicle; channel rows by receiver, sender, sequence), and
floats are written with Python's shortest round-trip repr, so two identical runs write
identical bytes. Files are written to a temporary name and renamed.
"""

from __future__ import annotations

import csv
import io
import json
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fleet_agents.comm.bus import Bus, FleetKeys
from fleet_agents.control.kinematics import relative_displacement, wrap_angle
from fleet_agents.control.params import InputLimits
from fleet_agents.errors import RecordError
from fleet_agents.formation.hierarchy import ShapeSet, formation_for
from fleet_agents.wire.codec import Codec, ProtocolError
from fleet_agents.wire.messages import (
    OUT_OF_PLANE,
    Ack,
    ChannelRecords,
    FleetEvent,
    Hello,
    Message,
    Telemetry,
    V0State,
)
from orchestrator.files import write_json_atomic, write_text_atomic
from orchestrator.journal import Journal, read_journal

__all__ = ["TELEMETRY_COLUMNS", "Recorder", "error_split", "parse_removed", "substitutions"]

TELEMETRY_COLUMNS = [
    "sample",
    "time_s",
    "vehicle",
    "slot",
    "leader",
    "followed",
    "x",
    "y",
    "theta",
    "x_meas",
    "y_meas",
    "theta_meas",
    "v",
    "s",
    "w",
    "cost",
    "status",
    "iterations",
    "fault",
    "target_x",
    "target_y",
    "target_theta",
    "err_x",
    "err_y",
    "err_theta",
    "err_xy",
    "removed",
    "epoch",
    "incarnation",
]
CHANNEL_COLUMNS = [
    "sample",
    "receiver",
    "time_s",
    "sender",
    "seq",
    "kind",
    "bytes",
    "delivered",
    "reason",
    "delay_s",
    "arrival_s",
    "distance_m",
    "snr_db",
    "sinr_db",
    "per",
    "chaos",
    "outcome",
]
_RECORDED = (Telemetry, ChannelRecords, Ack, FleetEvent)
_COUNTED = 256
"""Samples whose record messages a recorder counts (:meth:`Recorder.records_of`)."""


def _identity(msg: Message) -> tuple[int, ...] | None:
    """What names a record message, so that the recorder keeps it once: every
    vehicle sends one telemetry row and one ack per sample, its channel decisions of a
    sample in numbered parts and its events of a sample numbered. ``None``: not a
    record (hellos)."""
    if isinstance(msg, Telemetry | Ack):
        return (msg.TYPE, msg.vehicle, msg.sample)
    if isinstance(msg, ChannelRecords):
        return (msg.TYPE, msg.receiver, msg.sample, msg.part)
    if isinstance(msg, FleetEvent):
        return (msg.TYPE, msg.vehicle, msg.sample, msg.index)
    return None


"""What the journal keeps: V0's record comes from the mission plan at the end."""
TIMING_COLUMNS = ["sample", "vehicle", "solve_ms", "deadline_missed", "barrier_missing"]


def _csv(columns: list[str], rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow(["" if v is None else v for v in row])
    return buf.getvalue()


class Recorder:
    """Subscribes to a run's telemetry, records and acks; writes the run folder.

    Callbacks run on Zenoh's threads: they only decode and append under a lock. ``on_ack``
    and ``on_hello`` (if given) are called with each decoded ack or hello, on that thread.
    """

    def __init__(
        self,
        bus: Bus | None,
        keys: FleetKeys,
        codec: Codec,
        on_ack: Callable[[Ack], None] | None = None,
        on_hello: Callable[[Hello], None] | None = None,
        journal: Path | None = None,
    ) -> None:
        self.keys, self.codec = keys, codec
        self.journal = None if journal is None else Journal(journal)
        self._lock = threading.Lock()
        self.telemetry: dict[tuple[int, int], Telemetry] = {}
        self.v0: dict[int, V0State] = {}
        self.channel: list[tuple[int, int, tuple[Any, ...]]] = []
        self.acks: dict[tuple[int, int], Ack] = {}
        self.events: list[dict[str, Any]] = []
        self.rejected = 0
        self.duplicates = 0
        self._heard: set[tuple[int, ...]] = set()
        self._on_ack, self._on_hello = on_ack, on_hello
        # record messages by sample, then vehicle: the newest _COUNTED samples only (the
        # lockstep barrier asks about the sample it is on; a mission may be days long)
        self._records: dict[int, dict[int, int]] = {}
        if bus is None:  # the in-process engine hands messages over with add()
            return
        for expr in (
            keys.truth_all,
            keys.record("channel"),
            keys.record("events"),
            keys.control("ack/*"),
            keys.control("hello"),
        ):
            bus.subscribe(expr, self._receive)

    def _receive(self, key: str, payload: bytes) -> None:
        try:
            msg = self.codec.decode(payload)
        except ProtocolError:
            with self._lock:
                self.rejected += 1
            return
        name = _identity(msg)
        if name is not None:
            with self._lock:
                if name in self._heard:  # a replay or a duplicate: recorded once
                    self.duplicates += 1
                    return
                self._heard.add(name)
        if isinstance(msg, Telemetry | FleetEvent | ChannelRecords):  # an agent's, counted
            vehicle = msg.receiver if isinstance(msg, ChannelRecords) else msg.vehicle
            with self._lock:
                counts = self._records.setdefault(msg.sample, {})
                counts[vehicle] = counts.get(vehicle, 0) + 1
                if len(self._records) > _COUNTED:  # samples come in order: the oldest
                    del self._records[next(iter(self._records))]
        self.add(msg)
        if isinstance(msg, Ack) and self._on_ack:
            self._on_ack(msg)
        elif isinstance(msg, Hello) and self._on_hello:
            self._on_hello(msg)

    def add(self, msg: Message) -> None:
        """Record one message (decoded from the bus, or handed over by the in-process
        engine); kinds that are not records are ignored."""
        with self._lock:
            self._keep(msg)
            if self.journal is not None and isinstance(msg, _RECORDED):
                self.journal.message(msg)

    def records_of(self, sample: int, vehicle: int) -> int:
        """How many record messages (Telemetry, FleetEvent, ChannelRecords) of
        ``vehicle`` for ``sample`` have arrived on the bus (compare with its ack's
        ``records``)."""
        return self._records.get(sample, {}).get(vehicle, 0)

    def _keep(self, msg: Message) -> None:
        if isinstance(msg, Telemetry):
            self.telemetry[(msg.sample, msg.vehicle)] = msg
        elif isinstance(msg, V0State):
            self.v0[msg.sample] = msg
        elif isinstance(msg, ChannelRecords):
            self.channel.extend((msg.sample, msg.receiver, row) for row in msg.rows)
        elif isinstance(msg, Ack):
            self.acks[(msg.sample, msg.vehicle)] = msg
        elif isinstance(msg, FleetEvent):
            self.events.append(
                {
                    "event": msg.event,
                    "sample": msg.sample,
                    "observer": msg.vehicle,
                    "subject": msg.subject,
                    "detail": msg.detail,
                }
            )

    def add_channel(self, sample: int, receiver: int, rows: list[tuple[Any, ...]]) -> None:
        """Record channel decisions without a message around them (in process)."""
        with self._lock:
            self.channel.extend((sample, receiver, row) for row in rows)
            if self.journal is not None:
                self.journal.channel(sample, receiver, rows)

    def event(self, kind: str, **fields: Any) -> None:
        """Append an event (written to events.jsonl)."""
        entry = {"t_wall": round(time.time(), 3), "event": kind, **fields}
        with self._lock:
            self.events.append(entry)
            if self.journal is not None:
                self.journal.event(entry)

    def flush(self) -> None:
        """Hand the journal what arrived since the last flush (the engines call this
        after every sample)."""
        with self._lock:
            if self.journal is not None:
                self.journal.flush()

    def close_journal(self, *, remove: bool) -> None:
        """Flush, fsync and close the journal; ``remove`` once the record files are
        written (a folder that keeps its journal was cut)."""
        with self._lock:
            if self.journal is not None:
                self.journal.close(remove=remove)
                self.journal = None

    @classmethod
    def from_journal(
        cls,
        path: Path,
        keys: FleetKeys,
        codec: Codec,
        on_bad: Callable[[RecordError], None] | None = None,
    ) -> Recorder:
        """A recorder holding what a journal holds (a run that was cut); ``on_bad``: see
        :func:`read_journal`."""
        recorder = cls(None, keys, codec)
        for entry in read_journal(path, on_bad):
            if isinstance(entry, Message):
                recorder._keep(entry)
            elif isinstance(entry, tuple):
                sample, receiver, rows = entry
                recorder.channel.extend((sample, receiver, row) for row in rows)
            else:
                recorder.events.append(entry)
        return recorder

    # -- writing ------------------------------------------------------------------------

    def write(
        self,
        run_dir: Path,
        meta: dict[str, Any],
        limits: InputLimits,
        transient: int,
        shapes: ShapeSet | None = None,
        faults: list[tuple[int, int, str]] | None = None,
        reform_error_m: float = 0.5,
    ) -> dict[str, Any]:
        """Write every file into ``run_dir``; returns the summary (also written).
        ``faults``: the injected faults, ``(vehicle, at_sample, kind)`` (the config's)."""
        with self._lock:
            telemetry = dict(self.telemetry)
            v0 = dict(self.v0)
            channel = list(self.channel)
            acks = dict(self.acks)
            events = list(self.events)
        tel_rows, errors, by_vehicle = self._telemetry_rows(telemetry, v0)
        write_text_atomic(run_dir / "telemetry.csv", _csv(TELEMETRY_COLUMNS, tel_rows))
        write_text_atomic(
            run_dir / "telemetry_v0.csv",
            _csv(
                ["sample", "time_s", "x", "y", "theta"],
                [[k, s.time_s, *s.pose] for k, s in sorted(v0.items())],
            ),
        )
        chan_rows = sorted(
            ([sample, receiver, *row] for sample, receiver, row in channel),
            key=lambda r: (r[1], r[3], r[4], r[0], str(r[16])),
        )
        write_text_atomic(run_dir / "channel.csv", _csv(CHANNEL_COLUMNS, chan_rows))
        timing = []
        for (k, v), tel in sorted(telemetry.items()):
            ack = acks.get((k, v))
            timing.append(
                [
                    k,
                    v,
                    tel.solve_ms,
                    bool(ack and ack.deadline_missed),
                    ack.missing if ack else -1,  # -1: no ack arrived for this row
                ]
            )
        write_text_atomic(run_dir / "timing.csv", _csv(TIMING_COLUMNS, timing))
        write_text_atomic(
            run_dir / "events.jsonl", "".join(json.dumps(e, sort_keys=True) + "\n" for e in events)
        )
        summary = self._summary(
            meta, telemetry, errors, by_vehicle, chan_rows, acks, limits, transient
        )
        if shapes is not None:
            summary["substitutions"] = substitutions(
                telemetry, errors, shapes, faults or [], reform_error_m
            )
        last = max((k for k, _ in telemetry), default=-1)  # a fault after it never fired
        fired = [f for f in faults or [] if f[1] <= last]
        summary.update(error_split(errors, transient, summary["substitutions"], fired))
        write_json_atomic(run_dir / "summary.json", summary)
        return summary

    def _telemetry_rows(
        self, telemetry: dict[tuple[int, int], Telemetry], v0: dict[int, V0State]
    ) -> tuple[list[list[Any]], dict[tuple[int, int], float], dict[int, list[Telemetry]]]:
        rows: list[list[Any]] = []
        errors: dict[tuple[int, int], float] = {}
        by_vehicle: dict[int, list[Telemetry]] = {}
        for (k, v), t in sorted(telemetry.items()):
            by_vehicle.setdefault(v, []).append(t)
            leader_pose: tuple[float, float, float] | None = None
            if t.leader == 0 and k in v0:
                leader_pose = v0[k].pose
            elif (k, t.leader) in telemetry:
                leader_pose = telemetry[(k, t.leader)].true_pose
            err: list[Any] = [None, None, None, None]
            if leader_pose is not None and t.fault not in OUT_OF_PLANE:
                e = relative_displacement(np.array(leader_pose), np.array(t.true_pose))
                e -= np.array(t.target)
                e[2] = wrap_angle(float(e[2]))
                exy = math.hypot(e[0], e[1])
                err = [float(e[0]), float(e[1]), float(e[2]), exy]
                errors[(k, v)] = exy
            rows.append(
                [
                    k,
                    t.time_s,
                    v,
                    t.slot,
                    t.leader,
                    t.followed,
                    *t.true_pose,
                    *t.measured_pose,
                    *t.u,
                    t.cost,
                    t.solver_status,
                    t.iterations,
                    int(t.fault),
                    *t.target,
                    *err,
                    "[" + ";".join(map(str, t.removed)) + "]",  # see parse_removed
                    t.epoch,
                    t.incarnation,
                ]
            )
        return rows, errors, by_vehicle

    def _summary(
        self,
        meta: dict[str, Any],
        telemetry: dict[tuple[int, int], Telemetry],
        errors: dict[tuple[int, int], float],
        by_vehicle: dict[int, list[Telemetry]],
        channel: list[list[Any]],
        acks: dict[tuple[int, int], Ack],
        limits: InputLimits,
        transient: int,
    ) -> dict[str, Any]:
        after = [e for (k, _), e in errors.items() if k >= transient]
        violations = 0
        for rows in by_vehicle.values():
            prev: np.ndarray | None = None
            for t in rows:
                u = np.array(t.u)
                if limits.violation(u[None, :], u if prev is None else prev) > 1e-9:
                    violations += 1
                prev = u
        positions: dict[int, list[tuple[int, float, float]]] = {}
        for (k, v), t in telemetry.items():
            if t.fault not in OUT_OF_PLANE:  # escaped vehicles are out of the plane
                positions.setdefault(k, []).append((v, t.true_pose[0], t.true_pose[1]))
        min_sep = math.inf
        for pts in positions.values():
            if len(pts) > 1:
                xy = np.array([(x, y) for _, x, y in pts])
                dist = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
                dist[np.diag_indices(len(xy))] = math.inf
                min_sep = min(min_sep, float(dist.min()))
        solve = [t.solve_ms for t in telemetry.values() if t.solver_status != "hold"]
        sent = sum(1 for a in acks.values() if a.sent_seq is not None)
        delivered = sum(1 for row in channel if row[16] == "accepted")
        return {
            **meta,
            "formation_rms_error": float(np.sqrt(np.mean(np.square(after)))) if after else None,
            "formation_max_error_after_transient": float(max(after)) if after else None,
            "transient_samples": transient,
            "constraint_violations": violations,
            "min_separation": None if math.isinf(min_sep) else min_sep,
            "msgs_sent": sent,
            "msgs_delivered": delivered,
            "channel_decisions": len(channel),
            "bytes_per_msg_max": max((int(row[6]) for row in channel), default=0),
            "solver_ms_median": float(np.median(solve)) if solve else None,
            "solver_ms_p99": float(np.percentile(solve, 99)) if solve else None,
            "deadline_misses": sum(1 for a in acks.values() if a.deadline_missed),
            "barrier_missing": sum(a.missing for a in acks.values()),
            "telemetry_rows": len(telemetry),
            **_cpu_per_sample(meta, len(telemetry)),
            "recorder_rejected": self.rejected,
            "recorder_duplicates": self.duplicates,
            "substitutions": [],
        }


def _cpu_per_sample(meta: dict[str, Any], rows: int) -> dict[str, Any]:
    """The agents' CPU per sample they ran (a telemetry row each): in real time a
    vehicle that falls behind skips samples, and the fleet's samples completed (those
    every vehicle reached) would count far fewer than were run."""
    if "agent_cpu_s" not in meta:
        return {}
    return {"cpu_ms_per_agent_sample": 1e3 * meta["agent_cpu_s"] / rows if rows else None}


def _rms(values: list[float]) -> float | None:
    return float(np.sqrt(np.mean(np.square(values)))) if values else None


def error_split(
    errors: dict[tuple[int, int], float],
    transient: int,
    subs: list[dict[str, Any]],
    faults: list[tuple[int, int, str]],
) -> dict[str, Any]:
    """The formation error (RMS over vehicles and samples, m) in three phases: after the
    start-up transient and before the first fault (the first injected, or the first
    sample a vehicle left the formation: its fault, or its detection when nothing was
    injected into it); from then until the last re-formation; and after it.
    A phase that did not happen is ``None`` (no fault: only the first; a fleet that
    never re-formed: no third)."""
    starts = [s["k_detected"] if s["k_fault"] is None else s["k_fault"] for s in subs]
    starts += [at for _, at, _ in faults]
    first = min(starts, default=None)
    ends = [s["k_reformed"] for s in subs]
    last = None if not subs or None in ends else max(ends)
    before, during, after = [], [], []
    for (k, _), e in errors.items():
        if k < transient:
            continue
        if first is None or k < first:
            before.append(e)
        elif last is None or k < last:
            during.append(e)
        else:
            after.append(e)
    return {
        "first_fault_sample": first,
        "reformed_sample": last,
        "formation_rms_before_fault": _rms(before),
        "formation_rms_reforming": _rms(during) if first is not None else None,
        "formation_rms_after_reform": _rms(after) if last is not None else None,
    }


def _departure(
    f: int,
    start: int,
    samples: list[int],
    survivors: Callable[[int, int], list[Telemetry]],
    errors: dict[tuple[int, int], float],
    reform_error_m: float,
) -> tuple[int, int, int | None, int | None] | None:
    """The first departure of ``f`` from sample ``start`` on: (detected, agreed,
    re-formed, recovered); None if no survivor holds it out again, or they never all do
    (a flicker, not a substitution)."""
    later = [k for k in samples if k >= start]
    detected = next((k for k in later if any(f in t.removed for t in survivors(k, f))), None)
    if detected is None:
        return None
    agreed = next(
        (
            k
            for k in later
            if k >= detected and survivors(k, f) and all(f in t.removed for t in survivors(k, f))
        ),
        None,
    )
    if agreed is None:
        return None
    reformed = next(
        (
            k
            for k in later
            if k >= agreed
            and all(errors.get((k, t.vehicle), math.inf) < reform_error_m for t in survivors(k, f))
        ),
        None,
    )
    recovered = next(
        (
            k
            for k in later
            if k > agreed and survivors(k, f) and all(f not in t.removed for t in survivors(k, f))
        ),
        None,
    )
    return detected, agreed, reformed, recovered


def substitutions(
    telemetry: dict[tuple[int, int], Telemetry],
    errors: dict[tuple[int, int], float],
    shapes: ShapeSet,
    faults: list[tuple[int, int, str]],
    reform_error_m: float,
) -> list[dict[str, Any]]:
    """Every departure of a vehicle from the formation (one entry each time it left:
    a vehicle re-admitted and lost again has two), from the record alone, in order of
    detection.

    ``kind`` and ``k_fault``: the injected fault's (``faults``: the last one injected
    into the vehicle between the end of its previous departure and this detection);
    failing that, ``kind`` is ``None`` and ``k_fault`` the first sample the vehicle is
    missing from the telemetry, if that is in the same window (else ``None``: it fell
    silent on the channel, or a false verdict); ``k_detected``:
    the first sample a survivor holds it out, ``detected_by`` the survivors that do
    then; ``slot``: the slot it left, ``moves``: ``[vehicle, from slot, to slot]`` of
    every vehicle that moved up into the gap (the first is the substitute), by the
    priority rules, before the fleet re-forms in the shape for one vehicle fewer;
    ``k_agreed``: the first sample from which every
    survivor does; ``k_reformed``: the first sample from then on at which every survivor's
    formation error is below ``reform_error_m``; ``recovered``: the first later sample at
    which no survivor holds it out (re-admitted), if any.
    """
    samples = sorted({k for k, _ in telemetry})
    by_sample: dict[int, dict[int, Telemetry]] = {}
    for (k, v), t in telemetry.items():
        by_sample.setdefault(k, {})[v] = t

    def survivors(k: int, f: int) -> list[Telemetry]:
        """The vehicles still in the formation at k, in id order: not f, not escaping,
        and not held out by most of the others (a deaf vehicle is no witness)."""
        rows = [
            t for v, t in sorted(by_sample[k].items()) if v != f and t.fault not in OUT_OF_PLANE
        ]
        # how many of the others hold each vehicle out (one pass: fleets of hundreds)
        held = Counter(v for o in rows for v in set(o.removed))
        return [
            t
            for t in rows
            if (held[t.vehicle] - (t.vehicle in t.removed)) * 2 < len(rows) - 1 or len(rows) <= 2
        ]

    out = []
    for f in sorted({f for t in telemetry.values() for f in t.removed}):
        present = [k for k in samples if f in by_sample[k]]
        missing = next(
            (k for k in samples if present and k > present[0] and f not in by_sample[k]), None
        )
        injected = sorted((at, kind) for v, at, kind in faults if v == f)
        start = samples[0] if samples else 0
        while True:  # one entry per time the vehicle left (it may come back and leave again)
            entry = _departure(f, start, samples, survivors, errors, reform_error_m)
            if entry is None:
                break
            detected, agreed, reformed, recovered = entry
            # the cause: the last fault injected into it from the start of this departure's
            # window to its detection (none: it fell silent, or a false verdict)
            cause = next(
                (c for c in reversed(injected) if start <= c[0] <= detected),
                (missing, None)
                if missing is not None and start <= missing <= detected
                else (None, None),
            )
            k_fault = cause[0]
            view = next((t.removed for t in survivors(agreed, f)), (f,))
            formation = formation_for(shapes, set(view) | {f})
            sub = next((s for s in formation.substitutions if s.faulty == f), None)
            out.append(
                {
                    "faulty": f,
                    "kind": cause[1],
                    "substitute": sub.substitute if sub else None,
                    "slot": sub.slot if sub else None,
                    "moves": [list(c) for c in sub.chain] if sub else [],
                    "detected_by": [t.vehicle for t in survivors(detected, f) if f in t.removed],
                    "k_fault": k_fault,
                    "k_detected": detected,
                    "k_agreed": agreed,
                    "k_reformed": reformed,
                    "recovered": recovered,
                    "detection_delay": None if k_fault is None else detected - k_fault,
                }
            )
            if recovered is None:
                break
            start = recovered + 1
    out.sort(key=lambda e: (e["k_detected"], e["faulty"]))
    return out


def parse_removed(text: str) -> tuple[int, ...]:
    """The vehicles of a ``removed`` cell of ``telemetry.csv``: ``[]``, ``[2]`` and
    ``[2;3]`` give ``()``, ``(2,)`` and ``(2, 3)``. The cell is always bracketed text, so
    ``pandas.read_csv`` reads the column as strings in every run (a lone id would read
    as a float, an empty cell as NaN). The cells of run folders written before the
    brackets (empty, ``2``, ``2;3``) parse the same way. Raises :class:`RecordError`
    for any other text."""
    body = text.strip()
    if body.startswith("[") and body.endswith("]"):
        body = body[1:-1]
    parts = body.split(";") if body else []
    if not all(p.isascii() and p.isdigit() for p in parts):
        raise RecordError(f"removed: expected vehicle ids like [2;3], got {text!r}")
    return tuple(int(p) for p in parts)
