"""One vehicle's control logic, shared by the in-process simulation and the agent process.

A vehicle knows another one only from its latest state broadcast (:class:`Broadcast`):
the measured pose at the broadcast's sample and the profile planned then. To control
at sample k it dead-reckons its leader's pose from that broadcast to k with the
leader's own planned inputs (eq. (2), holding the last row past the horizon as (8)
does), computes the displacement from its own measured pose, and steps its D-MPC with
the leader's profile aged ``k - sample`` samples. With no broadcast from its leader yet
(sample 0) it keeps its current input and says so (status ``hold``).

Seeds: every random stream of a run derives from the run seed through
:func:`seed_stream`, so the in-process loop and the processes of a fleet draw the same
numbers for the same vehicle.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.control.kinematics import relative_displacement, vehicle_step
from fleet_agents.control.mpc import DmpcController, SolveStatus, StepResult
from fleet_agents.control.params import MpcSettings

__all__ = [
    "STREAM_CHANNEL",
    "STREAM_INITIAL",
    "STREAM_REFERENCE",
    "STREAM_SENSOR",
    "STREAM_SENSOR_B",
    "Broadcast",
    "VehicleBrain",
    "channel_seed",
    "predict_pose",
    "seed_stream",
]

STREAM_INITIAL, STREAM_SENSOR, STREAM_REFERENCE, STREAM_CHANNEL, STREAM_SENSOR_B = 1, 2, 3, 4, 5


def seed_stream(seed: int, stream: int, index: int = 0) -> np.random.Generator:
    """The generator of one named random stream of a run (independent of fleet size)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(stream, index)))


def channel_seed(seed: int) -> int:
    """The channel models' 64-bit seed for a run."""
    state = np.random.SeedSequence(seed, spawn_key=(STREAM_CHANNEL,)).generate_state(1, np.uint64)
    return int(state[0])


@dataclass(frozen=True)
class Broadcast:
    """What one vehicle told the others at ``sample``: measured ``pose`` (3,) and
    ``profile`` (p, 3) (row l = its planned input at ``sample + l``)."""

    sender: int
    sample: int
    pose: FloatArray
    profile: FloatArray


def predict_pose(b: Broadcast, k: int) -> FloatArray:
    """Dead-reckon ``b.sender``'s pose from ``b.sample`` to ``k`` with its profile (3,)."""
    q = b.pose.copy()
    last = b.profile.shape[0] - 1
    for t in range(b.sample, k):
        q = vehicle_step(q, b.profile[min(t - b.sample, last)])
    return q


def path_points(b: Broadcast, k: int, steps: int, coast: bool = False) -> list[tuple[float, float]]:
    """``b.sender``'s predicted positions at ``k+1..k+steps``, dead-reckoned from
    ``b.sample`` with its profile (its last row held once it runs out): (2) on plain
    floats, in the order of :func:`vehicle_step`. A broadcast from ahead of ``k``
    (realtime: this vehicle is late) is taken as fresh, as a leader's is. ``coast``:
    it holds the input it applied at ``b.sample`` instead (a stopped computer's glider
    keeps its last input)."""
    x, y, th = (float(c) for c in b.pose)
    rows = b.profile.tolist()
    last = len(rows) - 1
    out = []
    cos, sin = math.cos, math.sin
    first = max(k, b.sample)
    for t in range(b.sample, first + steps):
        v, s, w = rows[0 if coast else min(t - b.sample, last)]
        c, sn = cos(th), sin(th)
        x, y, th = x + c * v - sn * s, y + sn * v + c * s, th + w
        if t >= first:
            out.append((x, y))
    return out


def planned_path(profile: FloatArray) -> list[tuple[float, float]]:
    """A vehicle's own positions at ``k+1..k+p`` in its frame at ``k`` if it flies the
    profile it broadcast at ``k-1`` (``profile`` (p, 3), row l the input at k-1+l),
    shifted by one sample with its last row held: the controller's starting point."""
    rows = profile.tolist()
    rows = [*rows[1:], rows[-1]]
    x = y = th = 0.0
    out = []
    for v, s, w in rows:
        c, sn = math.cos(th), math.sin(th)
        x, y, th = x + c * v - sn * s, y + sn * v + c * s, th + w
        out.append((x, y))
    return out


class VehicleBrain:
    """The controller of one vehicle with what it remembers between samples."""

    def __init__(self, vehicle: int, settings: MpcSettings, u_init: FloatArray) -> None:
        self.vehicle = vehicle
        self.settings = settings
        self.controller = DmpcController(settings)
        self.applied = np.asarray(u_init, dtype=np.float64).copy()
        self.profile = np.tile(self.applied, (settings.horizon, 1))
        self._leader: int | None = None

    def step(
        self,
        k: int,
        measured_pose: FloatArray,
        leader: Broadcast | None,
        d_bar: FloatArray,
        neighbours: Sequence[FloatArray] = (),
        ages: Sequence[int] = (),
    ) -> StepResult:
        """Decide the input of sample ``k``; remembers it and the new profile.
        ``neighbours``: other vehicles' predicted paths in this vehicle's frame, and
        ``ages`` those of the broadcasts they come from (:meth:`DmpcController.step`)."""
        t0 = time.perf_counter()
        if leader is None:
            profile = np.vstack([self.profile[1:], self.profile[-1:]])
            res = StepResult(
                u=profile[0].copy(),
                profile=profile,
                cost=0.0,
                status=SolveStatus.HOLD,
                iterations=0,
                solve_time_s=time.perf_counter() - t0,
                predicted=np.tile(np.asarray(d_bar, dtype=np.float64), (profile.shape[0] + 1, 1)),
            )
        else:
            if leader.sender != self._leader:  # a new leader: the (9)-(10) memory is void
                self.controller.reset()
                self._leader = leader.sender
            q_leader = predict_pose(leader, k)
            d = relative_displacement(q_leader, measured_pose)
            # a broadcast from ahead of this vehicle's clock (realtime: it is late) is
            # taken as fresh: age 0, no dead reckoning backwards
            age = max(0, k - leader.sample)
            res = self.controller.step(
                d, self.applied, self.profile, leader.profile, age, d_bar, neighbours, ages
            )
        self.applied = res.u
        self.profile = res.profile
        return res

    def displacement_to(self, leader: Broadcast, k: int, measured_pose: FloatArray) -> FloatArray:
        """The displacement this vehicle sees to ``leader`` at ``k`` (for records)."""
        return relative_displacement(predict_pose(leader, k), measured_pose)
