"""The vehicle node alone: its decisions from hand-made broadcasts and measurements.

No process, no engine, no channel: a :class:`World` feeds one :class:`VehicleNode` the
state broadcasts its fleet mates would have sent at the previous sample (through the
real codec, as a modem would deliver them), V0's state, and measurements of its own
glider, which moves with what the node commanded (plus an injected actuator bias when a
test asks for one). Expected formations are computed with ``formation_for``, never read
from the node.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import pytest

from channel_models.checks import FloatArray
from fleet_agents.config import RunConfig, parse_config
from fleet_agents.control.kinematics import relative_displacement, vehicle_step, wrap_angle
from fleet_agents.formation.hierarchy import formation_for
from fleet_agents.formation.shapes import place_formation
from fleet_agents.health.membership import newer as newer_than
from fleet_agents.health.membership import next_incarnation
from fleet_agents.node import NodeEvent, NodeStep, VehicleNode
from fleet_agents.plant import Measurement
from fleet_agents.simulation import v0_profile
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import (
    FaultStatus,
    MemberState,
    Message,
    StateBroadcast,
    VehicleFaultNotice,
    ViewEntry,
)

SAMPLES = 120
"""Reference length of every test config (no test steps a node further)."""


def _config(vehicles: int) -> RunConfig:
    return parse_config(
        {
            "run": {"seed": 3, "samples": SAMPLES},
            "fleet": {"vehicles": vehicles},
            "sensors": {"noise_std": [0.05, 0.05, 0.01]},
        }
    )


def _pose(q: FloatArray) -> tuple[float, float, float]:
    return (float(q[0]), float(q[1]), float(wrap_angle(float(q[2]))))


class Fleet:
    """What does not depend on the node under test, for a fleet of ``vehicles``: the
    config, V0's path, every vehicle's place behind it, and the messages the others send
    (made once: the decoded messages are frozen)."""

    def __init__(self, vehicles: int) -> None:
        self.config = config = _config(vehicles)
        self.horizon = config.controller.horizon
        self.codec = Codec(b"k" * 32, self.horizon, config.controller.settings().limits)
        self.shape = config.fleet.shape_for()
        self.reference = config.reference_inputs()
        self.v0 = [np.asarray(config.fleet.v0_start, dtype=np.float64)]
        for k in range(SAMPLES):
            self.v0.append(vehicle_step(self.v0[-1], self.reference[k]))
        self.places = [place_formation(self.shape, q) for q in self.v0]
        self._profiles: dict[int, tuple[tuple[float, float, float], ...]] = {}
        self._messages: dict[tuple[object, ...], Message] = {}

    def profile(self, sample: int) -> tuple[tuple[float, float, float], ...]:
        if sample not in self._profiles:
            rows = v0_profile(self.reference, sample, self.horizon)
            self._profiles[sample] = tuple(_pose(r) for r in rows)
        return self._profiles[sample]

    def delivered(self, msg: StateBroadcast | VehicleFaultNotice) -> Message:
        """``msg`` as the modem delivers it: encoded, authenticated, decoded."""
        return self.codec.decode(self.codec.encode(msg))

    def broadcast(
        self,
        sender: int,
        sample: int,
        incarnation: int,
        status: FaultStatus,
        view: tuple[ViewEntry, ...],
        epoch: int = 0,
    ) -> Message:
        """``sender``'s state broadcast of ``sample``: its place, V0's profile."""
        key = (sender, sample, incarnation, status, view, epoch)
        if key not in self._messages:
            msg = StateBroadcast(
                sender=sender,
                sample=sample,
                pose=_pose(self.places[sample][sender - 1]),
                profile=self.profile(sample),
                status=status,
                incarnation=incarnation,
                epoch=epoch,
                view=view,
            )
            self._messages[key] = self.delivered(msg)
        return self._messages[key]


_FLEETS: dict[int, Fleet] = {}


def _fleet(vehicles: int) -> Fleet:
    if vehicles not in _FLEETS:
        _FLEETS[vehicles] = Fleet(vehicles)
    return _FLEETS[vehicles]


class World:
    """One node ``me`` of a fleet of ``vehicles``, and everything around it.

    The other vehicles sit exactly at their places of the initial formation behind V0
    and broadcast that (with V0's profile) every sample; the node's own glider starts at
    its place and moves with the node's input. ``bias_w`` (rad per sample) is added to
    the yaw the glider really turns from sample ``bias_from`` on, unless the hardware is
    ``redundant`` and the node has switched to the backup. Measurements carry seeded
    Gaussian noise of the configured standard deviations.
    """

    def __init__(
        self,
        vehicles: int,
        me: int,
        *,
        bias_w: float = 0.0,
        bias_from: int = 0,
        redundant: bool = True,
        noise_seed: int = 0,
    ) -> None:
        self.fleet = fleet = _fleet(vehicles)
        self.config = fleet.config
        self.codec = fleet.codec
        self.shape = fleet.shape
        self.v0 = fleet.v0
        self.horizon = fleet.horizon
        self.me = me
        self.node = VehicleNode(self.config, me, self.codec)
        self.others = [v for v in range(1, vehicles + 1) if v != me]
        self.own = fleet.places[0][me - 1].copy()
        self.bias_w, self.bias_from, self.redundant = bias_w, bias_from, redundant
        self.noise = np.asarray(self.config.sensors.noise_std, dtype=np.float64)
        self.rng = np.random.default_rng(noise_seed)
        self.last_input = self.node.brain.applied.copy()
        self.incarnation = dict.fromkeys(self.others, 0)
        """The incarnation each other vehicle puts in its broadcasts."""

    # -- what the others send ----------------------------------------------------------

    def broadcast(
        self,
        sender: int,
        sample: int,
        *,
        incarnation: int | None = None,
        status: FaultStatus = FaultStatus.OK,
        view: tuple[ViewEntry, ...] = (),
        epoch: int = 0,
    ) -> Message:
        """``sender``'s state broadcast of ``sample``, as the modem delivers it."""
        if incarnation is None:
            incarnation = self.incarnation[sender]
        return self.fleet.broadcast(sender, sample, incarnation, status, view, epoch)

    def broadcast_at(self, sender: int, sample: int, pose: FloatArray) -> Message:
        """``sender``'s broadcast of ``sample``, OK and with V0's profile, from ``pose``
        instead of its place."""
        msg = StateBroadcast(
            sender=sender,
            sample=sample,
            pose=_pose(pose),
            profile=self.fleet.profile(sample),
            status=FaultStatus.OK,
            incarnation=0,
            epoch=0,
            view=(),
        )
        return self.fleet.delivered(msg)

    def notice(self, sender: int, sample: int) -> Message:
        pose = _pose(self.fleet.places[sample][sender - 1])
        msg = VehicleFaultNotice(
            sender=sender, sample=sample, pose=pose, fault=FaultStatus.ESCAPING
        )
        return self.fleet.delivered(msg)

    # -- the node's own glider ---------------------------------------------------------

    def measure(self) -> Measurement:
        fix = self.own + self.rng.normal(size=3) * self.noise
        heading = float(wrap_angle(float(fix[2])))
        return Measurement(fix[:2].copy(), heading, heading, self.redundant)

    def step(
        self,
        k: int,
        talkers: Iterable[int] | None = None,
        extra: Sequence[Message] = (),
        *,
        view: tuple[ViewEntry, ...] = (),
        epoch: int = 0,
        saying: Iterable[int] | None = None,
    ) -> NodeStep:
        """Sample k: ``talkers`` (default: every other vehicle) broadcast at k-1; those
        in ``saying`` (default: all of them) with ``view`` and ``epoch``."""
        speaking = self.others if talkers is None else list(talkers)
        say = set(speaking if saying is None else saying)
        delivered = (
            [
                self.broadcast(j, k - 1, view=view, epoch=epoch)
                if j in say
                else self.broadcast(j, k - 1)
                for j in speaking
            ]
            if k >= 1
            else []
        )
        delivered += list(extra)
        out = self.node.step(k, delivered, self.measure())
        applied = np.array(out.u, dtype=np.float64)
        if self.bias_w and k >= self.bias_from and not (self.redundant and out.backup):
            applied[2] += self.bias_w
        self.own = vehicle_step(self.own, applied)
        self.last_input = applied
        return out

    def formation_error(self, k: int) -> float:
        """|d_xy - d̄_xy| (m) of the glider at sample k from its initial leader (the
        record's ``err_xy``); the leader sits at its place."""
        parent = self.shape.parent(self.me)
        leader = self.v0[k] if parent == 0 else self.fleet.places[k][parent - 1]
        err = relative_displacement(leader, self.own) - self.shape.offset(self.me)
        return float(np.hypot(err[0], err[1]))

    def coast(self, samples: int) -> None:
        """The node is not stepped: its glider keeps its last input (as the plant does)."""
        for _ in range(samples):
            self.own = vehicle_step(self.own, self.last_input)


# every vehicle/fleet pair the parametrized tests use: the formation leader, a
# middle vehicle and a leaf, in the paper's 5 and in 8
NODES = [(5, 1), (5, 2), (5, 4), (8, 1), (8, 3), (8, 6)]
P = 5


def _events(out: NodeStep, kind: str) -> list[NodeEvent]:
    return [e for e in out.events if e.event == kind]


def test_the_test_configs_have_the_papers_horizon_and_suspicion() -> None:
    config = _config(5)
    assert config.controller.horizon == P
    assert config.membership.suspect_after == 2


# -- (a) control and hold ----------------------------------------------------------------


@pytest.mark.parametrize(("vehicles", "me"), NODES)
def test_with_its_leaders_broadcasts_it_controls_and_broadcasts(vehicles: int, me: int) -> None:
    world = World(vehicles, me)
    shape = world.shape
    for k in range(12):
        out = world.step(k)
        assert out.removed == ()
        assert (out.slot, out.leader) == (me, shape.parent(me))  # slot i holds vehicle i
        np.testing.assert_array_equal(out.target, shape.offset(me))
        assert out.fault == FaultStatus.OK
        assert not out.backup
        assert out.events == []
        if k == 0:  # nothing heard yet from anyone: nothing to follow
            assert out.status == "hold"
        else:
            assert out.status != "hold", k
            assert out.status in {"converged", "iteration_limit", "terminal_relaxed"}
        send = out.send
        assert isinstance(send, StateBroadcast)
        assert (send.sender, send.sample) == (me, k)
        assert send.status == FaultStatus.OK
        assert send.incarnation == 0
        assert send.view == ()
        assert len(send.profile) == P
        np.testing.assert_allclose(send.profile[0], out.u, atol=1e-12)
        np.testing.assert_allclose(send.pose[:2], out.measured[:2], atol=1e-12)
        assert len(world.codec.encode(send)) <= world.config.channel.max_message_bytes
    # it flies in formation, not just anywhere
    assert world.formation_error(12) < 1.0


@pytest.mark.parametrize(("vehicles", "me"), [(n, v) for n, v in NODES if v != 1])
def test_without_any_broadcast_of_its_leader_it_holds(vehicles: int, me: int) -> None:
    """Everyone else talks, but not its leader: it holds, for as long as the leader is
    not yet held faulty (p samples of silence)."""
    world = World(vehicles, me)
    leader = world.shape.parent(me)
    talkers = [v for v in world.others if v != leader]
    u0 = world.node.brain.applied.copy()
    for k in range(P):
        out = world.step(k, talkers)
        assert out.status == "hold", k
        assert out.leader == leader
        assert out.iterations == 0
        np.testing.assert_array_equal(out.u, u0)  # the shifted profile of a steady input
        assert isinstance(out.send, StateBroadcast)


@pytest.mark.parametrize("vehicles", [5, 8])
def test_vehicle_one_follows_v0_from_the_mission_plan_with_no_message(vehicles: int) -> None:
    """V0 is virtual: no message carries it (the others' broadcasts say nothing of V0),
    yet vehicle 1 follows it from sample 1 (it holds only at sample 0, before V0's first
    broadcast sample has passed)."""
    world = World(vehicles, 1)
    for k in range(4 * P):
        out = world.step(k)
        assert (out.slot, out.leader) == (1, 0)
        assert (out.status == "hold") == (k == 0), k
    v0 = world.node.v0.broadcast(4 * P - 1)
    np.testing.assert_allclose(v0.pose[:2], world.v0[4 * P - 1][:2], atol=1e-9)


@pytest.mark.parametrize(("vehicles", "me"), [(5, 1), (5, 4), (8, 1), (8, 6)])
def test_a_deaf_vehicle_steps_down_then_rejoins_when_it_hears_again(vehicles: int, me: int) -> None:
    """Its own modem hears nobody (the others are fine): within p + 2 samples it is in
    communication fault, holds no slot, says so (COMM_FAULT) instead of claiming a slot;
    when it hears the fleet again it rejoins (REJOINING, a new incarnation), and takes
    its slot back once a majority follows its hierarchy."""
    world = World(vehicles, me)
    for k in range(10):
        world.step(k)
    down = None
    for k in range(10, 30):
        out = world.step(k, talkers=[])
        if _events(out, "comm_fault"):
            down = k
        if down is not None:
            assert (out.slot, out.leader) == (0, 0), k
            assert out.fault == FaultStatus.COMM_FAULT, k
            assert isinstance(out.send, StateBroadcast)
            assert out.send.status == FaultStatus.COMM_FAULT
    assert down is not None
    assert down - 10 <= P + 2
    inc = world.node.membership.incarnation
    out = world.step(30)  # it hears them all again
    assert _events(out, "comm_recovered")
    assert out.fault == FaultStatus.REJOINING
    assert world.node.membership.incarnation == next_incarnation(inc)
    back = None
    for k in range(31, 40):  # the others (this harness: everyone, empty views) agree
        out = world.step(k)
        if _events(out, "rejoined"):
            back = k
    assert back is not None
    assert (out.slot, out.leader) == (me, world.shape.parent(me))
    assert out.fault == FaultStatus.OK


def _epoch(removed: Iterable[int]) -> int:
    """The epoch a vehicle of these fleets (at most 8) broadcasts when it holds
    ``removed`` out (PROTOCOL.md: bit v - 1 for vehicle v)."""
    return sum(1 << (v - 1) for v in removed)


MUTE = [(5, 1), (5, 3), (5, 5), (8, 1), (8, 6), (3, 2)]


@pytest.mark.parametrize(("vehicles", "me"), MUTE)
def test_a_mute_vehicle_knows_it_leaves_the_plane_and_is_readmitted(vehicles: int, me: int) -> None:
    """Its transmitter dies at sample 10; it still hears everyone. The others suspect it
    (their broadcasts of 11-13 hold it SUSPECT), then hold it faulty and follow the
    hierarchy without it (from 14: FAULTY, and that hierarchy's epoch). By the sample
    they hold it faulty (p + 2 at the latest) it is out of the plane with no slot, says
    REJOINING with a new incarnation, and stays out while they hold it faulty. When its
    transmitter works again (its broadcast of 30 is heard) they re-admit it: they vouch
    for its new incarnation and follow the full hierarchy again; it takes its slot back."""
    world = World(vehicles, me)
    for k in range(10):
        world.step(k)
    inc = world.node.membership.incarnation
    suspect = (ViewEntry(vehicle=me, state=MemberState.SUSPECT, incarnation=inc),)
    faulty = (ViewEntry(vehicle=me, state=MemberState.FAULTY, incarnation=inc),)
    out_at = None
    for k in range(10, 31):
        if k < 12:
            out = world.step(k)
        elif k < 15:
            out = world.step(k, view=suspect)
        else:
            out = world.step(k, view=faulty, epoch=_epoch([me]))
        if _events(out, "comm_fault"):
            assert out_at is None
            out_at = k
            assert "nobody hears it" in _events(out, "comm_fault")[0].detail
        if out_at is None:
            assert (out.slot, out.fault) == (me, FaultStatus.OK), k
        else:
            assert (out.slot, out.leader) == (0, 0), k
            assert out.fault == FaultStatus.REJOINING, k
            assert isinstance(out.send, StateBroadcast)
            assert out.send.status == FaultStatus.REJOINING
    assert out_at is not None
    assert out_at - 10 <= P  # when the others hold it faulty, and give its slot away
    new = world.node.membership.incarnation
    assert newer_than(new, inc)
    vouch = (ViewEntry(vehicle=me, state=MemberState.ALIVE, incarnation=new),)
    back = None
    for k in range(31, 31 + P):  # its REJOINING broadcast of 30 was heard
        out = world.step(k, view=vouch)
        if _events(out, "rejoined"):
            back = k
    assert back is not None
    assert (out.slot, out.leader) == (me, world.shape.parent(me))
    assert out.fault == FaultStatus.OK


@pytest.mark.parametrize(("vehicles", "me"), MUTE)
def test_a_vehicle_some_others_doubt_stays_in_its_slot(vehicles: int, me: int) -> None:
    """Doubt that is not a majority's, or that does not last, is no mute modem: a
    minority holding it SUSPECT then FAULTY for 20 samples (its refutations lost on
    their links), then everyone holding it SUSPECT for 2 samples (a loss burst that a
    vouch or its next heartbeat clears), and it stays in its slot."""
    world = World(vehicles, me)
    minority = world.others[: (vehicles - 1) // 2]  # the largest minority
    for k in range(10):
        world.step(k)
    inc = world.node.membership.incarnation
    for k in range(10, 30):
        state = MemberState.SUSPECT if k < 13 else MemberState.FAULTY
        view = (ViewEntry(vehicle=me, state=state, incarnation=inc),)
        out = world.step(k, view=view, saying=minority)
        assert not _events(out, "comm_fault"), k
        assert (out.slot, out.fault) == (me, FaultStatus.OK), k
    inc = world.node.membership.incarnation
    for k in range(30, 40):
        view = (ViewEntry(vehicle=me, state=MemberState.SUSPECT, incarnation=inc),)
        out = world.step(k, view=view if k in (32, 33) else ())
        assert not _events(out, "comm_fault"), k
        assert (out.slot, out.fault) == (me, FaultStatus.OK), k


@pytest.mark.parametrize("others_agree", [False, True])
def test_the_electorate_shrinks_only_when_a_majority_follows_the_same_hierarchy(
    others_agree: bool,
) -> None:
    """V1 stops hearing V3 and V4 (sample 10 on) and holds them faulty with a quorum (V2,
    V5 and itself: 3 of 5). If the others still follow the full formation (their epoch:
    nobody removed), the formation agreed on stays all five; when V5 also falls silent
    (a partition: V1 hears V2 alone), 2 of 5 is no majority and V1 steps down. Had it
    shrunk its electorate on its own view to {1, 2, 5}, 2 of 3 would have kept it in
    slot 1 beside the real majority. If the others hold V3 and V4 out too (their epoch
    is V1's), the smaller electorate is agreed and V1, hearing V2, keeps its slot."""
    world = World(5, 1)
    for k in range(10):
        world.step(k)
    epoch = _epoch([3, 4]) if others_agree else _epoch([])
    for k in range(10, 22):
        out = world.step(k, talkers=[2, 5], epoch=epoch)
        assert not _events(out, "comm_fault"), k
    assert set(out.removed) == {3, 4}
    down = None
    for k in range(22, 40):
        out = world.step(k, talkers=[2], epoch=epoch)
        if _events(out, "comm_fault"):
            down = k
    if others_agree:
        assert down is None
        assert set(out.removed) == {3, 4, 5}
        assert (out.slot, out.fault) == (1, FaultStatus.OK)
    else:
        assert down is not None
        assert down <= 22 + P  # V5 held faulty: 2 of 5
        assert (out.slot, out.fault) == (0, FaultStatus.COMM_FAULT)


def test_a_vehicle_out_of_the_plane_that_escapes_says_it_escapes() -> None:
    """A deaf vehicle (COMM_FAULT, out of the plane) whose actuator then fails without
    a spare escapes, and says ESCAPING from then on, not its communication state: the
    others and the record must know it left for good (a random schedule found the
    record still saying REJOINING)."""
    world = World(5, 4, bias_w=0.06, bias_from=20, redundant=False)
    for k in range(10):
        world.step(k)
    escaped = None
    for k in range(10, 40):
        out = world.step(k, talkers=[] if k < 30 else None)
        if k == 17:
            assert out.fault == FaultStatus.COMM_FAULT
        if _events(out, "fdi_escaping"):
            escaped = k
        if escaped is not None:
            assert out.fault == FaultStatus.ESCAPING, k
            assert (out.slot, out.leader) == (0, 0), k
    assert escaped is not None
    assert escaped < 30


# -- (b) silence: faulty, re-formation -------------------------------------------------

SILENT = [
    # (fleet, me, silent vehicle): its own leader, the formation leader, an unrelated
    # vehicle whose removal still moves it, and a leaf whose removal does not
    (5, 2, 1),
    (5, 5, 3),
    (5, 5, 2),
    (5, 3, 5),
    (8, 6, 4),
    (8, 8, 1),
    (8, 1, 2),
    (8, 7, 8),
]


@pytest.mark.parametrize(("vehicles", "me", "silent"), SILENT)
def test_a_vehicle_silent_for_p_samples_is_faulty_and_the_node_reforms(
    vehicles: int, me: int, silent: int
) -> None:
    world = World(vehicles, me)
    before = formation_for(world.config.shape_set(), set())
    after = formation_for(world.config.shape_set(), {silent})
    moved = (after.slot(me), after.leader(me)) != (before.slot(me), before.leader(me))
    last = 6  # its last broadcast is of sample 6 (heard at 7)
    faulty_at = last + P  # silence = k - 6 reaches p
    talking = world.others
    quiet = [v for v in world.others if v != silent]
    reformed_at = None
    for k in range(faulty_at + 8):
        out = world.step(k, talking if k <= last + 1 else quiet)
        assert isinstance(out.send, StateBroadcast)
        claims = {e.vehicle: e for e in out.send.view}
        if k < faulty_at:
            assert out.removed == (), k
            assert (out.slot, out.leader) == (me, world.shape.parent(me))
            assert _events(out, "faulty") == []
            # suspected (and said so) from 2 samples of silence on
            if k >= last + 2:
                assert claims[silent].state == MemberState.SUSPECT, k
            else:
                assert silent not in claims
        else:
            assert out.removed == (silent,), k
            assert claims[silent] == ViewEntry(
                vehicle=silent, state=MemberState.FAULTY, incarnation=0
            )
            assert out.slot == after.slot(me)
            assert out.leader == after.leader(me)
            target = after.target(me)
            assert target is not None
            np.testing.assert_array_equal(out.target, target)
            assert out.leader not in out.removed
            assert out.status != "hold"  # it follows its (new) leader's broadcasts
        if k == faulty_at:
            (faulty,) = _events(out, "faulty")
            assert faulty.subject == silent
            assert "silent 5 samples" in faulty.detail
        reformed = _events(out, "reformed")
        if reformed:
            assert reformed_at is None, "reformed twice"
            reformed_at = k
            (ev,) = reformed
            assert ev.subject == me
            assert f"slot {me} -> {after.slot(me)}" in ev.detail
            assert f"leader {world.shape.parent(me)} -> {after.leader(me)}" in ev.detail
    assert reformed_at == (faulty_at if moved else None)


def test_the_silent_cases_cover_both_a_move_and_no_move() -> None:
    moves = set()
    for vehicles, me, silent in SILENT:
        shapes = _config(vehicles).shape_set()
        a, b = formation_for(shapes, set()), formation_for(shapes, {silent})
        moves.add((a.slot(me), a.leader(me)) != (b.slot(me), b.leader(me)))
    assert moves == {True, False}


@pytest.mark.parametrize(("vehicles", "me"), [(5, 3), (8, 5)])
def test_a_replayed_old_broadcast_is_no_sign_of_life(vehicles: int, me: int) -> None:
    """Once a newer sample was heard, an older broadcast of the same vehicle (a duplicate
    or a late packet) does not refresh its evidence: it is faulty on time."""
    world = World(vehicles, me)
    silent = 2
    quiet = [v for v in world.others if v != silent]
    for k in range(P + 8):
        stale = [world.broadcast(silent, 2)] if k > 7 else []
        out = world.step(k, world.others if k <= 7 else quiet, stale)
        assert (silent in out.removed) == (k >= 6 + P), k


# -- (c) fault notices ---------------------------------------------------------------


@pytest.mark.parametrize(("vehicles", "me"), NODES)
@pytest.mark.parametrize("how", ["notice", "escaping status"])
def test_a_fault_notice_removes_the_sender_at_once(vehicles: int, me: int, how: str) -> None:
    world = World(vehicles, me)
    leaver = 2 if me != 2 else 3
    after = formation_for(world.config.shape_set(), {leaver})
    for k in range(5):
        assert world.step(k).removed == ()
    k = 5
    quiet = [v for v in world.others if v != leaver]
    if how == "notice":
        message = world.notice(leaver, k - 1)
    else:
        message = world.broadcast(leaver, k - 1, status=FaultStatus.ESCAPING)
    out = world.step(k, quiet, [message])
    assert out.removed == (leaver,)
    (gone,) = _events(out, "gone")
    assert gone.subject == leaver
    assert (out.slot, out.leader) == (after.slot(me), after.leader(me))
    assert isinstance(out.send, StateBroadcast)
    assert ViewEntry(vehicle=leaver, state=MemberState.GONE, incarnation=0) in out.send.view
    # for good: no broadcast re-admits it, whatever its incarnation (serial numbers wrap:
    # every value is newer than some other, so only the GONE state can mean "for good")
    for k, inc in zip(range(6, 12), (1, 2, 127, 128, 255, next_incarnation(255)), strict=True):
        back = world.broadcast(leaver, k - 1, incarnation=inc)
        out = world.step(k, quiet, [back])
        assert out.removed == (leaver,)
        assert _events(out, "readmitted") == []


# -- (d) coming back ---------------------------------------------------------------------


@pytest.mark.parametrize(("vehicles", "me", "silent"), SILENT)
def test_a_vehicle_that_comes_back_is_readmitted(vehicles: int, me: int, silent: int) -> None:
    world = World(vehicles, me)
    original = (me, world.shape.parent(me))
    after = formation_for(world.config.shape_set(), {silent})
    moved = (after.slot(me), after.leader(me)) != original
    quiet = [v for v in world.others if v != silent]
    for k in range(20):
        world.step(k, world.others if k <= 3 else quiet)
    assert world.node.membership.faulty() == {silent}
    # back, not yet knowing it was held faulty: the same incarnation is not enough
    for k in range(20, 23):
        out = world.step(k, quiet, [world.broadcast(silent, k - 1, incarnation=0)])
        assert out.removed == (silent,), k
    # it heard the claim and refuted it with incarnation 1: re-admitted at once
    out = world.step(23, quiet, [world.broadcast(silent, 22, incarnation=1)])
    assert out.removed == ()
    (readmitted,) = _events(out, "readmitted")
    assert readmitted.subject == silent
    assert (out.slot, out.leader) == original
    assert len(_events(out, "reformed")) == (1 if moved else 0)
    # and it vouches for the returned vehicle, with its new incarnation
    assert isinstance(out.send, StateBroadcast)
    assert ViewEntry(vehicle=silent, state=MemberState.ALIVE, incarnation=1) in out.send.view
    world.incarnation[silent] = 1
    for k in range(24, 24 + 2 * P):
        out = world.step(k)  # everyone talks again
        assert out.removed == ()
        assert (out.slot, out.leader) == original
        assert out.status != "hold"


# -- (e) local FDI -------------------------------------------------------------------------

FDI_NODES = [(5, 1), (5, 3), (8, 2), (8, 6)]
BIAS_FROM = 10


@pytest.mark.parametrize(("vehicles", "me"), FDI_NODES)
def test_an_unrecoverable_yaw_bias_makes_the_node_escape(vehicles: int, me: int) -> None:
    world = World(vehicles, me, bias_w=0.06, bias_from=BIAS_FROM, redundant=False)
    fdi = world.config.fdi
    outs = [world.step(k) for k in range(BIAS_FROM + fdi.window + fdi.escape_after + 10)]
    for out in outs[:BIAS_FROM]:
        assert out.fault == FaultStatus.OK
    detected = next(k for k, o in enumerate(outs) if o.fault != FaultStatus.OK)
    # the first biased move is measured at BIAS_FROM + 1; caught within the window
    assert BIAS_FROM < detected <= BIAS_FROM + fdi.window
    assert outs[detected].fault == FaultStatus.ACTUATOR_FAULT
    (ev,) = _events(outs[detected], "fdi_actuator_fault")
    assert ev.subject == me
    assert ev.detail.startswith("w ")  # isolated to the yaw channel
    escaped = detected + fdi.escape_after
    for k in range(detected, escaped):
        assert outs[k].fault == FaultStatus.ACTUATOR_FAULT, k
        assert isinstance(outs[k].send, StateBroadcast)
        assert outs[k].slot == me
    out = outs[escaped]
    assert out.fault == FaultStatus.ESCAPING
    assert {e.event for e in out.events} >= {"fdi_escaping", "modem_off"}
    notice = out.send
    assert isinstance(notice, VehicleFaultNotice)
    assert (notice.sender, notice.sample, notice.fault) == (me, escaped, FaultStatus.ESCAPING)
    notices = [k for k, o in enumerate(outs) if isinstance(o.send, VehicleFaultNotice)]
    assert notices == [escaped]  # once
    limits = world.config.controller.settings().limits
    prev = outs[escaped - 1].u
    for out in outs[escaped:]:
        assert out.fault == FaultStatus.ESCAPING
        assert out.status == "escaping"
        assert (out.slot, out.leader) == (0, 0)
        assert not out.backup
        assert limits.violation(out.u[None, :], prev) <= 1e-12  # still within (1a)-(1b)
        prev = out.u
    for out in outs[escaped + 1 :]:
        assert out.send is None  # modem off
        assert out.events == []
    # to the surface: slowest speed, straight
    np.testing.assert_allclose(outs[-1].u, [limits.v_min, 0.0, 0.0])


@pytest.mark.parametrize(("vehicles", "me"), FDI_NODES)
def test_a_recoverable_yaw_bias_makes_the_node_reconfigure(vehicles: int, me: int) -> None:
    world = World(vehicles, me, bias_w=0.06, bias_from=BIAS_FROM, redundant=True)
    fdi = world.config.fdi
    outs = [world.step(k) for k in range(BIAS_FROM + 40)]
    detected = next(k for k, o in enumerate(outs) if o.fault != FaultStatus.OK)
    assert BIAS_FROM < detected <= BIAS_FROM + fdi.window
    assert outs[detected].fault == FaultStatus.ACTUATOR_FAULT
    switched = detected + fdi.reconfigure_after
    (ev,) = _events(outs[switched], "fdi_reconfigured")
    assert ev.subject == me
    for k, out in enumerate(outs):
        assert isinstance(out.send, StateBroadcast), k  # never a notice, never silent
        assert out.send.status == out.fault
        assert out.status != "escaping"
        assert out.slot == me
        assert out.backup == (k >= switched)
        if k >= switched:
            assert out.fault == FaultStatus.RECONFIGURED, k
    assert not any(_events(o, "fdi_escaping") for o in outs)
    # on the backup actuator it flies in formation again
    assert world.formation_error(len(outs)) < 1.0


@pytest.mark.parametrize(("vehicles", "me"), FDI_NODES)
def test_no_bias_no_fault(vehicles: int, me: int) -> None:
    world = World(vehicles, me, noise_seed=7)
    for k in range(40):
        out = world.step(k)
        assert out.fault == FaultStatus.OK
        assert not any(e.event.startswith("fdi_") for e in out.events)


# -- (f) resuming after a stop ---------------------------------------------------------------

STOP_NODES = [(5, 2), (5, 5), (8, 1), (8, 7)]


@pytest.mark.parametrize(("vehicles", "me"), STOP_NODES)
def test_resume_restarts_the_view(vehicles: int, me: int) -> None:
    """After a gap longer than p without listening, nobody is held faulty right away;
    the fresh view's clock runs from the resume sample. Its slot may have been given
    away meanwhile: it waits out of the plane (communication fault, no slot) until it
    hears a majority."""
    world = World(vehicles, me)
    for k in range(8):
        world.step(k)
    missed = 4 * P
    world.coast(missed)
    k = 8 + missed
    ev = world.node.resume(k, missed)
    assert ev == NodeEvent("resumed", me, f"missed {missed} samples")
    for j in range(k, k + P):
        out = world.step(j, talkers=[])  # nothing delivered yet
        assert out.removed == (), j
        assert out.fault == FaultStatus.COMM_FAULT
        assert (out.slot, out.leader) == (0, 0)
    out = world.step(k + P, talkers=[])  # silent p samples since the resume: now faulty
    assert out.removed == tuple(world.others)


@pytest.mark.parametrize(("vehicles", "me"), STOP_NODES)
def test_resume_with_broadcasts_keeps_everyone(vehicles: int, me: int) -> None:
    world = World(vehicles, me)
    for k in range(8):
        world.step(k)
    world.coast(20)
    world.node.resume(28, 20)
    back = None
    for k in range(28, 40):
        out = world.step(k)
        assert out.removed == (), k
        assert out.status != "hold"
        assert _events(out, "faulty") == []
        if back is None and out.fault == FaultStatus.OK:
            back = k
            assert (out.slot, out.leader) == (me, world.shape.parent(me))
    assert back is not None  # hears a majority, which agrees: back in its slot
    assert back <= 28 + 3


@pytest.mark.parametrize(("vehicles", "me"), STOP_NODES)
def test_a_resumed_node_listens_a_full_window_before_it_claims_anything(
    vehicles: int, me: int
) -> None:
    """Stopped or starved (a realtime agent that skipped samples), it is the one that
    missed everything: it holds nobody out on the strength of the gap, and its view
    carries no claim for p samples, even about vehicles that really are silent."""
    world = World(vehicles, me)
    for k in range(8):
        world.step(k)
    world.coast(20)
    world.node.resume(28, 20)
    silent = world.others[-1]
    talkers = [v for v in world.others if v != silent]
    for k in range(28, 28 + P):
        out = world.step(k, talkers)
        assert out.removed == (), k
        assert isinstance(out.send, StateBroadcast)
        assert all(e.state == MemberState.ALIVE for e in out.send.view), (k, out.send.view)
    out = world.step(28 + P, talkers)  # a full window of its own silence: now it knows
    assert out.removed == (silent,)
    assert isinstance(out.send, StateBroadcast)
    assert any(e.vehicle == silent and e.state == MemberState.FAULTY for e in out.send.view)


@pytest.mark.parametrize(("vehicles", "me"), [(5, 3), (8, 6)])
@pytest.mark.parametrize("missed", [3, 20])
def test_a_stop_is_not_an_actuator_fault(vehicles: int, me: int, missed: int) -> None:
    world = World(vehicles, me)
    for k in range(10):
        world.step(k)
    world.coast(missed)  # the glider coasts on the input the node commanded
    k = 10 + missed
    world.node.resume(k, missed)
    for j in range(k, k + 10):
        out = world.step(j)
        assert not any(e.event.startswith("fdi_") for e in out.events), (j, out.events)
        assert world.node.fdi.status == FaultStatus.OK  # (it may be rejoining meanwhile)
        assert not out.backup


@pytest.mark.parametrize(("budget", "trimmed"), [(32, True), (64, False)])
def test_a_view_that_does_not_fit_the_frame_is_trimmed_and_counted(
    budget: int, trimmed: bool
) -> None:
    """A healthy node (it hears 4 of 7) that holds three silent vehicles faulty has a
    view of three claims; it must fit the frame budget (the least useful entries go)
    and the entries dropped are counted."""
    config = parse_config(
        {
            "fleet": {"vehicles": 8},
            "channel": {"max_message_bytes": budget},
            "sensors": {"noise_std": [0.0, 0.0, 0.0]},
        }
    )
    p = config.controller.horizon
    codec = Codec(b"k" * 32, p, config.controller.settings().limits)
    node = VehicleNode(config, 1, codec)
    profile = ((0.3, 0.0, 0.0),) * p
    out = None
    for k in range(p + 3):
        talk = [
            StateBroadcast(sender=v, sample=k - 1, pose=(0.0, -2.0 * v, 0.0), profile=profile)
            for v in (2, 3, 4, 5)
            if k > 0
        ]
        out = node.step(k, talk, Measurement(np.zeros(2), 0.0, 0.0, True))
    assert out is not None
    assert isinstance(out.send, StateBroadcast)
    assert node.membership.faulty() == {6, 7, 8}
    assert node.membership.healthy(p + 2)
    assert len(codec.encode(out.send)) <= budget
    full = len(node.membership.view(p + 2))
    assert full == 3
    if trimmed:
        assert len(out.send.view) < full
        assert node.stats["view_entries_trimmed"] > 0
    else:
        assert len(out.send.view) == full
        assert node.stats["view_entries_trimmed"] == 0


# -- one-way links: a proxy --------------------------------------------------------------


@pytest.mark.parametrize("vehicles", [3, 5, 8, 12])
@pytest.mark.parametrize("removed", [(), (2,)])
@pytest.mark.parametrize("heading", [0.0, 0.7, -2.9])
def test_the_displacement_to_v0_is_the_shape_tree_composed(
    vehicles: int, removed: tuple[int, ...], heading: float
) -> None:
    """Against an independent construction: the formation placed behind V0, then V0 seen
    from each slot (relative_displacement)."""
    from fleet_agents.node import displacement_to_v0

    config = _config(vehicles)
    formation = formation_for(config.shape_set(), set(removed))
    assert formation.shape is not None
    v0 = np.array([3.0, -4.0, heading])
    poses = place_formation(formation.shape, v0)
    for vehicle in formation.assignment:
        slot = formation.slot(vehicle)
        assert slot is not None
        expected = relative_displacement(v0, poses[slot - 1])
        np.testing.assert_allclose(displacement_to_v0(formation, vehicle), expected, atol=1e-12)


@pytest.mark.parametrize(("vehicles", "me"), [(5, 2), (5, 4), (5, 5), (8, 6)])
def test_a_follower_that_cannot_hear_its_alive_leader_follows_v0_then_returns(
    vehicles: int, me: int
) -> None:
    """A one-way link: the others hear the leader and vouch for it, this follower does
    not. Within p + 2 samples it follows V0 (no stale dead reckoning), keeps everyone in
    the formation, and goes back to its leader when it hears it again."""
    world = World(vehicles, me)
    leader = world.shape.parent(me)
    for k in range(10):
        world.step(k)
    others = [v for v in world.others if v != leader]
    vouch = ViewEntry(vehicle=leader, state=MemberState.ALIVE, incarnation=0)
    proxy_at = None
    for k in range(10, 40):  # the leader's broadcasts do not reach this vehicle
        extra = [world.broadcast(others[0], k - 1, view=(vouch,))]
        out = world.step(k, [v for v in others if v != others[0]], extra)
        assert out.removed == (), k
        assert out.leader == leader  # still its leader in the formation
        if _events(out, "proxy"):
            proxy_at = k
        if proxy_at is None:
            assert k - 10 < P + 2
    assert proxy_at is not None
    assert proxy_at - 10 <= P + 2
    assert world.formation_error(39) < 1.0
    out = world.step(40)  # the link is back
    assert _events(out, "proxy_end")
    for k in range(41, 50):
        out = world.step(k)
        assert out.status != "hold"
    assert world.formation_error(49) < 1.0


@pytest.mark.parametrize(("vehicles", "me"), [(5, 1), (5, 3), (8, 1), (8, 6)])
def test_out_of_the_plane_a_vehicle_keeps_its_place_and_avoids_no_one(
    vehicles: int, me: int
) -> None:
    """A vehicle back from a communication fault is at another depth, and the vehicle
    that held its slot meanwhile may sit right where it is (after a partition heals it
    follows this one, when this one leads the formation). The rejoining vehicle keeps
    its place behind V0 without steering around it (one that fled slowed the whole
    formation and took it 9 m off its plan, found on a healed partition), and enters
    the plane only once that vehicle has moved off its path."""
    world = World(vehicles, me)
    for k in range(10):
        world.step(k)
    for k in range(10, 20):  # deaf: in communication fault, out of the plane
        world.step(k, talkers=[])
    assert world.node.status == FaultStatus.COMM_FAULT
    squatter = world.others[0]
    own_place = world.fleet.places

    def on_top(sample: int) -> Message:
        """The squatter's broadcast: in the plane, at this vehicle's own place."""
        return world.broadcast_at(squatter, sample, own_place[sample][me - 1])

    avoided = world.node.stats["separation_steps"]
    others = [v for v in world.others if v != squatter]
    for k in range(20, 35):
        out = world.step(k, others, [on_top(k - 1)])
        assert out.fault in (FaultStatus.COMM_FAULT, FaultStatus.REJOINING), k
        assert (out.slot, out.leader) == (0, 0), k
        # at its place (fleeing took it 1.4-1.8 m off it in this harness)
        assert world.formation_error(k) < 1.0, (k, world.formation_error(k))
    assert world.node.stats["separation_steps"] == avoided  # no constraint against it
    back = next(
        (k for k in range(35, 45) if world.step(k).fault == FaultStatus.OK), None
    )  # the squatter is back at its own place: the way in is clear
    assert back is not None
    assert back <= 35 + 2, back


@pytest.mark.parametrize(
    ("me", "other", "waits"), [(3, 2, True), (2, 3, False), (5, 1, True), (1, 5, False)]
)
def test_two_vehicles_rejoining_at_one_place_enter_the_plane_one_after_the_other(
    me: int, other: int, waits: bool
) -> None:
    """Neither is in the plane, so neither is in the other's way; entering at the same
    sample, they met in it (0.22 m apart: a 3-way partition of 6 with no majority, both
    back at once, found by a random schedule). A rejoining vehicle of a lower number
    counts as in the plane for the clear-way rule: the lower enters, the higher waits."""
    world = World(5, me)
    for k in range(10):
        world.step(k)
    for k in range(10, 20):  # deaf: in communication fault, out of the plane
        world.step(k, talkers=[])
    assert world.node.status == FaultStatus.COMM_FAULT

    def rejoining_on_top(sample: int) -> Message:
        msg = StateBroadcast(
            sender=other,
            sample=sample,
            pose=_pose(world.fleet.places[sample][me - 1]),
            profile=world.fleet.profile(sample),
            status=FaultStatus.REJOINING,
            incarnation=next_incarnation(world.incarnation[other]),
            epoch=0,
            view=(),
        )
        return world.fleet.delivered(msg)

    talkers = [v for v in world.others if v != other]
    faults = [world.step(k, talkers, [rejoining_on_top(k - 1)]).fault for k in range(20, 32)]
    if waits:
        assert FaultStatus.OK not in faults, faults
    else:
        assert faults[-1] == FaultStatus.OK, faults


def test_the_controller_is_told_how_old_each_neighbours_broadcast_is() -> None:
    """A vehicle flying 1.2 m beside this one (a neighbour to keep clear of) broadcasts
    every sample, then is lost for two samples: the controller gets its path with the
    age of the broadcast it comes from, 1 while it is heard, 2 and 3 while it is not
    (what the separation kept from it grows with), 1 again once it is heard."""
    vehicles, me = 5, 4
    world = World(vehicles, me)
    beside = 5
    ages: list[list[int]] = []
    step = world.node.brain.step

    def spy(*args: object, **kwargs: object) -> object:
        ages.append(list(args[5]) if len(args) > 5 else [])
        return step(*args, **kwargs)  # type: ignore[arg-type]

    world.node.brain.step = spy  # type: ignore[method-assign]

    def alongside(sample: int) -> Message:
        q = world.fleet.places[sample][me - 1]
        c, s = np.cos(q[2]), np.sin(q[2])
        return world.broadcast_at(beside, sample, q + np.array([-1.2 * s, 1.2 * c, 0.0]))

    others = [v for v in world.others if v != beside]
    for k in range(1, 8):
        world.step(k, others, [alongside(k - 1)])
    world.step(8, others)
    world.step(9, others)
    world.step(10, others, [alongside(9)])
    assert [a for a in ages[-4:]] == [[1], [2], [3], [1]], ages[-6:]


@pytest.mark.parametrize(("vehicles", "me"), [(5, 1), (5, 4), (8, 3)])
def test_a_vehicle_whose_majority_only_said_it_stepped_down_waits_for_it(
    vehicles: int, me: int
) -> None:
    """Every other vehicle says COMM_FAULT (on a late channel, the echo of a step-down
    they are already back from): this one has no quorum without them, but it hears
    them, so it keeps its slot, its formation, its epoch and a view without claims
    about them, and says so (``quorum_wait``); when they come back (REJOINING) it has
    its quorum again without ever stepping down."""
    world = World(vehicles, me)
    for k in range(10):
        world.step(k)
    slot, epoch = world.node.slot, world.node.membership.epoch()

    def down(k: int, status: FaultStatus, inc: int = 0) -> list[Message]:
        return [world.broadcast(j, k - 1, status=status, incarnation=inc) for j in world.others]

    first = world.step(10, [], down(10, FaultStatus.COMM_FAULT))
    assert [e.event for e in first.events].count("quorum_wait") == 1
    for k in range(10, 13):
        out = first if k == 10 else world.step(k, [], down(k, FaultStatus.COMM_FAULT))
        assert world.node.membership.faulty() == set(world.others)  # it does hold them out
        assert out.fault == FaultStatus.OK, k
        assert (out.slot, out.removed, out.epoch) == (slot, (), epoch), k
        assert isinstance(out.send, StateBroadcast)
        assert not [e for e in out.send.view if e.state == MemberState.FAULTY], k
        assert not _events(out, "comm_fault"), k
    back = world.step(13, [], down(13, FaultStatus.REJOINING, inc=1))
    assert back.fault == FaultStatus.OK
    assert world.node.membership.quorum(13)
    for k in range(14, 20):
        out = world.step(k, view=(), saying=())
        assert out.fault == FaultStatus.OK, k
        assert not _events(out, "comm_fault"), k


def test_a_vehicle_whose_majority_stays_down_steps_down_after_the_wait() -> None:
    """The others keep saying COMM_FAULT: after p broadcasts of waiting it steps down,
    as a vehicle without a majority must."""
    world = World(5, 2)
    for k in range(10):
        world.step(k)
    downs = []
    for k in range(10, 10 + 3 * P):
        msgs = [world.broadcast(j, k - 1, status=FaultStatus.COMM_FAULT) for j in world.others]
        out = world.step(k, [], msgs)
        downs += [k for _ in _events(out, "comm_fault")]
        if out.fault != FaultStatus.OK:
            break
    assert downs == [10 + P], downs


def test_a_waiting_vehicle_keeps_the_formation_it_flew_and_stops_waiting_when_it_changes() -> None:
    """V2 and V3 say COMM_FAULT from sample 10 while V1 and V5 fall silent (found by a
    review): V4 re-forms without V2 and V3 while V1 and V5 still count, and waits once
    they no longer do; it keeps exactly the formation it flew the sample before, and
    when V1 and V5 go FAULTY (nothing it waits for) it steps down instead of
    re-forming without them on a majority of vehicles out of the plane."""
    world = World(5, 4)
    for k in range(10):
        world.step(k)
    outs = {}
    for k in range(10, 20):
        msgs = [world.broadcast(j, k - 1, status=FaultStatus.COMM_FAULT) for j in (2, 3)]
        outs[k] = world.step(k, [], msgs)
        if outs[k].fault != FaultStatus.OK:
            break
    waited = [k for k, o in outs.items() if _events(o, "quorum_wait")]
    assert len(waited) == 1, waited
    start = waited[0]
    down = max(outs)
    assert outs[down].fault == FaultStatus.COMM_FAULT
    for k in range(start, down):
        assert outs[k].removed == outs[start - 1].removed == (2, 3), (k, outs[k].removed)
        assert outs[k].slot == outs[start - 1].slot, k
        assert not _events(outs[k], "reformed"), k
    assert down <= start + world.horizon
