"""The vehicle node: everything one glider decides, one pure step per sample.

A :class:`VehicleNode` holds the vehicle's control (:class:`VehicleBrain`, the D-MPC), its
membership view (heartbeats, suspicion, vouching), its local FDI, its escape, and its
place in the formation (slot, leader, target from the substitution rules). Each sample
:meth:`VehicleNode.step` takes what the modem delivered (decoded acoustic messages that
passed the channel) and the vehicle's own instruments (:class:`Measurement`); the
virtual leader V0 it computes itself from the mission plan. It returns the input to
apply, the message to broadcast, the telemetry fields and the events. No clock, no I/O,
no truth: the engines (a process on Zenoh, or the in-process engine) feed it and carry
out what it returns, so the same decisions are made in both.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.config import RunConfig
from fleet_agents.control.brain import Broadcast, VehicleBrain, path_points, planned_path
from fleet_agents.control.kinematics import rotation, wrap_angle
from fleet_agents.control.mpc import SolveStatus, StepResult
from fleet_agents.formation.hierarchy import Formation, formation_for
from fleet_agents.health.fdi import FaultDetector, FdiSettings
from fleet_agents.health.membership import Membership, next_incarnation
from fleet_agents.mission.leader import VirtualLeader
from fleet_agents.plant import Measurement
from fleet_agents.simulation import initial_input
from fleet_agents.wire.codec import Codec, unwrap_position, unwrap_sample
from fleet_agents.wire.messages import (
    OUT_OF_PLANE,
    FaultStatus,
    Message,
    StateBroadcast,
    VehicleFaultNotice,
    triple,
)

__all__ = ["NodeEvent", "NodeStep", "VehicleNode", "displacement_to_v0"]

_COUNTED = {"suspected": "suspicions", "ignored": "claims_ignored_own_evidence"}
"""Membership events that are counted in :attr:`VehicleNode.stats`, not logged."""
_GHOST = 10
"""A vehicle unheard for up to this many horizons is still avoided where its last
broadcast puts it: its computer may have stopped while its glider coasts in the plane
(unheard for more than p samples, it is predicted coasting on its last input)."""
_SCREEN_MARGIN_M = 0.5
"""How much nearer than the safety radius the controller's own screening may find a
neighbour than the node's (its starting profile is the node's plan, clipped feasible)."""


@dataclass(frozen=True)
class NodeEvent:
    """Something the node noticed or did (``events.jsonl``: observer is the node)."""

    event: str
    subject: int
    detail: str = ""


@dataclass(frozen=True)
class NodeStep:
    """What one step decided.

    ``u`` (3,) the commanded input; ``backup`` whether the redundant hardware is engaged
    (the vehicle reconfigured); ``send`` the acoustic message to broadcast (None: keep
    silent); ``measured`` (3,) the pose the node believes (heading from the compass the
    FDI trusts); the rest are the telemetry fields of the sample: ``leader`` is its
    leader in the formation, ``followed`` the vehicle whose broadcast it steers by (its
    leader, or V0, 0, when it follows V0 as a proxy or has no slot).
    """

    u: FloatArray
    backup: bool
    send: StateBroadcast | VehicleFaultNotice | None
    measured: FloatArray
    cost: float
    status: str
    iterations: int
    solve_ms: float
    leader: int
    followed: int
    slot: int
    target: FloatArray
    fault: FaultStatus
    removed: tuple[int, ...]
    epoch: int
    incarnation: int
    events: list[NodeEvent] = field(default_factory=list)


class _Control(NamedTuple):
    """What :meth:`VehicleNode._control` decided for one sample."""

    slot: int
    leader: int
    followed: int
    d_bar: FloatArray
    u: FloatArray
    profile: FloatArray | None  # None: nothing to broadcast (escaping)
    cost: float
    status: str
    iterations: int
    solve_ms: float


class VehicleNode:
    """Vehicle ``vehicle`` of the run ``config``; ``codec`` sizes its broadcasts."""

    def __init__(self, config: RunConfig, vehicle: int, codec: Codec) -> None:
        self.vehicle = vehicle
        self.codec = codec
        self.settings = settings = config.controller.settings()
        self.max_message_bytes = config.channel.max_message_bytes
        reference = config.reference_inputs()
        self.brain = VehicleBrain(vehicle, settings, initial_input(reference, settings))
        # V0 from the mission plan: no message, no process (see fleet_agents.mission.leader)
        self.v0 = VirtualLeader(
            reference,
            settings.horizon,
            config.run.sample_period_s,
            np.asarray(config.fleet.v0_start),
        )
        self.shapes = config.shape_set()
        self.membership = Membership(
            vehicle,
            list(range(1, config.fleet.vehicles + 1)),
            settings.horizon,
            config.membership.suspect_after,
            pace=config.broadcast_pace(),
        )
        self.membership.start(0)
        self.fdi = FaultDetector(
            np.asarray(config.sensors.noise_std), FdiSettings(**config.fdi.model_dump())
        )
        shape = config.fleet.shape_for()
        self.slot, self.leader = vehicle, shape.parent(vehicle)
        self.escaping = False
        self.stats: Counter[str] = Counter()
        self._heard: dict[int, Broadcast] = {}
        self._unread: dict[int, tuple[int, StateBroadcast, tuple[float, float]]] = {}
        self._heard_sample: dict[int, int] = {}
        self._status_of: dict[int, FaultStatus] = {}  # as each vehicle last said
        self._formations: dict[frozenset[int], Formation] = {}
        self._v0_offsets: dict[frozenset[int], FloatArray] = {}  # by formation.removed
        self._proxy = False  # following V0 because its leader went silent for it
        self._homing = False  # its controller weighs x and y alike (far from its slot)
        # "" in the formation; "down": no quorum, out of the plane; "rejoining": a quorum
        # again, out of the plane until a majority agrees on the hierarchy
        self.comm = ""
        self._epochs: dict[int, tuple[int, int]] = {}  # sender: (sample, epoch) heard
        # waiting since this sample for the vehicles membership.held, which said they
        # stepped down, with the formation it flew before (_waits)
        self._waiting: int | None = None
        self._frozen: frozenset[int] = frozenset()
        self._removed: frozenset[int] = frozenset()  # the removed set of its last sample

    # -- queries ------------------------------------------------------------------------

    def formation(self, removed: frozenset[int]) -> Formation:
        if removed not in self._formations:
            self._formations[removed] = formation_for(self.shapes, removed)
        return self._formations[removed]

    def broadcast_of(self, vehicle: int) -> Broadcast | None:
        """The newest state heard from ``vehicle`` (0: V0), or None."""
        unread = self._unread.pop(vehicle, None)
        if unread is not None:  # made into arrays only when this vehicle follows it
            sample, msg, position = unread
            pose = np.array(
                [
                    unwrap_position(msg.pose[0], position[0]),
                    unwrap_position(msg.pose[1], position[1]),
                    msg.pose[2],
                ]
            )
            self._heard[vehicle] = Broadcast(vehicle, sample, pose, np.array(msg.profile))
        return self._heard.get(vehicle)

    def _position_of(self, vehicle: int, measured: FloatArray) -> tuple[float, float]:
        """Where ``vehicle`` said it was, relative to ``measured``, without making the
        message into arrays."""
        unread = self._unread.get(vehicle)
        if unread is not None:
            _, msg, fix = unread
            x = unwrap_position(msg.pose[0], fix[0])
            y = unwrap_position(msg.pose[1], fix[1])
        else:
            x, y = (float(c) for c in self._heard[vehicle].pose[:2])
        return x - float(measured[0]), y - float(measured[1])

    # -- the step -----------------------------------------------------------------------

    def resume(self, k: int, missed: int) -> NodeEvent:
        """The node was not stepped for ``missed`` samples before ``k`` (its process was
        stopped, or starved and skipped them). What it missed is no evidence against
        anyone: its view starts afresh and it listens a full window before it claims
        anything about anyone (:meth:`Membership.start`). Its FDI forgets the motion
        before the gap, which no single input explains. After p samples or more its slot
        may have been given to another vehicle (the others held it silent): it comes back
        as a vehicle in communication fault does, out of the plane until a majority
        agrees on the hierarchy with it in and its way back is clear
        (:meth:`_check_quorum`); after a shorter gap nobody took its slot."""
        self.fdi.restart()
        self.membership.start(k, listen=True)
        self._stop_waiting()  # it waits afresh
        if not self.escaping and missed >= self.settings.horizon:
            self.comm, self.membership.stepped_down = "down", True
        return NodeEvent("resumed", self.vehicle, f"missed {missed} samples")

    def step(
        self,
        k: int,
        delivered: Sequence[Message],
        measurement: Measurement,
    ) -> NodeStep:
        """Decide sample ``k``: listen (what was heard, V0, the silence rules), check
        itself (FDI), decide where to be and how to move, and what to say."""
        events: list[NodeEvent] = []
        fix = (float(measurement.position[0]), float(measurement.position[1]))
        self._listen(k, delivered, fix, events)
        measured, notice = self._check_itself(k, measurement, fix, events)
        if not self.escaping:
            self._check_quorum(k, measured, events)
        else:  # it leaves: it waits for nobody
            self._stop_waiting()
        removed = self.membership.faulty() - self.membership.held  # (waiting: as it was)
        self._removed = removed
        c = self._control(k, measured, removed, events)
        self.slot, self.leader = c.slot, c.leader
        send: StateBroadcast | VehicleFaultNotice | None = None
        if notice:
            send = VehicleFaultNotice(
                sender=self.vehicle,
                sample=k,
                pose=triple(measured),
                fault=FaultStatus.ESCAPING,
                incarnation=self.membership.incarnation,
            )
            events.append(NodeEvent("modem_off", self.vehicle, "unrecoverable fault: escaping"))
        elif c.profile is not None:
            send = self._broadcast(k, measured, c.profile)
        return NodeStep(
            u=c.u,
            backup=self.fdi.status == FaultStatus.RECONFIGURED,
            send=send,
            measured=measured,
            cost=min(c.cost, 1e12),
            status=c.status,
            iterations=c.iterations,
            solve_ms=c.solve_ms,
            leader=c.leader,
            followed=c.followed,
            slot=c.slot,
            target=c.d_bar,
            fault=self.status,
            removed=tuple(sorted(removed)),
            epoch=self.membership.epoch(),
            incarnation=self.membership.incarnation,
            events=events,
        )

    def _listen(
        self,
        k: int,
        delivered: Sequence[Message],
        fix: tuple[float, float],
        events: list[NodeEvent],
    ) -> None:
        """What was heard, V0's state of the previous sample, and the silence rules."""
        self._hear(k, delivered, fix)
        if k >= 1:  # V0's broadcast of the previous sample, as from any leader
            self._heard[0] = self.v0.broadcast(k - 1)
        if not self.escaping:  # an escaped vehicle has left: it judges no one
            self.membership.judge(k)
        for ev in self.membership.drain_events():
            if ev.kind in _COUNTED:  # not detections: counted (a lossy channel makes many)
                self.stats[_COUNTED[ev.kind]] += 1
                continue
            events.append(
                NodeEvent(ev.kind, ev.vehicle, f"{ev.cause}; incarnation {ev.incarnation}")
            )

    def _check_itself(
        self,
        k: int,
        measurement: Measurement,
        fix: tuple[float, float],
        events: list[NodeEvent],
    ) -> tuple[FloatArray, bool]:
        """The local FDI: the pose it believes (heading from the compass it trusts), and
        whether it must announce an unrecoverable fault now (it escapes)."""
        a, b = measurement.compass_a, measurement.compass_b
        measured = np.array([fix[0], fix[1], 0.0])
        verdict = self.fdi.update(k, measured[:2], a, b, self.brain.applied, measurement.redundant)
        # the compass it trusts after this sample's verdict (it may have gone over to the
        # backup at this very sample)
        measured[2] = wrap_angle(self.fdi.heading(a, b))
        if verdict is None:
            return measured, False
        events.append(
            NodeEvent(
                f"fdi_{verdict.status.name.lower()}",
                self.vehicle,
                f"{verdict.where} (score {verdict.score:.1f})",
            )
        )
        if verdict.status != FaultStatus.ESCAPING:
            return measured, False
        self.escaping = True
        self.membership.gone = True
        return measured, True

    def _control(
        self, k: int, measured: FloatArray, removed: frozenset[int], events: list[NodeEvent]
    ) -> _Control:
        """Where to be and how to move: escaping (no slot, to the surface), in
        communication fault (no slot, out of the plane, keeping its place behind V0),
        or in its slot of the formation for ``removed``, following its leader or V0."""
        if self.escaping:
            u = self._escape_input()
            return _Control(0, 0, 0, np.zeros(3), u, None, 0.0, "escaping", 0, 0.0)
        if self.comm:
            # out of the plane (at another depth: it cannot collide), still talking so
            # the others learn it, and keeping its place in the full formation behind V0,
            # which it always knows, so that it is at its slot when it rejoins. It avoids
            # no one up there: the vehicle that held its slot moves off it after the heal
            # and may follow this one (a rejoining formation leader), and one that fled
            # from it would drag the formation along; it enters the plane only where its
            # way is clear (_check_quorum)
            home = self.formation(self.membership.gone_set())
            d_bar = self._to_v0(home)
            res = self._steer(k, measured, 0, d_bar, events)
            status = f"comm_{self.comm}"
            return _Control(
                0,
                0,
                0,
                d_bar,
                res.u,
                res.profile,
                res.cost,
                status,
                res.iterations,
                1e3 * res.solve_time_s,
            )
        formation = self.formation(removed)
        slot = formation.slot(self.vehicle) or 0
        leader = formation.leader(self.vehicle) or 0
        target = formation.target(self.vehicle)
        d_bar = target if target is not None else np.zeros(3)
        if (slot, leader) != (self.slot, self.leader):
            events.append(
                NodeEvent(
                    "reformed",
                    self.vehicle,
                    f"slot {self.slot} -> {slot}, leader {self.leader} -> {leader}, "
                    f"removed {sorted(removed)}",
                )
            )
        followed, d_followed = self._followed(k, formation, leader, d_bar, events)
        res = self._steer(k, measured, followed, d_followed, events, self._neighbours(k, measured))
        status = res.status.value
        return _Control(
            slot,
            leader,
            followed,
            d_bar,
            res.u,
            res.profile,
            res.cost,
            status,
            res.iterations,
            1e3 * res.solve_time_s,
        )

    def _steer(
        self,
        k: int,
        measured: FloatArray,
        followed: int,
        d_bar: FloatArray,
        events: list[NodeEvent],
        neighbours: Sequence[tuple[FloatArray, int]] = (),
    ) -> StepResult:
        """One control step behind ``followed`` (``neighbours``: paths and the ages of
        the broadcasts they come from, :meth:`_neighbours`); records when homing starts
        and ends."""
        paths = [path for path, _ in neighbours]
        ages = [age for _, age in neighbours]
        res = self.brain.step(k, measured, self.broadcast_of(followed), d_bar, paths, ages)
        if res.neighbours:
            self.stats["separation_steps"] += 1
        if res.separation_shortfall > 0.0:
            self.stats["separation_short_steps"] += 1
        if res.status is not SolveStatus.HOLD and res.homing != self._homing:
            self._homing = res.homing
            what = "far from its slot: x and y weighed alike" if res.homing else "near its slot"
            events.append(NodeEvent("homing" if res.homing else "homing_end", followed, what))
        return res

    def _neighbours(
        self, k: int, measured: FloatArray, entering: bool = False
    ) -> list[tuple[FloatArray, int]]:
        """The predicted paths (p, 2), in this vehicle's frame, of every vehicle heard
        within the last p samples that says it is in the plane and whose path comes
        near this vehicle's planned path (collision avoidance; the controller screens
        them again, exactly, against its safety radius, wider while homing), each with
        the age in samples (at least 1) of the broadcast it was predicted from (1 for
        one predicted coasting: it does not replan).
        ``entering``: this vehicle is about to enter the plane, so a rejoining vehicle of
        a lower number, which may enter at this very sample, counts as in the plane too."""
        s = self.settings
        if s.min_separation_m <= 0.0:
            return []
        p = s.horizon
        lim = s.limits
        speed = math.hypot(max(abs(lim.v_min), abs(lim.v_max)), max(abs(lim.s_min), lim.s_max))
        mx, my = float(measured[0]), float(measured[1])
        c, sn = math.cos(float(measured[2])), math.sin(float(measured[2]))
        own: list[tuple[float, float]] | None = None
        widest = s.screening_radius_m(homing=True)  # whatever the controller decides
        near = (widest + _SCREEN_MARGIN_M) ** 2
        out = []
        ghost = self.membership.window(_GHOST * p)  # in broadcasts, as the membership's
        known = self.membership.known(k)
        for v, last in self._heard_sample.items():
            status = self._status_of.get(v)
            in_plane = status not in OUT_OF_PLANE or (
                entering and status == FaultStatus.REJOINING and v < self.vehicle
            )
            if v == self.vehicle or known - last > ghost or not in_plane:
                continue
            reach = widest + 2.0 * speed * (max(0, k - last) + p)
            if math.hypot(*self._position_of(v, measured)) > reach:
                continue  # cannot come near over the horizon (no arrays made)
            b = self.broadcast_of(v)
            assert b is not None
            coast = self._unheard_for(k, last) > p
            rel = [
                (c * (x - mx) + sn * (y - my), -sn * (x - mx) + c * (y - my))
                for x, y in path_points(b, k, p, coast=coast)
            ]
            if own is None:
                own = planned_path(self.brain.profile)
            pairs = zip(own, rel, strict=True)
            gap = min((ox - rx) ** 2 + (oy - ry) ** 2 for (ox, oy), (rx, ry) in pairs)
            if gap < near:
                # a path replanned once per sample since its broadcast; one predicted
                # coasting (its computer stopped) is not replanned at all
                out.append((np.array(rel), 1 if coast else max(1, k - b.sample)))
        return out

    def _unheard_for(self, k: int, last: int) -> int:
        """For how many samples a vehicle last heard at ``last`` has been silent beyond
        what the channel makes normal: its lateness (the newest sample one can have heard
        of, :meth:`Membership.known`) and the modem's pace (a broadcast every ``pace``
        samples at best). ``k - last`` on a prompt channel with a modem that keeps up.
        What a follower's dead reckoning of another vehicle goes by: the age of what it
        knows of it, in samples (the membership's verdicts count broadcasts instead)."""
        return self.membership.known(k) - last - (self.membership.pace - 1)

    def _clear(self, k: int, measured: FloatArray) -> bool:
        """No vehicle in the plane, nor a rejoining one of a lower number (two that
        rejoin at once enter in that order), comes within the safety radius of this
        vehicle's planned path over the horizon."""
        s = self.settings
        if s.min_separation_m <= 0.0:
            return True
        own = np.array(planned_path(self.brain.profile))
        return all(
            float(np.sqrt(((own - path) ** 2).sum(axis=1)).min()) >= s.safety_radius_m
            for path, _ in self._neighbours(k, measured, entering=True)
        )

    def _followed(
        self,
        k: int,
        formation: Formation,
        leader: int,
        d_bar: FloatArray,
        events: list[NodeEvent],
    ) -> tuple[int, FloatArray]:
        """Whom to follow, and at what displacement: the leader, unless this vehicle has
        not heard the leader itself for p samples while the leader is still in the
        formation (alive for the others: a one-way link). Then it follows V0 instead,
        which it always knows, with the displacement composed along the shape tree
        (:func:`displacement_to_v0`), and goes back when the leader is heard again."""
        last = self._heard_sample.get(leader)
        heard = last if last is not None else 0
        stale = leader != 0 and self._unheard_for(k, heard) >= self.settings.horizon
        if stale != self._proxy:
            self._proxy = stale
            what = "follows V0 as a proxy" if stale else "hears its leader again"
            events.append(NodeEvent("proxy" if stale else "proxy_end", leader, what))
        if not stale:
            return leader, d_bar
        return 0, self._to_v0(formation)

    def _to_v0(self, formation: Formation) -> FloatArray:
        """:func:`displacement_to_v0` of this vehicle in ``formation``, composed once per
        formation (along a shape tree that is 125 slots deep in a wedge of 250)."""
        # a formation here is :meth:`formation` of its removed set
        offset = self._v0_offsets.get(formation.removed)
        if offset is None:
            offset = self._v0_offsets[formation.removed] = displacement_to_v0(
                formation, self.vehicle
            )
        return offset.copy()

    @property
    def status(self) -> FaultStatus:
        """The fault state this vehicle reports: ESCAPING once it escapes (whatever its
        communication state), else its communication fault, else its FDI's."""
        if self.escaping:
            return self.fdi.status
        if self.comm == "down":
            return FaultStatus.COMM_FAULT
        if self.comm == "rejoining":
            return FaultStatus.REJOINING
        return self.fdi.status

    def _check_quorum(self, k: int, measured: FloatArray, events: list[NodeEvent]) -> None:
        """Minorities step down: without a quorum (a strict majority of the formation it
        last agreed on, held in) this vehicle is in communication fault by the paper's
        definition and leaves the plane (COMM_FAULT); so does a vehicle that a majority
        does not hear (:meth:`Membership.unheard`: its transmitter died), which goes
        straight to REJOINING, out of the plane. With a quorum again it takes a new
        incarnation and says it is REJOINING (the others re-admit it), and it takes its
        slot only once a majority follows the same hierarchy (their broadcast epochs
        equal its own), so two vehicles never share a slot on the way back, and only
        where its way back into the plane is clear: no one there within the safety
        radius of its planned path (the vehicle that took its slot may still be on it).
        The formation agreed on, whose majority the quorum counts, changes only when a
        majority of it follows the hierarchy this vehicle holds (:meth:`Membership.commit`)."""
        quorum = self.membership.quorum(k)
        size = len(self.membership.voters())
        if quorum or self.comm:
            self._stop_waiting()
        if quorum and not self.comm and self._agreement(k):
            self.membership.commit()  # a majority follows its hierarchy: the new electorate
        if quorum and not self.comm and self.membership.unheard(k):
            # it hears a majority, but a majority does not hear it (a mute modem): out of
            # the plane at once, and REJOINING with a new incarnation, which is what the
            # others must hear to re-admit it once its transmitter works again
            self.comm, self.membership.stepped_down = "rejoining", True
            self.membership.incarnation = next_incarnation(self.membership.incarnation)
            events.append(
                NodeEvent(
                    "comm_fault",
                    self.vehicle,
                    f"nobody hears it: a majority of {size} holds it silent; "
                    f"incarnation {self.membership.incarnation}",
                )
            )
        elif not quorum and not self.comm and self._waits(k, size, events):
            pass  # it keeps its slot and the formation it had
        elif not quorum and self.comm != "down":
            self._stop_waiting()
            self.comm, self.membership.stepped_down = "down", True
            events.append(NodeEvent("comm_fault", self.vehicle, f"no majority of {size}"))
        elif quorum and self.comm == "down":
            self.comm = "rejoining"
            self.membership.incarnation = next_incarnation(self.membership.incarnation)
            events.append(
                NodeEvent(
                    "comm_recovered",
                    self.vehicle,
                    f"a majority of {size} again; incarnation {self.membership.incarnation}",
                )
            )
        elif (
            quorum
            and self.comm == "rejoining"
            and self._agreement(k)
            and self.membership.told(k)
            and self._clear(k, measured)
        ):
            self.comm, self.membership.stepped_down = "", False
            events.append(NodeEvent("rejoined", self.vehicle, f"a majority of {size} agrees"))

    def _waits(self, k: int, size: int, events: list[NodeEvent]) -> bool:
        """Whether this vehicle, in the formation without a quorum, waits before it steps
        down: its majority is lost only to vehicles it hears that said they stepped down
        (:meth:`Membership.said_down`). One that stepped down comes back (REJOINING) as
        soon as it hears a majority; on a channel some samples late its step-down reaches
        the others after it is back, and each that stepped down for it would be heard
        stepping down as late again, for ever (found with every broadcast 3.2 s or more
        late from sample 20: the whole fleet left the plane every 4-5 samples). It waits
        p broadcasts (the FAULTY timeout) for them to come back, keeping its slot and the
        formation it had, so nothing re-forms without a majority; they are out of the
        plane, and, heard, on its side of any partition. It waits only while nothing
        else changes: the vehicles it holds out are those of the formation it flew the
        sample before the wait, plus those it waits for; any other going out, or coming
        back, ends the wait (it steps down), so the formation it keeps is exactly that
        one. Its epoch and view meanwhile are those of that formation: a FAULTY claim
        about one that stepped down, heard as late, would tell it that nobody hears it
        (:meth:`Membership.unheard`)."""
        back = self.membership.said_down(k)
        wait = self.membership.window(self.settings.horizon)
        if not back or not self.membership.quorum(k, counting=back):
            return False
        frozen = self._removed if self._waiting is None else self._frozen
        if self.membership.faulty() - (back - frozen) != frozen:
            return False  # another vehicle went out, or one came back: no formation to keep
        if self._waiting is None:
            self._waiting, self._frozen = k, frozen
            events.append(
                NodeEvent(
                    "quorum_wait",
                    self.vehicle,
                    f"its majority of {size} is lost only to {sorted(back)}, which said they "
                    "stepped down: it keeps its slot and the formation for "
                    f"{wait} samples",
                )
            )
        self.membership.held = back - frozen  # its formation, epoch and view as before
        return k - self._waiting < wait

    def _stop_waiting(self) -> None:
        """No wait (:meth:`_waits`) in force: its formation, epoch and view are its own."""
        self._waiting, self.membership.held = None, frozenset()

    def _agreement(self, k: int) -> bool:
        """A majority (:meth:`Membership.majority`: of the agreed formation, or of the
        fleet with half of that formation; itself included) broadcast, within the last p
        samples, the epoch of the hierarchy this vehicle holds. A vehicle it holds out is
        not counted: it never holds itself out, so its epoch can equal this one only by a
        digest's collision."""
        mine = self.membership.epoch()
        out = self.membership.faulty()
        known = self.membership.known(k)  # as the membership counts silences
        span = self.membership.window(self.settings.horizon)
        agree = {self.vehicle} | {
            v
            for v, (sample, epoch) in self._epochs.items()
            if v not in out and known - sample <= span and epoch == mine
        }
        return self.membership.majority(agree)

    def _hear(self, k: int, delivered: Sequence[Message], fix: tuple[float, float]) -> None:
        for msg in delivered:
            if isinstance(msg, StateBroadcast):
                sample = unwrap_sample(msg.sample, k)
                newest = self._heard_sample.get(msg.sender)
                if newest is not None and sample <= newest:
                    continue
                self._unread[msg.sender] = (sample, msg, fix)
                self._heard_sample[msg.sender] = sample
                self._epochs[msg.sender] = (sample, msg.epoch)
                self._status_of[msg.sender] = msg.status
                self.membership.heard(msg.sender, sample, msg.incarnation, msg.status, msg.view, k)
            elif isinstance(msg, VehicleFaultNotice):
                self.membership.fault_notice(msg.sender, k)
                self._status_of[msg.sender] = FaultStatus.ESCAPING

    def _escape_input(self) -> FloatArray:
        """To the surface, out of the plane: slow down and straighten, within (1a)-(1b)."""
        lim = self.settings.limits
        prev = self.brain.applied
        goal = np.array([lim.v_min, 0.0, 0.0])
        u: FloatArray = np.clip(
            np.clip(goal, prev - lim.rate, prev + lim.rate), lim.lower, lim.upper
        )
        self.brain.applied = u
        self.brain.profile = np.tile(u, (self.settings.horizon, 1))
        return u

    def _broadcast(self, k: int, measured: FloatArray, profile: FloatArray) -> StateBroadcast:
        view = self.membership.view(k)
        keep = len(view)  # the view's least useful entries go first when it does not fit
        while keep and self.codec.state_bytes(keep) > self.max_message_bytes:
            keep -= 1
        self.stats["view_entries_trimmed"] += len(view) - keep
        self.membership.sent(view, keep, k)
        return StateBroadcast(
            sender=self.vehicle,
            sample=k,
            pose=triple(measured),
            profile=tuple(triple(r) for r in profile),
            status=self.status,
            incarnation=self.membership.incarnation,
            epoch=self.membership.epoch(),
            view=view[:keep],
        )


def displacement_to_v0(formation: Formation, vehicle: int) -> FloatArray:
    """The desired displacement of V0 seen from ``vehicle`` (3,): its targets composed
    along the shape tree, ``d(v→V0) = d(v→L) + T(-θ_vL) d(L→V0)`` hop by hop, where
    ``θ_vL`` is the heading difference accumulated so far."""
    total = np.zeros(3)
    v: int | None = vehicle
    while v:  # up to V0 (0)
        step = formation.target(v)
        if step is None:
            break
        total = total + rotation(-float(total[2])) @ step
        v = formation.leader(v)
    total[2] = wrap_angle(float(total[2]))
    return total
