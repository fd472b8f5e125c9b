"""Run configurations: YAML files validated by strict pydantic models.

A config is data; :func:`load_config` reads a YAML file, applies ``--set key.path=value``
overrides and validates everything. Any unknown or misspelled key, wrong type or
impossible value is a :class:`ConfigError` naming the file and the key path, and
nothing starts. The resolved config (every default filled in) is what a run records.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    model_validator,
)

from channel_models import (
    BernoulliLoss,
    CdmaModel,
    ChannelParams,
    GilbertElliott,
    LinkBudget,
    PerfectLink,
)
from fleet_agents.control.brain import STREAM_REFERENCE, seed_stream
from fleet_agents.control.params import InputLimits, MpcSettings, MpcWeights
from fleet_agents.errors import ArgumentError, ConfigError
from fleet_agents.formation.hierarchy import ShapeSet
from fleet_agents.formation.shapes import Shape, wedge
from fleet_agents.mission.paths import lawnmower_path, random_path, straight_path, waypoint_path
from fleet_agents.wire.codec import state_broadcast_bytes
from fleet_agents.wire.messages import (
    INPUT_BOUND,
    Blackout,
    Corrupt,
    DropLink,
    Duplicate,
    OverrideDelay,
    OverrideLoss,
    Partition,
    Reorder,
)

__all__ = [
    "ChannelSection",
    "ControllerSection",
    "FleetSection",
    "RunConfig",
    "RunSection",
    "apply_overrides",
    "config_hash",
    "dump_config",
    "load_config",
]

Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
# YAML has lists, not tuples: fixed-length lists keep the types strict
Triple = Annotated[list[float], Field(min_length=3, max_length=3)]
NonNegativeTriple = Annotated[list[NonNegative], Field(min_length=3, max_length=3)]
Point = Annotated[list[float], Field(min_length=2, max_length=2)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class RunSection(_Section):
    """How long, how clocked, how seeded."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,57}$")] = "run"
    """1-57 of [A-Za-z0-9_-]: the run id adds ``-`` and 6 hex digits (64 at most)."""
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0
    samples: Annotated[int, Field(ge=1, le=1_000_000)] = 150
    engine: Literal["process", "inprocess"] = "process"
    """process: every glider its own OS process over Zenoh; inprocess: the same nodes,
    modems, codec and channel in one process, in virtual time (lockstep only)."""
    clock: Literal["lockstep", "realtime"] = "lockstep"
    agent_start: Literal["fork", "exec"] = "fork"
    """process engine, local agents: fork from a warm server that has imported every
    module an agent runs (the pages stay shared), or exec a new interpreter each
    (``python -m fleet_agents agent``, as on another host)."""
    sample_period_s: Annotated[float, Field(gt=0.0, le=3600.0)] = 1.0
    time_scale: Annotated[float, Field(gt=0.0, le=1000.0)] = 1.0
    """realtime: simulated seconds per wall-clock second."""
    tick_timeout_s: Annotated[float, Field(gt=0.0, le=600.0)] = 10.0
    """lockstep: how long to wait for every live agent's ack (or a message) per sample."""
    startup_timeout_s: Annotated[float, Field(gt=0.0, le=3600.0)] = 120.0
    transient_samples: Annotated[int, Field(ge=0)] = 30
    """Samples excluded from the "after transient" formation figures of the summary."""
    reform_error_m: Positive = 0.5
    """After a substitution the formation counts as re-formed when every survivor's
    formation error is below this (m)."""

    @model_validator(mode="after")
    def _inprocess_is_virtual_time(self) -> RunSection:
        if self.engine == "inprocess" and self.clock != "lockstep":
            raise ValueError(
                f"clock: the inprocess engine runs in virtual time, expected lockstep, "
                f"got {self.clock}"
            )
        return self


class WedgeShape(_Section):
    kind: Literal["wedge"] = "wedge"
    along: NonNegative = 2.0
    across: NonNegative = 2.0
    lead: NonNegative | None = None


class ShapeSpec(_Section):
    """An explicit slot tree for one fleet size: ``parents[s-1]`` is the parent slot of
    slot s (0 = V0, slot 1 only; others a smaller slot), ``offsets[s-1]`` its d̄."""

    parents: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)]
    offsets: list[Triple]

    @model_validator(mode="after")
    def _tree(self) -> ShapeSpec:
        if len(self.offsets) != len(self.parents):
            raise ValueError(
                f"offsets: expected {len(self.parents)} rows (one per slot), "
                f"got {len(self.offsets)}"
            )
        try:
            self.shape()
        except ArgumentError as exc:
            raise ValueError(str(exc)) from None
        return self

    def shape(self) -> Shape:
        return Shape(tuple(self.parents), np.array(self.offsets, dtype=np.float64))


class FleetSection(_Section):
    vehicles: Annotated[int, Field(ge=1, le=250)] = 5
    shape: WedgeShape = WedgeShape()
    shapes: dict[int, ShapeSpec] = Field(default_factory=dict)
    """The set S: an explicit shape for any fleet size n (the key); sizes not listed use
    the wedge of ``shape``."""
    v0_start: Triple = [0.0, 0.0, 0.0]
    initial_error_std: NonNegativeTriple = [0.5, 0.5, 0.05]

    def shape_for(self, n: int | None = None) -> Shape:
        """The shape for ``n`` vehicles (default: the whole fleet)."""
        size = n or self.vehicles
        if size in self.shapes:
            return self.shapes[size].shape()
        s = self.shape
        return wedge(size, along=s.along, across=s.across, lead=s.lead)


class SensorsSection(_Section):
    noise_std: NonNegativeTriple = [0.05, 0.05, 0.01]
    """Gaussian pose measurement noise: x, y (m), θ (rad)."""


# The controller's defaults live in fleet_agents.control.params; the config takes them from there.
_LIMITS, _WEIGHTS, _SETTINGS = InputLimits(), MpcWeights(), MpcSettings()


class LimitsModel(_Section):
    v_min: float = _LIMITS.v_min
    v_max: float = _LIMITS.v_max
    s_min: float = _LIMITS.s_min
    s_max: float = _LIMITS.s_max
    w_max: NonNegative = _LIMITS.w_max
    dv_max: NonNegative = _LIMITS.dv_max
    ds_max: NonNegative = _LIMITS.ds_max
    dw_max: NonNegative = _LIMITS.dw_max

    @model_validator(mode="after")
    def _ordered(self) -> LimitsModel:
        for lo, hi in (("v_min", "v_max"), ("s_min", "s_max")):
            if getattr(self, lo) > getattr(self, hi):
                raise ValueError(
                    f"{lo} must be <= {hi}, got {getattr(self, lo)} > {getattr(self, hi)}"
                )
        for name in ("v_min", "v_max", "s_min", "s_max", "w_max"):
            if abs(getattr(self, name)) > INPUT_BOUND:  # what a broadcast profile carries
                raise ValueError(
                    f"{name}: expected a value in [-{INPUT_BOUND}, {INPUT_BOUND}] (the range of "
                    f"an input in a state broadcast), got {getattr(self, name)}"
                )
        return self


class WeightsModel(_Section):
    rho_x: NonNegative = _WEIGHTS.rho_x
    rho_y: NonNegative = _WEIGHTS.rho_y
    rho_theta: NonNegative = _WEIGHTS.rho_theta
    mu: NonNegative = _WEIGHTS.mu
    sigma: NonNegative = _WEIGHTS.sigma
    eta: NonNegative = _WEIGHTS.eta


class ControllerSection(_Section):
    horizon: Annotated[int, Field(ge=1, le=15)] = _SETTINGS.horizon
    max_iterations: Annotated[int, Field(ge=1, le=1000)] = _SETTINGS.max_iterations
    cost_rtol: NonNegative = _SETTINGS.cost_rtol
    step_tol: NonNegative = _SETTINGS.step_tol
    osqp_eps: Annotated[float, Field(ge=1e-12, le=0.1)] = _SETTINGS.osqp_eps
    terminal_constraint: bool = _SETTINGS.terminal_constraint
    homing_heading_rad: Annotated[float, Field(gt=0)] = _SETTINGS.homing_heading_rad
    """Heading error (rad) beyond which x and y are weighed alike (a huge value: never)."""
    homing_distance_m: Annotated[float, Field(gt=0)] = _SETTINGS.homing_distance_m
    """Position error (m) beyond which x and y are weighed alike (a huge value: never)."""
    homing_heading_weight: NonNegative = _SETTINGS.homing_heading_weight
    """While homing with x >= x_bar, the share of rho_theta the heading error keeps (1: all
    of it)."""
    homing_terminal_weight: Annotated[float, Field(ge=1)] = _SETTINGS.homing_terminal_weight
    """While homing with no neighbour near and x >= x_bar, how many times the position
    error at the horizon's end weighs."""
    min_separation_m: NonNegative = _SETTINGS.min_separation_m
    """Separation kept from every neighbour in the plane (m); 0: no collision avoidance."""
    safety_radius_m: NonNegative = _SETTINGS.safety_radius_m
    """Neighbours whose predicted path comes this close get separation constraints (m)."""
    separation_margin_m: NonNegative = _SETTINGS.separation_margin_m
    """Kept over min_separation_m between predicted paths, for the neighbours'
    replanning between broadcasts (m)."""
    homing_margin_m: NonNegative = _SETTINGS.homing_margin_m
    """Kept on top of that, and screened farther by, while homing: a vehicle far from
    its slot replans too much between broadcasts for the others to predict it (m)."""
    consistency_m: NonNegative | None = _SETTINGS.consistency_m
    """With neighbours near (not homing), how far a new plan may leave, per coordinate
    and to linearization, the path this vehicle broadcast the sample before (which they
    plan against), flown from its measured pose now (m); null: no such rule."""
    consistency_samples: Annotated[int, Field(ge=1, le=100)] = _SETTINGS.consistency_samples
    """Over how many samples ahead (k+1 ..) that rule holds (at most the horizon)."""
    max_neighbours: Annotated[int, Field(ge=1, le=32)] = _SETTINGS.max_neighbours
    """At most this many (the nearest) get constraints at one sample."""
    limits: LimitsModel = LimitsModel()
    weights: WeightsModel = WeightsModel()

    @model_validator(mode="after")
    def _radius(self) -> ControllerSection:
        kept = self.min_separation_m + self.separation_margin_m
        if self.min_separation_m > 0 and self.safety_radius_m <= kept:
            raise ValueError(
                f"safety_radius_m must be > min_separation_m + separation_margin_m "
                f"({kept}), got {self.safety_radius_m}"
            )
        return self

    def settings(self) -> MpcSettings:
        return MpcSettings(
            horizon=self.horizon,
            max_iterations=self.max_iterations,
            cost_rtol=self.cost_rtol,
            step_tol=self.step_tol,
            osqp_eps=self.osqp_eps,
            terminal_constraint=self.terminal_constraint,
            homing_heading_rad=self.homing_heading_rad,
            homing_distance_m=self.homing_distance_m,
            homing_heading_weight=self.homing_heading_weight,
            homing_terminal_weight=self.homing_terminal_weight,
            min_separation_m=self.min_separation_m,
            safety_radius_m=self.safety_radius_m,
            separation_margin_m=self.separation_margin_m,
            homing_margin_m=self.homing_margin_m,
            consistency_m=self.consistency_m,
            consistency_samples=self.consistency_samples,
            max_neighbours=self.max_neighbours,
            limits=InputLimits(**self.limits.model_dump()),
            weights=MpcWeights(**self.weights.model_dump()),
        )


class RandomReference(_Section):
    """The paper's randomly moving V0 (seeded by the run seed)."""

    kind: Literal["random"] = "random"
    speed_min: NonNegative = 0.3
    speed_max: NonNegative = 0.35
    turn_max: NonNegative = 0.03
    turn_rate_max: NonNegative = 0.01
    speed_rate_max: NonNegative = 0.01

    def inputs(self, samples: int, seed: int, start: Triple) -> np.ndarray:
        rng = seed_stream(seed, STREAM_REFERENCE)
        return random_path(
            samples,
            rng,
            self.speed_min,
            self.speed_max,
            self.turn_max,
            self.turn_rate_max,
            self.speed_rate_max,
        )


class StraightReference(_Section):
    kind: Literal["straight"] = "straight"
    speed: NonNegative = 0.3

    def inputs(self, samples: int, seed: int, start: Triple) -> np.ndarray:
        return straight_path(samples, self.speed)


class LawnmowerReference(_Section):
    kind: Literal["lawnmower"] = "lawnmower"
    speed: Positive = 0.3
    leg_length: NonNegative = 40.0
    spacing: Positive = 30.0
    turn_rate_max: Positive = 0.005

    def inputs(self, samples: int, seed: int, start: Triple) -> np.ndarray:
        return lawnmower_path(
            samples, self.speed, self.leg_length, self.spacing, self.turn_rate_max
        )


class WaypointReference(_Section):
    kind: Literal["waypoints"] = "waypoints"
    waypoints: Annotated[list[Point], Field(min_length=1, max_length=1000)]
    speed: NonNegative = 0.3
    turn_max: NonNegative = 0.03
    turn_rate_max: NonNegative = 0.01
    gain: NonNegative = 0.2
    radius: NonNegative = 2.0

    def inputs(self, samples: int, seed: int, start: Triple) -> np.ndarray:
        return waypoint_path(
            samples,
            self.waypoints,
            np.asarray(start),
            self.speed,
            self.turn_max,
            self.turn_rate_max,
            self.gain,
            self.radius,
        )


Reference = Annotated[
    RandomReference | StraightReference | LawnmowerReference | WaypointReference,
    Field(discriminator="kind"),
]


class NoLoss(_Section):
    kind: Literal["none"] = "none"


class BernoulliLossModel(_Section):
    kind: Literal["bernoulli"] = "bernoulli"
    rate: Annotated[float, Field(ge=0.0, le=1.0)]


class GilbertElliottModel(_Section):
    kind: Literal["gilbert_elliott"] = "gilbert_elliott"
    loss_rate: Annotated[float, Field(ge=0.0, lt=1.0)]
    mean_burst: Annotated[float, Field(ge=1.0)]


Loss = Annotated[NoLoss | BernoulliLossModel | GilbertElliottModel, Field(discriminator="kind")]


class LinkBudgetModel(_Section):
    source_level_db: float = 185.0
    frequency_khz: Positive = 10.0
    bandwidth_hz: Positive = 4000.0
    spreading_k: Annotated[float, Field(ge=1.0, le=2.0)] = 1.5
    shipping: Annotated[float, Field(ge=0.0, le=1.0)] = 0.5
    wind_mps: NonNegative = 5.0


class CdmaSection(_Section):
    processing_gain: Annotated[float, Field(ge=1.0)] = 31.0


class ChannelSection(_Section):
    """The acoustic medium. Default bit rate: 667 bit/s, the top rate of the DSSS field
    trial in docs/CHANNEL.md (a 32-byte frame then takes 0.38 s)."""

    bitrate_bps: Positive = 667.0
    sound_speed: Positive = 1500.0
    max_range_m: Positive | None = 2000.0
    loss: Loss = NoLoss()
    link_budget: LinkBudgetModel | None = None
    cdma: CdmaSection | None = None
    max_message_bytes: Annotated[int, Field(ge=8, le=64)] = 64
    """The modem's frame budget (bytes); the codec decodes no acoustic frame over 64."""
    queue_size: Annotated[int, Field(ge=1, le=64)] = 4
    cells: bool = True
    """Spatial cells (docs/PROTOCOL.md): with a ``max_range_m``, a modem hears only the
    packets sent from near enough to reach it, so an agent's cost grows with its
    neighbours, not with the fleet; ``false``: every modem hears every packet (a packet
    from beyond the range is recorded ``out_of_range``)."""

    @model_validator(mode="after")
    def _cdma_needs_budget(self) -> ChannelSection:
        if self.cdma is not None and self.link_budget is None:
            raise ValueError("cdma needs link_budget (interference is computed from levels)")
        return self

    def params(self) -> ChannelParams:
        loss: PerfectLink | BernoulliLoss | GilbertElliott = PerfectLink()
        if isinstance(self.loss, BernoulliLossModel):
            loss = BernoulliLoss(self.loss.rate)
        elif isinstance(self.loss, GilbertElliottModel):
            loss = GilbertElliott(self.loss.loss_rate, self.loss.mean_burst)
        return ChannelParams(
            bitrate_bps=self.bitrate_bps,
            sound_speed=self.sound_speed,
            max_range_m=self.max_range_m,
            loss=loss,
            link_budget=LinkBudget(**self.link_budget.model_dump()) if self.link_budget else None,
            cdma=CdmaModel(self.cdma.processing_gain) if self.cdma else None,
        )


def _tuples(value: Any) -> Any:
    """YAML lists to tuples, for the chaos commands (strict message models)."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


Chaos = Annotated[
    DropLink | Partition | Blackout | OverrideLoss | OverrideDelay | Duplicate | Reorder | Corrupt,
    Field(discriminator="kind"),
    BeforeValidator(_tuples),
]


class FaultSpec(_Section):
    """A fault of one simulated vehicle from sample ``at_sample`` on.

    Hardware faults (the plant's): ``kind`` "actuator" (``channel`` v, s or w, ``mode``
    "stuck" at ``value`` or "bias" by it, the default), "compass" (primary compass
    biased by ``value`` rad) or "modem" for ``duration`` samples (none = for good),
    ``mode`` "dead" (the default: it neither sends nor hears), "mute" (it hears, nobody
    hears it) or "deaf" (it is heard, it hears nobody). ``recoverable``: the vehicle's
    redundant actuator or compass takes over after reconfiguration; otherwise it
    escapes.

    Process faults (the engine's): "kill" (the vehicle's computer dies before sample
    ``at_sample``: SIGKILL of its process, or the node removed in process), "stop" (it
    is frozen for ``duration`` samples from ``at_sample``: SIGSTOP then SIGCONT, or the
    node not stepped; the glider keeps its last input meanwhile).
    """

    vehicle: Annotated[int, Field(ge=1, le=250)]
    at_sample: Annotated[int, Field(ge=0)]
    kind: Literal["actuator", "compass", "modem", "kill", "stop"]
    channel: Literal["v", "s", "w"] = "w"
    mode: Literal["stuck", "bias", "dead", "mute", "deaf"] = "bias"
    value: float = 0.0
    recoverable: bool = False
    duration: Annotated[int, Field(ge=1)] | None = None

    @model_validator(mode="before")
    @classmethod
    def _mode_of_the_kind(cls, data: Any) -> Any:
        if isinstance(data, dict) and "mode" not in data and data.get("kind") == "modem":
            return {**data, "mode": "dead"}
        return data

    @model_validator(mode="after")
    def _stop_has_a_duration(self) -> FaultSpec:
        if self.kind == "stop" and self.duration is None:
            raise ValueError("duration: a stop fault needs the number of samples it lasts")
        modes = _FAULT_MODES.get(self.kind)
        if modes is not None and self.mode not in modes:
            raise ValueError(
                f"mode: a fault of kind {self.kind} is one of {', '.join(modes)}; got {self.mode!r}"
            )
        return self


_FAULT_MODES = {"actuator": ("stuck", "bias"), "modem": ("dead", "mute", "deaf")}
"""The ``mode`` each fault kind takes (the other kinds ignore it)."""


class FdiSection(_Section):
    window: Annotated[int, Field(ge=1, le=50)] = 4
    threshold: Positive = 5.0
    reconfigure_after: Annotated[int, Field(ge=0, le=100)] = 2
    escape_after: Annotated[int, Field(ge=0, le=100)] = 5


class MembershipSection(_Section):
    suspect_after: Annotated[int, Field(ge=1, le=100)] = 2
    """Samples of silence after which a vehicle is suspected (p samples: faulty)."""


class RunConfig(_Section):
    """A whole run. Every section has defaults; a file names only what it changes."""

    run: RunSection = RunSection()
    fleet: FleetSection = FleetSection()
    sensors: SensorsSection = SensorsSection()
    controller: ControllerSection = ControllerSection()
    reference: Reference = RandomReference()
    channel: ChannelSection = ChannelSection()
    chaos: list[Chaos] = Field(default_factory=list)
    faults: list[FaultSpec] = Field(default_factory=list)
    fdi: FdiSection = FdiSection()
    membership: MembershipSection = MembershipSection()

    @model_validator(mode="after")
    def _frame_budget_fits_a_broadcast(self) -> RunConfig:
        need = state_broadcast_bytes(self.controller.horizon)
        if self.channel.max_message_bytes < need:
            raise ValueError(
                f"channel.max_message_bytes: a state broadcast with horizon "
                f"{self.controller.horizon} takes {need} bytes, got "
                f"{self.channel.max_message_bytes}"
            )
        return self

    @model_validator(mode="after")
    def _faulty_vehicles_exist(self) -> RunConfig:
        for n, spec in self.fleet.shapes.items():
            if not 1 <= n <= self.fleet.vehicles or len(spec.parents) != n:
                raise ValueError(
                    f"fleet.shapes.{n}: expected a shape of {n} slots for a fleet "
                    f"size in 1..{self.fleet.vehicles}, got {len(spec.parents)} slots"
                )
        for i, f in enumerate(self.faults):
            if f.vehicle > self.fleet.vehicles:
                raise ValueError(
                    f"faults.{i}.vehicle: expected 1..{self.fleet.vehicles}, got {f.vehicle}"
                )
        return self

    def shape_set(self) -> ShapeSet:
        """The set S of shapes, one per fleet size (wedges with the fleet's spacing)."""
        s = self.fleet.shape
        return ShapeSet(
            self.fleet.vehicles,
            {n: spec.shape() for n, spec in self.fleet.shapes.items()},
            along=s.along,
            across=s.across,
            lead=s.lead,
        )

    def reference_inputs(self) -> np.ndarray:
        """V0's inputs for every sample plus a horizon of look-ahead (K + p, 3)."""
        samples = self.run.samples + self.controller.horizon
        return self.reference.inputs(samples, self.run.seed, self.fleet.v0_start)

    def broadcast_airtime(self) -> tuple[int, float]:
        """``(bytes, seconds)`` on the air of a state broadcast with two view entries (a
        fault's claim and a vouch, as after any fault): what the modem's pace is judged
        by (:meth:`broadcast_pace`)."""
        frame = state_broadcast_bytes(self.controller.horizon, view_entries=2)
        return frame, 8 * frame / self.channel.bitrate_bps

    def broadcast_pace(self) -> int:
        """Samples per state broadcast the modem can send: 1 where a broadcast (with two
        view entries) fits in the sample period, else how many periods it spans. A
        modem sends one frame at a time, and the newest broadcast replaces a queued
        stale one, so a vehicle is heard once every this many samples at best; the
        membership counts its silences in these (:class:`Membership`)."""
        _, air_s = self.broadcast_airtime()
        return max(1, math.ceil(air_s / self.run.sample_period_s - 1e-9))

    def warnings(self) -> list[str]:
        """What this valid config asks for that the run cannot do: faults and chaos
        commands that can never act within the run, summary figures that come out empty.
        One line each, naming the key path and the reason (``fleet run`` and ``fleet
        validate`` print them; nothing is changed)."""
        samples = self.run.samples
        out = [
            f"faults.{i}.at_sample: {f.at_sample} >= run.samples {samples}: it can never fire"
            for i, f in enumerate(self.faults)
            if f.at_sample >= samples
        ]
        end_s = samples * self.run.sample_period_s
        for i, command in enumerate(self.chaos):
            if command.start_s >= end_s:
                out.append(
                    f"chaos.{i}.start_s: {command.start_s:g} s >= the run's end at {end_s:g} s "
                    f"(run.samples x run.sample_period_s): it can never act"
                )
            elif command.end_s == command.start_s:
                out.append(
                    f"chaos.{i}: end_s = start_s = {command.start_s:g} s, an empty window: "
                    "it can never act"
                )
        frame, air_s = self.broadcast_airtime()
        period = self.run.sample_period_s
        pace = self.broadcast_pace()
        if pace > 1:
            out.append(
                f"channel.bitrate_bps: {self.channel.bitrate_bps:g} bps puts a state broadcast "
                f"with two view entries ({frame} B) {air_s:.2g} s on the air, more than "
                f"run.sample_period_s {period:g} s: a vehicle can broadcast only every "
                f"{pace} samples, so every silence is judged in broadcasts of {pace} samples "
                f"and a dead vehicle is found {pace}x later (a broadcast per sample needs at "
                f"least {8 * frame / period:.0f} bps, or a sample period of at least "
                f"{air_s:.2g} s)"
            )
        transient = self.run.transient_samples
        if transient >= samples:
            out.append(
                f"run.transient_samples: {transient} >= run.samples {samples}: every sample is "
                "in the transient, so formation_rms_error and "
                "formation_max_error_after_transient come out empty"
            )
        return out


# -- loading ---------------------------------------------------------------------------


def _parse_value(text: str) -> Any:
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def apply_overrides(
    data: dict[str, Any], overrides: list[str], source: str = "--set"
) -> dict[str, Any]:
    """Apply ``key.path=value`` overrides (values parsed as YAML) to a config mapping."""
    out = json.loads(json.dumps(data))  # deep copy of plain data
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"{source} {item!r}: expected key.path=value")
        path, raw = item.split("=", 1)
        keys = [k for k in path.strip().split(".") if k]
        if not keys:
            raise ConfigError(f"{source} {item!r}: empty key path")
        node: Any = out
        for i, key in enumerate(keys[:-1]):
            if isinstance(node, list):
                if not key.isdigit() or int(key) >= len(node):
                    raise ConfigError(
                        f"{source} {item!r}: {'.'.join(keys[: i + 1])} is not an index"
                    )
                node = node[int(key)]
                continue
            if not isinstance(node, dict):
                raise ConfigError(f"{source} {item!r}: {'.'.join(keys[:i])} is not a mapping")
            node = node.setdefault(key, {})
        last = keys[-1]
        value = _parse_value(raw)
        if isinstance(node, list) and last.isdigit() and int(last) < len(node):
            node[int(last)] = value
        elif isinstance(node, dict):
            node[last] = value
        else:
            raise ConfigError(f"{source} {item!r}: cannot set {path}")
    result: dict[str, Any] = out
    return result


def _known_keys(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    """Field names at ``loc`` inside ``model`` (best effort, for suggestions)."""
    current: Any = model
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        fields = getattr(current, "model_fields", {})
        if part not in fields:
            return []
        ann = fields[part].annotation
        current = next(
            (a for a in getattr(ann, "__args__", (ann,)) if hasattr(a, "model_fields")), ann
        )
    return list(getattr(current, "model_fields", {}))


def _describe(exc: ValidationError, source: str) -> str:
    return _describe_errors(exc, source, RunConfig)


def _describe_errors(exc: ValidationError, source: str, model: type[BaseModel]) -> str:
    """One line per problem, naming the key path; unknown keys get a suggestion."""
    lines = [f"{source}: invalid configuration ({exc.error_count()} problem(s))"]
    for err in exc.errors():
        loc = tuple(err["loc"])
        where = ".".join(str(p) for p in loc) or "(top level)"
        if err["type"] == "extra_forbidden":
            known = _known_keys(model, loc)
            close = difflib.get_close_matches(str(loc[-1]), known, n=1)
            hint = (
                f" (did you mean '{close[0]}'?)"
                if close
                else (f" (known keys: {', '.join(known)})" if known else "")
            )
            lines.append(f"  - {where}: unknown key{hint}")
        else:
            got = err.get("input")
            got_text = "" if isinstance(got, dict) else f" (got {got!r})"
            lines.append(f"  - {where}: {err['msg']}{got_text}")
    return "\n".join(lines)


def parse_config(data: Any, source: str = "config") -> RunConfig:
    """Validate a config mapping; :class:`ConfigError` names ``source`` and the keys."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{source}: expected a mapping at the top level, got {type(data).__name__}"
        )
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_describe(exc, source)) from None


def _yaml_problem(exc: Exception) -> str:
    """PyYAML's error on one line: the problem and where (``mapping values are not
    allowed here, line 1, column 5``), not the quoted source it adds."""
    problem = getattr(exc, "problem", None)
    mark = getattr(exc, "problem_mark", None)
    if not problem:
        return " ".join(str(exc).split())
    where = "" if mark is None else f", line {mark.line + 1}, column {mark.column + 1}"
    return f"{problem}{where}"


def load_config(path: str | Path, overrides: list[str] | None = None) -> RunConfig:
    """Read, override and validate a config file: YAML, or JSON if its name ends in
    ``.json`` (what the orchestrator hands its agents: no YAML library in a hundred
    processes)."""
    file = Path(path)
    if file.is_dir():
        raise ConfigError(f"{file}: expected a config file, got a directory")
    if not file.is_file():
        raise ConfigError(f"{file}: config file not found")
    try:
        text = file.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{file}: not a text file: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{file}: cannot read the config file: {exc.strerror}") from None
    if file.suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"{file}: not valid JSON: {exc}") from None
    else:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{file}: not valid YAML: {_yaml_problem(exc)}") from None
    if data is None:  # YAML: nothing but blanks and comments; JSON: null
        raise ConfigError(
            f"{file}: expected a mapping with keys among {', '.join(RunConfig.model_fields)}, "
            "got an empty file"
        )
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: expected a mapping at the top level, got {type(data).__name__}")
    if overrides:
        data = apply_overrides(data, overrides)
    return parse_config(data, str(file) + (" (with --set overrides)" if overrides else ""))


def dump_config(config: RunConfig) -> str:
    """The resolved config as YAML (every default filled in; loads back to the same)."""
    import yaml

    text: str = yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
    return text


def config_hash(config: RunConfig) -> str:
    """A stable hash of the resolved config (16 hex digits)."""
    canonical = json.dumps(config.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]
