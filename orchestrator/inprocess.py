"""The in-process engine: the whole fleet in one OS process, in virtual time.

It runs the very code of the process engine's agents — one :class:`Vehicle` (node,
plant, :class:`AcousticShim`) per glider, the same codec (every acoustic frame encoded
and decoded, authenticated and replay-checked), the same channel models and chaos
rules — over an :class:`InMemoryHub` instead of Zenoh. A sample is
every live vehicle's :meth:`Vehicle.sample` in vehicle order; a vehicle's broadcasts
reach the others' modems at once, and the modems decide them at the next sample (the
shim decides only what was sent before ``now``), which is exactly what the lockstep
barrier guarantees the processes. So for the same config and seed ``telemetry*.csv``
and ``channel.csv`` are byte-identical to a lockstep process run.

Process faults have their equivalents here: ``kill`` removes the vehicle from its
sample on, ``stop`` skips it for ``duration`` samples (its modem keeps buffering what
arrives, as a stopped process's socket does; its glider coasts).
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable
from pathlib import Path

from fleet_agents.comm.bus import FleetKeys, InMemoryHub, Subscription
from fleet_agents.comm.shim import AcousticShim
from fleet_agents.config import RunConfig
from fleet_agents.errors import FormatError
from fleet_agents.vehicle import Vehicle
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import Ack, AcousticEnvelope
from orchestrator.environment import run_environment
from orchestrator.journal import JOURNAL_NAME
from orchestrator.process_faults import process_actions
from orchestrator.record import Recorder
from orchestrator.runfolder import (
    Progress,
    RunOutcome,
    base_meta,
    draw_figures,
    finish_record,
    start_folder,
    write_status,
)
from orchestrator.supervise import parent_alive, watched_parent

__all__ = ["InProcessFleet", "run_inprocess"]


class _Listening:
    """One modem's subscription to one key expression of the in-process engine."""

    def __init__(self, table: dict[str, list[AcousticShim]], expr: str, shim: AcousticShim) -> None:
        self._table, self._expr, self._shim = table, expr, shim

    def undeclare(self) -> None:
        listeners = self._table.get(self._expr, [])
        if self._shim in listeners:
            listeners.remove(self._shim)
        if not listeners:
            self._table.pop(self._expr, None)


class InProcessFleet:
    """A fleet of :class:`Vehicle` on an in-memory hub, stepped sample by sample."""

    def __init__(self, config: RunConfig, recorder: Recorder, codec: Codec) -> None:
        self.config = config
        self.recorder = recorder
        self.keys = recorder.keys
        self.codec = codec
        self.hub = InMemoryHub()
        self.vehicles: dict[int, Vehicle] = {}
        shims: list[AcousticShim] = []
        # the modems that listen to each acoustic key expression (with spatial cells,
        # one per cell, moved by the modems as their gliders move)
        self._listeners: dict[str, list[AcousticShim]] = {}
        for v in range(1, config.fleet.vehicles + 1):
            shim = AcousticShim.for_vehicle(self.hub.bus(), self.keys, self.codec, config, v)
            shims.append(shim)
            self.vehicles[v] = Vehicle(config, v, self.codec, shim)
            listen = self._listener(shim)
            if shim.cells is None:  # every envelope of the run
                listen(self.keys.acoustic_all)
            shim.listen(listen, self.vehicles[v].plant.position)

        def hear(key: str, payload: bytes) -> None:
            # every envelope is decoded once, not once per modem: the frame inside is
            # still decided, decoded and checked by each receiving modem. Its key's last
            # chunk is the sender: the rest, with "*", is what the modems listen to
            # (acoustic/* without cells, acoustic/<cx>/<cy>/* with them)
            listeners = self._listeners.get(key.rpartition("/")[0] + "/*")
            if not listeners:
                return
            env = self.codec.decode(payload)
            if not isinstance(env, AcousticEnvelope):  # only our own modems publish here
                raise FormatError(f"acoustic key: expected an envelope, got {type(env).__name__}")
            for shim in listeners:
                shim.take_envelope(env)

        self.hub.bus().subscribe(self.keys.acoustic_all + "*", hear)  # acoustic/**
        self.killed: set[int] = set()
        self.frozen: set[int] = set()
        self.completed = 0

    def _listener(self, shim: AcousticShim) -> Callable[[str], Subscription]:
        """How ``shim`` subscribes a key expression here: it joins the modems the
        envelopes on that key go to."""

        def subscribe(expr: str) -> Subscription:
            self._listeners.setdefault(expr, []).append(shim)
            return _Listening(self._listeners, expr, shim)

        return subscribe

    def _process_faults(self, k: int) -> None:
        """The config's kill and stop faults due before ``k`` (the process engine's
        SIGKILL, SIGSTOP and SIGCONT)."""
        for act in process_actions(self.config.faults, k):
            if act.vehicle in self.killed:
                continue
            if act.action == "kill":
                self.killed.add(act.vehicle)
            elif act.action == "stop":
                self.frozen.add(act.vehicle)
            else:
                self.frozen.discard(act.vehicle)
            event = act.event(k)
            if event is not None:
                self.recorder.add(event)

    def step(self, k: int) -> None:
        """Run sample ``k`` of every live vehicle."""
        self._process_faults(k)
        for v, vehicle in self.vehicles.items():
            if v in self.killed or v in self.frozen:
                continue
            out = vehicle.sample(k)
            add = self.recorder.add
            add(out.telemetry)
            for event in out.events:
                add(event)
            self.recorder.add_channel(k, v, [r.row() for r in out.records])
            add(Ack(vehicle=v, sample=k, sent_seq=out.sent_seq))
        self.completed = k + 1


def run_inprocess(
    config: RunConfig,
    run_dir: Path,
    progress: Progress | None = None,
    log: Callable[[str], None] = print,
    figures: bool = True,
) -> RunOutcome:
    """Run the fleet of ``config`` in this process and write the run folder; Ctrl-C
    stops it after the current sample and writes the partial record. ``figures=False``
    leaves out the two PNGs (``fleet plot`` draws them later), for the many runs of a
    randomized test."""
    t0 = time.monotonic()
    run_id = f"{config.run.name}-{secrets.token_hex(3)}"
    start_folder(config, run_dir)
    write_status(run_dir, config, "starting", 0, run_id=run_id)
    fleet: InProcessFleet | None = None
    settings = config.controller.settings()
    codec = Codec(secrets.token_bytes(32), settings.horizon, settings.limits)
    recorder = Recorder(None, FleetKeys(run_id), codec, journal=run_dir / JOURNAL_NAME)
    recorder.event(
        "run_started",
        run_id=run_id,
        engine="inprocess",
        n_vehicles=config.fleet.vehicles,
        samples=config.run.samples,
        clock="lockstep",
        environment=run_environment(),
    )
    for rule in config.chaos:
        recorder.event("chaos_scheduled", rule=rule.model_dump(mode="json"))
    for fault in config.faults:
        recorder.event("fault_scheduled", fault=fault.model_dump(mode="json"))
    interrupted = False
    sim_s = 0.0
    try:
        fleet = InProcessFleet(config, recorder, codec)
        recorder.event("fleet_ready", wall_s=round(time.monotonic() - t0, 3))
        write_status(run_dir, config, "running", 0, run_id=run_id)
        start = time.monotonic()
        parent, checked = watched_parent(), start
        for k in range(config.run.samples):
            if parent is not None and time.monotonic() - checked > 0.5:
                checked = time.monotonic()
                if not parent_alive(parent):  # a sweep that started this run is gone
                    raise KeyboardInterrupt
            fleet.step(k)
            recorder.flush()
            write_status(run_dir, config, "running", k + 1, run_id=run_id)
            if progress:
                progress(k + 1, config.run.samples)
        sim_s = time.monotonic() - start
        recorder.event("run_finished", samples=fleet.completed)
    except KeyboardInterrupt:
        interrupted = True
        recorder.event("run_interrupted", samples=0 if fleet is None else fleet.completed)
        log("interrupted: writing the partial record")
    except BaseException as exc:  # a bug: keep the journal, say so, and let it propagate
        done = 0 if fleet is None else fleet.completed
        recorder.event("run_failed", samples=done, error=f"{type(exc).__name__}: {exc}"[:500])
        recorder.close_journal(remove=False)
        write_status(run_dir, config, "failed", done, run_id=run_id, error=type(exc).__name__)
        raise
    completed = 0 if fleet is None else fleet.completed
    meta = {
        **base_meta(config, run_id, completed, time.monotonic() - t0),
        "sim_s": sim_s,
        "interrupted": interrupted,
        "crashed": [],
    }
    recorder.flush()
    summary = finish_record(recorder, run_dir, config, meta)
    write_status(
        run_dir, config, "interrupted" if interrupted else "done", completed, run_id=run_id
    )
    recorder.close_journal(remove=True)
    if figures:
        draw_figures(run_dir, summary, log)
    if interrupted:
        raise KeyboardInterrupt
    return RunOutcome(run_dir, summary, [])
