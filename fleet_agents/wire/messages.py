"""Every message that crosses between processes, as strict pydantic models.

Two families, distinguished by how they travel (see ``docs/PROTOCOL.md``):

- *acoustic* messages go from vehicle to vehicle through the simulated modem and are
  bit-packed to fit a 32-byte frame (:class:`StateBroadcast`, :class:`VehicleFaultNotice`);
- *control* messages go over Zenoh between the orchestrator, the agents and the recorder
  and are msgpack maps (ticks, acks, readiness, chaos commands, telemetry, the acoustic
  envelope that carries a frame with its simulation metadata).

Models are frozen and strict: ``extra="forbid"``, no type coercion, no NaN or inf,
every number bounded. Each concrete message has a unique ``TYPE`` code and is listed in
:data:`MESSAGE_TYPES` (a test fails when a subclass is missing from it).
"""

from __future__ import annotations

import enum
from functools import lru_cache
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator

__all__ = [
    "ACOUSTIC_TYPES",
    "INPUT_BOUND",
    "MAX_VIEW",
    "MESSAGE_TYPES",
    "OUT_OF_PLANE",
    "POSITION_RANGE_M",
    "Ack",
    "AcousticEnvelope",
    "Blackout",
    "ChannelRecords",
    "ChaosCommand",
    "Corrupt",
    "DropLink",
    "Duplicate",
    "FaultStatus",
    "FleetEvent",
    "Hello",
    "MemberState",
    "Message",
    "OverrideDelay",
    "OverrideLoss",
    "Partition",
    "Reorder",
    "Shutdown",
    "StateBroadcast",
    "Telemetry",
    "Tick",
    "V0State",
    "VehicleFaultNotice",
    "ViewEntry",
    "triple",
    "view_entry",
]

POSITION_RANGE_M = 2**21 / 100.0
"""Acoustic positions are sent modulo 2·POSITION_RANGE_M (41 943.04 m), at 1 cm."""


class FaultStatus(enum.IntEnum):
    """A vehicle's own fault state, as its local FDI sees it (3 bits on the wire)."""

    OK = 0
    ACTUATOR_FAULT = 1
    SENSOR_FAULT = 2
    RECONFIGURED = 3
    """A fault was isolated and the redundant actuator or sensor took over."""
    ESCAPING = 4
    """Unrecoverable: the vehicle leaves the formation and switches its modem off."""
    COMM_FAULT = 5
    """Communication fault: the vehicle cannot hear a strict majority of the formation
    it last agreed on (a partition's minority, or a deaf modem). It leaves the plane for
    the surface, keeps listening, and rejoins when it hears a majority again."""
    REJOINING = 6
    """Back from a communication fault: it holds a majority in again and has taken a new
    incarnation, so the others re-admit it; it takes its slot once a majority follows
    the same hierarchy as it does (their epochs equal its own)."""


OUT_OF_PLANE = frozenset({FaultStatus.ESCAPING, FaultStatus.COMM_FAULT, FaultStatus.REJOINING})
"""Fault states of vehicles that have left the plane (they hold no slot)."""


class MemberState(enum.IntEnum):
    """What a vehicle believes of another one (2 bits on the wire). ``GONE``: it left
    the formation for good (its fault notice or ESCAPING status was heard)."""

    ALIVE = 0
    SUSPECT = 1
    FAULTY = 2
    GONE = 3


def _strict_enum(cls: type[enum.IntEnum]) -> BeforeValidator:
    """Accept an instance of ``cls`` or a plain int member value; nothing else."""

    def check(value: Any) -> Any:
        if isinstance(value, cls):
            return value
        if type(value) is int:
            return cls(value)  # ValueError for a non-member: reported by pydantic
        raise ValueError(f"expected an integer code of {cls.__name__}, got {type(value).__name__}")

    return BeforeValidator(check)


VehicleId = Annotated[int, Field(ge=1, le=255)]
AnyVehicleId = Annotated[int, Field(ge=0, le=255)]  # 0 is the virtual leader V0
Sample = Annotated[int, Field(ge=0, le=2**32 - 1)]
CellIndex = Annotated[int, Field(ge=-(2**31), le=2**31 - 1)]
"""One coordinate of a spatial cell (:mod:`fleet_agents.comm.cells`)."""
Incarnation = Annotated[int, Field(ge=0, le=255)]  # a serial number mod 2^8 (RFC 1982)
Coordinate = Annotated[float, Field(ge=-1e7, le=1e7)]
Heading = Annotated[float, Field(ge=-4.0, le=4.0)]
Seconds = Annotated[float, Field(ge=0.0, le=1e9)]
Probability = Annotated[float, Field(ge=0.0, le=1.0)]
Status = Annotated[FaultStatus, _strict_enum(FaultStatus)]
Member = Annotated[MemberState, _strict_enum(MemberState)]
Pose = tuple[Coordinate, Coordinate, Heading]
INPUT_BOUND = 10.0
"""The largest magnitude of an input (v, s or w) a message carries."""
_InputValue = Annotated[float, Field(ge=-INPUT_BOUND, le=INPUT_BOUND)]
Input = tuple[_InputValue, _InputValue, _InputValue]


MAX_VIEW = 14
"""View entries a state broadcast can carry: 14 of 18 bits fill a 64-byte frame."""


def triple(values: Any) -> tuple[float, float, float]:
    """Three numbers (a pose or an input row, e.g. a numpy (3,) array) as a message field."""
    return (float(values[0]), float(values[1]), float(values[2]))


class Message(BaseModel):
    """Base of every message: strict, frozen, no unknown fields, no NaN or inf."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True, allow_inf_nan=False)
    TYPE: ClassVar[int]


class ViewEntry(BaseModel):
    """One entry of the compact fault view: what the sender believes of ``vehicle``."""

    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)
    vehicle: VehicleId
    state: Member
    incarnation: Incarnation


@lru_cache(maxsize=4096)
def view_entry(vehicle: int, state: MemberState, incarnation: int) -> ViewEntry:
    """The (validated) entry, shared: entries are frozen, and few distinct ones are in use
    at once, while a fleet's views hold many (each frame decoded, each view built, at every
    vehicle and sample: 3.4 us for each new model, against a lookup)."""
    return ViewEntry(vehicle=vehicle, state=state, incarnation=incarnation)


# -- acoustic messages ---------------------------------------------------------------


class StateBroadcast(Message):
    """The periodic state broadcast of one vehicle; it doubles as its heartbeat.

    ``sample`` is the sender's sample index (its clock); ``pose`` its measured pose
    (m, m, rad); ``profile`` its optimized inputs for samples ``sample..sample+p-1``;
    ``status`` and ``incarnation`` its own fault state and incarnation number;
    ``epoch`` the hierarchy it is following (the set it holds out: see
    ``Membership.epoch``); ``view`` the non-alive entries of its membership view.
    """

    TYPE: ClassVar[int] = 1
    kind: Literal["state"] = "state"
    sender: VehicleId
    sample: Sample
    pose: Pose
    profile: tuple[Input, ...] = Field(min_length=1, max_length=15)
    status: Status = FaultStatus.OK
    incarnation: Incarnation = 0
    epoch: Annotated[int, Field(ge=0, le=255)] = 0
    view: tuple[ViewEntry, ...] = Field(default=(), max_length=MAX_VIEW)

    @field_validator("view")
    @classmethod
    def _unique_view(cls, view: tuple[ViewEntry, ...]) -> tuple[ViewEntry, ...]:
        ids = [e.vehicle for e in view]
        if len(set(ids)) != len(ids):
            raise ValueError(f"view: expected one entry per vehicle, got vehicles {ids}")
        return view


class VehicleFaultNotice(Message):
    """Sent by a vehicle whose fault is unrecoverable, just before its modem goes off."""

    TYPE: ClassVar[int] = 2
    kind: Literal["fault_notice"] = "fault_notice"
    sender: VehicleId
    sample: Sample
    pose: Pose
    fault: Status
    incarnation: Incarnation = 0


# -- control messages (msgpack over Zenoh) -----------------------------------------


class Hello(Message):
    """Readiness handshake: a process announces it is up and subscribed."""

    TYPE: ClassVar[int] = 32
    kind: Literal["hello"] = "hello"
    role: Literal["agent", "recorder", "orchestrator"]
    vehicle: AnyVehicleId
    pid: Annotated[int, Field(ge=0, le=2**31)]
    protocol: Annotated[int, Field(ge=1, le=7)]


class Tick(Message):
    """Lockstep clock: sample ``sample`` starts; ``expected`` names the acoustic
    messages sent during the previous sample as (sender, sequence) pairs, so an agent
    steps only once it holds them (or the barrier times out)."""

    TYPE: ClassVar[int] = 33
    kind: Literal["tick"] = "tick"
    sample: Sample
    time_s: Seconds
    expected: tuple[tuple[AnyVehicleId, Sample], ...] = Field(default=(), max_length=256)
    cells: tuple[tuple[CellIndex, CellIndex], ...] = Field(default=(), max_length=256)
    """With spatial cells, the cell each message of ``expected`` was sent from (same
    length and order); without them, empty. An agent waits only for the messages sent
    from the cells it is sure to hear (:meth:`CellTracker.awaits`)."""
    frozen: tuple[VehicleId, ...] = Field(default=(), max_length=255)
    """The vehicles stopped (SIGSTOP) at this sample: a stopped agent finds the ticks of
    its stop queued when it resumes, and must run none of them (it coasts to the first
    tick that does not name it)."""

    @model_validator(mode="after")
    def _cells_match(self) -> Tick:
        if self.cells and len(self.cells) != len(self.expected):
            raise ValueError(
                f"cells: expected none or one per expected message ({len(self.expected)}), "
                f"got {len(self.cells)}"
            )
        return self


class Ack(Message):
    """An agent finished sample ``sample``; ``sent_seq`` is the sequence number of the
    acoustic message it sent (``None`` if it sent nothing, e.g. modem off)."""

    TYPE: ClassVar[int] = 34
    kind: Literal["ack"] = "ack"
    vehicle: AnyVehicleId
    sample: Sample
    sent_seq: Sample | None = None
    sent_cell: tuple[CellIndex, CellIndex] | None = None
    """With spatial cells, the cell it sent that message from."""
    missing: Annotated[int, Field(ge=0, le=256)] = 0
    """Messages named by the tick that had not arrived when the barrier timed out."""
    deadline_missed: bool = False
    """realtime: the sample ended after the next one should have started."""
    records: Annotated[int, Field(ge=0, le=65535)] = 0
    """The record messages (Telemetry, FleetEvent, ChannelRecords) the agent published
    for this sample before this ack: the orchestrator calls the sample complete once it
    holds them all (messages on different keys may arrive out of order)."""


class Shutdown(Message):
    """The orchestrator asks every process to stop."""

    TYPE: ClassVar[int] = 35
    kind: Literal["shutdown"] = "shutdown"
    reason: Annotated[str, Field(max_length=200)]


class AcousticEnvelope(Message):
    """An acoustic frame as it travels over Zenoh, with the simulator's metadata.

    ``frame`` is exactly what the modem sends (it is what is counted against the bit
    budget); ``seq``, ``time_s`` and ``position`` (the sender's true x, y) are the
    simulator's oracle, used by the channel model and never by the receiving agent.
    """

    TYPE: ClassVar[int] = 36
    kind: Literal["envelope"] = "envelope"
    sender: VehicleId
    seq: Sample
    time_s: Seconds
    position: tuple[Coordinate, Coordinate]
    frame: Annotated[bytes, Field(min_length=1, max_length=256)]


class Telemetry(Message):
    """Ground truth of one vehicle at one sample, for the recorder (bypasses the shim)."""

    TYPE: ClassVar[int] = 37
    kind: Literal["telemetry"] = "telemetry"
    vehicle: VehicleId
    sample: Sample
    time_s: Seconds
    true_pose: Pose
    measured_pose: Pose
    u: Input
    cost: Annotated[float, Field(ge=0.0, le=1e12)]
    solver_status: Annotated[str, Field(max_length=32)]
    iterations: Annotated[int, Field(ge=0, le=10_000)]
    solve_ms: Annotated[float, Field(ge=0.0, le=1e6)]
    leader: AnyVehicleId
    followed: AnyVehicleId
    """Whose broadcast it steers by: its leader, or V0 (0) as a proxy when it has not
    heard its leader for p samples, or when it holds no slot."""
    slot: Annotated[int, Field(ge=0, le=255)]
    target: Pose
    """The desired displacement d̄ of the vehicle's slot from its leader."""
    fault: Status
    removed: tuple[VehicleId, ...] = Field(default=(), max_length=255)
    """The vehicles this agent holds out of the formation (its view)."""
    epoch: Annotated[int, Field(ge=0, le=255)] = 0
    incarnation: Incarnation = 0


class V0State(Message):
    """The virtual leader at ``sample``: its exact pose and its reference inputs for
    ``sample..sample+p-1``, as every vehicle computes it from the mission plan. A
    record (``telemetry_v0.csv``): V0 is no process and sends nothing."""

    TYPE: ClassVar[int] = 38
    kind: Literal["v0"] = "v0"
    sample: Sample
    time_s: Seconds
    pose: Pose
    profile: tuple[Input, ...] = Field(min_length=1, max_length=15)


ChannelRow = tuple[
    Annotated[float, Field(ge=0.0, le=1e9)],  # time_s (decided at)
    AnyVehicleId,  # sender
    Sample,  # seq
    Annotated[str, Field(max_length=16)],  # kind
    Annotated[int, Field(ge=0, le=65536)],  # bytes
    bool,  # delivered
    Annotated[str, Field(max_length=32)],  # reason
    Annotated[float, Field(ge=0.0, le=1e9)],  # delay_s
    Annotated[float, Field(ge=0.0, le=2e9)],  # arrival_s
    Annotated[float, Field(ge=0.0, le=1e8)],  # distance_m
    Annotated[float, Field(ge=-1e4, le=1e4)] | None,  # snr_db
    Annotated[float, Field(ge=-1e4, le=1e4)] | None,  # sinr_db
    Annotated[float, Field(ge=0.0, le=1.0)],  # per
    Annotated[str, Field(max_length=32)],  # chaos
    Annotated[str, Field(max_length=32)],  # outcome
]


class ChannelRecords(Message):
    """The channel decisions one receiver made during one sample, for the recorder."""

    TYPE: ClassVar[int] = 39
    kind: Literal["channel_records"] = "channel_records"
    receiver: VehicleId
    sample: Sample
    rows: tuple[ChannelRow, ...] = Field(default=(), max_length=1024)
    part: Annotated[int, Field(ge=0, le=255)] = 0
    """Which batch of the receiver's decisions of that sample this is (0, 1, ...): with
    ``receiver`` and ``sample`` it names the message, so the recorder drops a replay."""


class FleetEvent(Message):
    """Something an agent saw or did: a fault detected (by FDI or by silence), a vehicle
    suspected, declared faulty, re-admitted, a refutation, a change of slot or leader."""

    TYPE: ClassVar[int] = 40
    kind: Literal["event"] = "event"
    vehicle: VehicleId
    sample: Sample
    event: Annotated[str, Field(max_length=32)]
    subject: AnyVehicleId
    detail: Annotated[str, Field(max_length=200)] = ""
    index: Annotated[int, Field(ge=0, le=255)] = 0
    """The event's place among the vehicle's events of that sample (0, 1, ...): with
    ``vehicle`` and ``sample`` it names the message, so the recorder drops a replay."""


class ChaosCommand(Message):
    """Base of chaos commands: active for ``start_s <= t < end_s`` (simulated time)."""

    TYPE: ClassVar[int]
    start_s: Seconds
    end_s: Seconds

    @field_validator("end_s")
    @classmethod
    def _ordered(cls, end: float, info: Any) -> float:
        start = info.data.get("start_s")
        if start is not None and end < start:
            raise ValueError(f"end_s: expected >= start_s ({start}), got {end}")
        return end


class DropLink(ChaosCommand):
    """Drop every packet from ``src`` to ``dst`` (one direction)."""

    TYPE: ClassVar[int] = 48
    kind: Literal["drop_link"] = "drop_link"
    src: VehicleId
    dst: VehicleId


class Partition(ChaosCommand):
    """Split the fleet: packets cross between ``groups`` only within a group."""

    TYPE: ClassVar[int] = 49
    kind: Literal["partition"] = "partition"
    groups: tuple[tuple[VehicleId, ...], ...] = Field(min_length=2, max_length=16)

    @field_validator("groups")
    @classmethod
    def _disjoint(cls, groups: tuple[tuple[int, ...], ...]) -> tuple[tuple[int, ...], ...]:
        seen: set[int] = set()
        for group in groups:
            if seen & set(group):
                raise ValueError(f"groups: expected disjoint groups, got {groups}")
            seen |= set(group)
        return groups


class Blackout(ChaosCommand):
    """Vehicle ``vehicle`` neither sends nor hears anything."""

    TYPE: ClassVar[int] = 50
    kind: Literal["blackout"] = "blackout"
    vehicle: VehicleId


class OverrideLoss(ChaosCommand):
    """Replace the loss model by Bernoulli loss ``loss`` (on ``src -> dst`` if given)."""

    TYPE: ClassVar[int] = 51
    kind: Literal["override_loss"] = "override_loss"
    loss: Probability
    src: VehicleId | None = None
    dst: VehicleId | None = None


class OverrideDelay(ChaosCommand):
    """Add ``delay_s`` of extra latency (on ``src -> dst`` if given)."""

    TYPE: ClassVar[int] = 52
    kind: Literal["override_delay"] = "override_delay"
    delay_s: Annotated[float, Field(ge=0.0, le=3600.0)]
    src: VehicleId | None = None
    dst: VehicleId | None = None


class Duplicate(ChaosCommand):
    """Deliver each packet twice with probability ``probability``."""

    TYPE: ClassVar[int] = 53
    kind: Literal["duplicate"] = "duplicate"
    probability: Probability


class Reorder(ChaosCommand):
    """Delay each packet by a seeded extra ``[0, max_delay_s)``, so packets overtake
    each other (a stale one arriving after a newer one is then rejected as a replay)."""

    TYPE: ClassVar[int] = 54
    kind: Literal["reorder"] = "reorder"
    max_delay_s: Annotated[float, Field(gt=0.0, le=3600.0)]


class Corrupt(ChaosCommand):
    """Flip, truncate or extend the bytes of a packet with probability ``probability``;
    the damaged bytes still go to ``decode`` (which must reject them)."""

    TYPE: ClassVar[int] = 55
    kind: Literal["corrupt"] = "corrupt"
    probability: Probability
    mode: Literal["flip", "truncate", "extend", "any"] = "any"


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        StateBroadcast,
        VehicleFaultNotice,
        Hello,
        Tick,
        Ack,
        Shutdown,
        AcousticEnvelope,
        Telemetry,
        V0State,
        ChannelRecords,
        FleetEvent,
        DropLink,
        Partition,
        Blackout,
        OverrideLoss,
        OverrideDelay,
        Duplicate,
        Reorder,
        Corrupt,
    )
}
"""Every concrete message type by its ``TYPE`` code."""

ACOUSTIC_TYPES: frozenset[int] = frozenset({StateBroadcast.TYPE, VehicleFaultNotice.TYPE})
"""Codes of the bit-packed acoustic messages (below 32); the rest are msgpack."""
