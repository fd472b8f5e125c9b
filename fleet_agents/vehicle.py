"""One simulated vehicle: a :class:`VehicleNode` on its :class:`GliderPlant` with its modem.

Both engines run a vehicle's sample through :meth:`Vehicle.sample`, so a process on
Zenoh and the in-process engine do the same things in the same order:

1. after a stop, the glider coasts the missed samples on its last input, and the node
   is told (:meth:`VehicleNode.resume`);
2. the modem sends and hears unless its hardware failed (dead, mute or deaf) or the
   node escaped; what waited for it goes on the air; what the channel delivers by now
   is collected (:class:`AcousticShim`);
3. the instruments are read and the node decides; the glider moves with what its
   actuators really do;
4. the telemetry row (with the truth, which only the simulator knows), the events and
   the channel decisions are returned to the engine; the node's message is sent.

The virtual leader V0 is no vehicle here: every node computes it from the mission plan
(:mod:`fleet_agents.mission.leader`).
"""

from __future__ import annotations

from dataclasses import dataclass

from channel_models.checks import FloatArray
from fleet_agents.comm.shim import AcousticShim, ShimRecord
from fleet_agents.config import RunConfig
from fleet_agents.control.kinematics import wrap_angle
from fleet_agents.node import NodeEvent, VehicleNode
from fleet_agents.plant import GliderPlant
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import FleetEvent, Telemetry, triple

__all__ = ["Vehicle", "VehicleSample"]


@dataclass(frozen=True)
class VehicleSample:
    """What one sample of one vehicle produced, for the engine to publish or record."""

    telemetry: Telemetry
    events: list[FleetEvent]
    records: list[ShimRecord]
    sent_seq: int | None
    sent_cell: tuple[int, int] | None = None
    """With spatial cells, the cell the message of ``sent_seq`` went out on."""


class Vehicle:
    """Vehicle ``vehicle`` of ``config``: node, plant and ``shim`` (its modem)."""

    def __init__(self, config: RunConfig, vehicle: int, codec: Codec, shim: AcousticShim) -> None:
        self.vehicle = vehicle
        self.period_s = config.run.sample_period_s
        self.node = VehicleNode(config, vehicle, codec)
        # the glider starts with the input the node starts from
        self.plant = GliderPlant(config, vehicle, self.node.brain.applied)
        self.shim = shim
        self._records: list[ShimRecord] = []
        shim.on_record = self._records.append
        for rule in config.chaos:
            shim.add_chaos(rule)
        self.last_sample = -1

    def sample(self, k: int, now: float | None = None) -> VehicleSample:
        """Run sample ``k`` at simulated time ``now`` (default ``k · sample_period_s``)."""
        now = k * self.period_s if now is None else now
        events: list[NodeEvent] = []
        node, plant, shim = self.node, self.plant, self.shim
        if 0 <= self.last_sample < k - 1:
            missed = k - 1 - self.last_sample
            plant.coast(missed)
            events.append(node.resume(k, missed))
        position = plant.position
        # an escaping vehicle switches its modem off once its fault notice is out (a slow
        # modem may still be busy with an earlier frame at the sample it escapes)
        shim.transmit_on = plant.transmits(k) and (not node.escaping or shim.pending)
        shim.receive_on = plant.receives(k) and not node.escaping
        delivered = shim.collect(now, position)
        for what in plant.injected(k):
            events.append(NodeEvent("fault_injected", self.vehicle, what))
        true_pose = plant.pose.copy()
        out = node.step(k, delivered, plant.measure(k))
        events.extend(out.events)
        plant.apply(k, out.u, out.backup)
        telemetry = Telemetry(
            vehicle=self.vehicle,
            sample=k,
            time_s=now,
            true_pose=_wrapped(true_pose),
            measured_pose=_wrapped(out.measured),
            u=triple(out.u),
            cost=out.cost,
            solver_status=out.status,
            iterations=out.iterations,
            solve_ms=out.solve_ms,
            leader=out.leader,
            followed=out.followed,
            slot=out.slot,
            target=triple(out.target),
            fault=out.fault,
            removed=out.removed,
            epoch=out.epoch,
            incarnation=out.incarnation,
        )
        # this sample's state replaces one still waiting for the modem before the modem
        # is free again: flushed first, the stale one would go out now and this one at
        # the next sample, and so on, every broadcast a sample late for ever (a vehicle
        # stopped in real time resumed with its modem busy: everyone held it SUSPECT, and
        # it stepped down every other sample from that doubt)
        if out.send is not None:
            shim.enqueue(out.send)
        on_air = shim.flush(now, position)  # what waited for the modem goes out now
        seq = on_air[-1] if on_air else None
        records = self._records.copy()
        self._records.clear()
        self.last_sample = k
        if len(events) > 256:  # an event's index is one byte: the rest are counted
            node.stats["events_dropped"] += len(events) - 256
        fleet_events = [self._event(k, i, e) for i, e in enumerate(events[:256])]
        cell = None if seq is None else shim.cell_of(position)
        return VehicleSample(telemetry, fleet_events, records, seq, cell)

    def _event(self, k: int, index: int, e: NodeEvent) -> FleetEvent:
        return FleetEvent(
            vehicle=self.vehicle,
            sample=k,
            event=e.event,
            subject=e.subject,
            detail=e.detail[:200],
            index=index,
        )


def _wrapped(pose: FloatArray) -> tuple[float, float, float]:
    """A pose for a message: the heading wrapped to (-π, π] (the glider's accumulates)."""
    return (float(pose[0]), float(pose[1]), float(wrap_angle(float(pose[2]))))
