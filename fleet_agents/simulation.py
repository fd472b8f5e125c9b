"""Simulated gliders and an in-process closed loop of a whole formation (no Zenoh).

:class:`SimulatedGlider` is the one vehicle model of the framework: true pose, kinematics
(2) and a seeded Gaussian pose sensor. :func:`simulate_formation` runs N of them with one
:class:`DmpcController` each behind a virtual leader, synchronously, with the paper's
communication assumption (each agent uses its leader's profile of the previous sample,
τ = 1). The multiprocess runtime uses the same glider class; this loop is its reference.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from channel_models.checks import FloatArray, as_array, int_in
from fleet_agents.control.brain import (
    STREAM_INITIAL,
    STREAM_SENSOR,
    Broadcast,
    VehicleBrain,
    seed_stream,
)
from fleet_agents.control.instance import MpcInstance
from fleet_agents.control.kinematics import relative_displacement, vehicle_step, wrap_angle
from fleet_agents.control.mpc import StepResult
from fleet_agents.control.params import MpcSettings
from fleet_agents.errors import ArgumentError
from fleet_agents.formation.shapes import Shape, place_formation
from fleet_agents.mission.leader import v0_profile

__all__ = [
    "FormationRun",
    "LinkFilter",
    "SimulatedGlider",
    "StepObserver",
    "initial_input",
    "initial_poses",
    "simulate_formation",
    "v0_profile",
]

StepObserver = Callable[[int, int, MpcInstance, StepResult], None]
"""Called as ``observer(k, slot, instance, result)`` after every control step."""

LinkFilter = Callable[[int, FloatArray, FloatArray], tuple[FloatArray, FloatArray]]
"""``link(leader_slot, measured_pose, profile) -> (pose, profile)`` as the follower
receives them (e.g. through the wire codec's quantization)."""


class SimulatedGlider:
    """One glider: true pose (3,), kinematics (2), Gaussian pose measurements.

    ``noise_std`` (3,) is the standard deviation of the x, y (m) and θ (rad) errors.
    """

    def __init__(self, pose: FloatArray, noise_std: FloatArray, rng: np.random.Generator) -> None:
        self.pose = as_array("pose", pose, (3,)).copy()
        self.noise_std = as_array("noise_std", noise_std, (3,))
        if (self.noise_std < 0).any():
            raise ValueError(f"noise_std: expected values >= 0, got {self.noise_std.tolist()}")
        self._rng = rng

    def measure(self) -> FloatArray:
        """A noisy measurement of the pose (3,); θ wrapped to (-π, π]."""
        out = self.pose + self._rng.normal(size=3) * self.noise_std
        out[2] = wrap_angle(float(out[2]))
        return out

    def apply(self, u: FloatArray) -> None:
        """Move by one sample with input ``u`` (3,)."""
        self.pose = vehicle_step(self.pose, u)


@dataclass(frozen=True)
class FormationRun:
    """Everything a closed-loop run produced; K samples, N vehicles (slot order).

    ``true_poses`` (K+1, N, 3) and ``v0_poses`` (K+1, 3) include the initial pose;
    ``measured_poses``, ``inputs``, ``errors`` are (K, N, 3); ``errors`` is the true
    displacement minus ``d̄`` (θ wrapped); ``costs``, ``iterations``, ``solve_times_s``
    are (K, N); ``statuses`` (K, N) holds :class:`SolveStatus` values as strings.
    """

    shape: Shape
    true_poses: FloatArray
    v0_poses: FloatArray
    measured_poses: FloatArray
    inputs: FloatArray
    errors: FloatArray
    costs: FloatArray
    iterations: FloatArray
    solve_times_s: FloatArray
    statuses: np.ndarray
    initial_input: FloatArray

    def position_error(self) -> FloatArray:
        """Planar formation error ``|d_xy - d̄_xy|`` (K, N), m."""
        out: FloatArray = np.linalg.norm(self.errors[..., :2], axis=-1)
        return out

    def constraint_violation(self, settings: MpcSettings) -> float:
        """Largest violation of (1a)-(1b) by any applied input sequence (0.0 if none)."""
        worst = 0.0
        for i in range(self.inputs.shape[1]):
            worst = max(worst, settings.limits.violation(self.inputs[:, i], self.initial_input))
        return worst


_PLACEMENT_DRAWS = 1000


def initial_poses(
    shape: Shape,
    v0_start: FloatArray,
    seed: int,
    initial_error_std: FloatArray,
    min_separation: float = 0.0,
) -> FloatArray:
    """Initial true poses (n, 3): vehicle i in slot i, at its desired place behind V0 at
    ``v0_start`` plus a seeded Gaussian error (std ``initial_error_std``, (3,)). A draw
    that puts two vehicles closer than ``min_separation`` is drawn again, from the same
    stream (a fleet does not start in a collision; the first good draw is kept, so a
    seed whose first draw is good places the fleet as before)."""
    poses = place_formation(shape, v0_start)
    rng = seed_stream(seed, STREAM_INITIAL)
    std = np.asarray(initial_error_std)
    for _ in range(_PLACEMENT_DRAWS):
        out: FloatArray = poses + rng.normal(size=poses.shape) * std
        if min_separation <= 0.0 or len(out) < 2:
            return out
        gaps = np.linalg.norm(out[:, None, :2] - out[None, :, :2], axis=-1)
        gaps[np.diag_indices(len(out))] = np.inf
        if gaps.min() >= min_separation:
            return out
    raise ArgumentError(
        f"initial_error_std: expected errors that let {len(poses)} vehicles start at least "
        f"{min_separation} m apart, got {std.tolist()} ({_PLACEMENT_DRAWS} draws failed)"
    )


def initial_input(reference: FloatArray, settings: MpcSettings) -> FloatArray:
    """Every vehicle's input before sample 0: V0's first speed, straight, inside (1a)."""
    lim = settings.limits
    out: FloatArray = np.clip(np.array([reference[0, 0], 0.0, 0.0]), lim.lower, lim.upper)
    return out


def simulate_formation(
    shape: Shape,
    reference: FloatArray,
    *,
    settings: MpcSettings | None = None,
    seed: int = 0,
    noise_std: tuple[float, float, float] = (0.05, 0.05, 0.01),
    initial_error_std: tuple[float, float, float] = (0.5, 0.5, 0.05),
    v0_start: FloatArray | None = None,
    observer: StepObserver | None = None,
    link: LinkFilter | None = None,
    samples: int | None = None,
) -> FormationRun:
    """Run the formation ``shape`` behind V0 driven by ``reference`` (K, 3) inputs.

    Each sample every vehicle measures its pose, knows its leader only from the
    leader's broadcast of the previous sample (see :mod:`fleet_agents.control.brain`), steps,
    and broadcasts its measured pose and new profile; V0 broadcasts its exact pose and
    reference. Vehicle i starts in slot i (:func:`initial_poses`) with
    :func:`initial_input`. All randomness comes from ``seed`` (:func:`seed_stream`).
    ``observer``, if given, sees every controller step (its arguments and result);
    ``link``, if given, transforms every vehicle broadcast (pose, profile) on its way
    to the others (e.g. through the wire codec's quantization). ``samples`` (default:
    every row of ``reference``) may be shorter than the reference, whose later rows are
    then V0's look-ahead.
    """
    cfg = settings or MpcSettings()
    ref = as_array("reference", reference, (len(reference), 3))
    samples = int_in("samples", len(ref) if samples is None else samples, low=1, high=len(ref))
    n, p = shape.size, cfg.horizon
    q0 = np.zeros(3) if v0_start is None else as_array("v0_start", v0_start, (3,))
    poses = initial_poses(shape, q0, seed, np.asarray(initial_error_std), cfg.min_separation_m)
    noise = np.asarray(noise_std, dtype=np.float64)
    gliders = [
        SimulatedGlider(poses[i], noise, seed_stream(seed, STREAM_SENSOR, i + 1)) for i in range(n)
    ]
    u_init = initial_input(ref, cfg)
    brains = [VehicleBrain(i + 1, cfg, u_init) for i in range(n)]
    v0 = q0.copy()
    heard: dict[int, Broadcast] = {}

    true_poses = np.zeros((samples + 1, n, 3))
    v0_poses = np.zeros((samples + 1, 3))
    measured = np.zeros((samples, n, 3))
    inputs = np.zeros((samples, n, 3))
    errors = np.zeros((samples, n, 3))
    costs = np.zeros((samples, n))
    iters = np.zeros((samples, n))
    times = np.zeros((samples, n))
    statuses = np.empty((samples, n), dtype=object)
    true_poses[0] = [g.pose for g in gliders]
    v0_poses[0] = v0

    for k in range(samples):
        meas = np.array([g.measure() for g in gliders])
        measured[k] = meas
        sent: dict[int, Broadcast] = {0: Broadcast(0, k, v0.copy(), v0_profile(ref, k, p))}
        for i in range(n):
            slot = i + 1
            parent = shape.parent(slot)
            d_bar = shape.offset(slot)
            leader = heard.get(parent)
            brain = brains[i]
            u_prev, own = brain.applied.copy(), brain.profile.copy()
            res = brain.step(k, meas[i], leader, d_bar)
            if observer is not None and leader is not None:
                d = brain.displacement_to(leader, k, meas[i])
                observer(
                    k,
                    slot,
                    MpcInstance(
                        d, u_prev, own, leader.profile.copy(), k - leader.sample, d_bar.copy()
                    ),
                    res,
                )
            leader_true = v0 if parent == 0 else gliders[parent - 1].pose
            err = relative_displacement(leader_true, gliders[i].pose) - d_bar
            err[2] = wrap_angle(float(err[2]))
            errors[k, i] = err
            inputs[k, i] = res.u
            costs[k, i] = res.cost
            iters[k, i] = res.iterations
            times[k, i] = res.solve_time_s
            statuses[k, i] = res.status.value
            pose, profile = meas[i], res.profile
            if link is not None:
                pose, profile = link(slot, pose, profile)
            sent[slot] = Broadcast(slot, k, np.asarray(pose), np.asarray(profile))
        for i, g in enumerate(gliders):
            g.apply(inputs[k, i])
        v0 = vehicle_step(v0, ref[k])
        heard = sent
        true_poses[k + 1] = [g.pose for g in gliders]
        v0_poses[k + 1] = v0
    return FormationRun(
        shape=shape,
        true_poses=true_poses,
        v0_poses=v0_poses,
        measured_poses=measured,
        inputs=inputs,
        errors=errors,
        costs=costs,
        iterations=iters,
        solve_times_s=times,
        statuses=statuses,
        initial_input=u_init,
    )
