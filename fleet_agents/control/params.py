"""Parameters of the D-MPC: input limits (1a)-(1b), weights of (6)-(7), solver settings.

Inputs are movements per sample, ``u = [v, s, w]`` in (m, m, rad). Defaults are the
paper's section-5 values (13), with the lower sway bound read as ``-0.1`` (the paper's
``0.1 <= s <= 0.1`` is a typo for a symmetric bound).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from channel_models.checks import FloatArray, finite_float, int_in
from fleet_agents.errors import ArgumentError

__all__ = ["InputLimits", "MpcSettings", "MpcWeights"]


@dataclass(frozen=True)
class InputLimits:
    """Bounds (1a) on ``u = [v, s, w]`` and rate bounds (1b) on ``Δu``.

    Units: m per sample for ``v`` and ``s``, rad per sample for ``w``.
    """

    v_min: float = 0.2
    v_max: float = 0.5
    s_min: float = -0.1
    s_max: float = 0.1
    w_max: float = 0.1
    dv_max: float = 0.1
    ds_max: float = 0.05
    dw_max: float = 0.05

    def __post_init__(self) -> None:
        for name in ("v_min", "v_max", "s_min", "s_max"):
            finite_float(name, getattr(self, name))
        for name in ("w_max", "dv_max", "ds_max", "dw_max"):
            finite_float(name, getattr(self, name), low=0.0)
        for lo, hi in (("v_min", "v_max"), ("s_min", "s_max")):
            if getattr(self, lo) > getattr(self, hi):
                raise ArgumentError(
                    f"InputLimits: expected {lo} <= {hi}, got {lo}={getattr(self, lo)} > "
                    f"{hi}={getattr(self, hi)}"
                )

    @property
    def lower(self) -> FloatArray:
        """Lower bounds of (1a), shape (3,)."""
        return np.array([self.v_min, self.s_min, -self.w_max])

    @property
    def upper(self) -> FloatArray:
        """Upper bounds of (1a), shape (3,)."""
        return np.array([self.v_max, self.s_max, self.w_max])

    @property
    def rate(self) -> FloatArray:
        """Rate bounds of (1b), shape (3,): ``|Δu| <= rate``."""
        return np.array([self.dv_max, self.ds_max, self.dw_max])

    def violation(self, u: FloatArray, u_prev: FloatArray) -> float:
        """Largest violation of (1a)-(1b) by the sequence ``u`` (m, 3) after ``u_prev`` (3,).

        Returns 0.0 when every bound holds.
        """
        seq = np.vstack([u_prev[None, :], u])
        du = np.diff(seq, axis=0)
        box = np.maximum(self.lower - u, u - self.upper).max()
        rate = (np.abs(du) - self.rate).max()
        return float(max(0.0, box, rate))


@dataclass(frozen=True)
class MpcWeights:
    """Weights of the performance measure (6) and the cost (7)."""

    rho_x: float = 1.0
    rho_y: float = 10.0
    rho_theta: float = 200.0
    mu: float = 0.5
    sigma: float = 1.0
    eta: float = 0.4

    def __post_init__(self) -> None:
        for name in ("rho_x", "rho_y", "rho_theta", "mu", "sigma", "eta"):
            finite_float(name, getattr(self, name), low=0.0)


@dataclass(frozen=True)
class MpcSettings:
    """Horizon and solver settings of one controller.

    ``max_iterations`` caps the Gauss-Newton / SQP iterations per sample; the loop stops
    earlier when a step changes the profile by less than ``step_tol`` (max-norm) or the
    true cost by less than ``cost_rtol`` relative. ``terminal_constraint`` enables the
    linearized stability condition (9)-(10).

    Homing: the measure (6) is taken in the follower's frame with ``ρy`` well above
    ``ρx``, so it is not invariant under rotation. Far from its slot, or pointing away
    from it, a follower that turns towards its slot rotates a long displacement into the
    heavily weighted lateral axis: over a short horizon turning looks costly and it flies
    straight on, away from the fleet, for ever (a spurious stationary point). While the
    heading error exceeds ``homing_heading_rad`` or the position error exceeds
    ``homing_distance_m`` the controller weighs x and y alike (both by
    ``max(ρx, ρy)``), which makes the position term depend on the distance alone; it
    goes back to the method's weights once both errors are below half of those values.
    ``inf`` disables it. While homing, the heading term keeps ``homing_heading_weight``
    of ``ρθ``: far from its slot a vehicle must point at it, not along its leader, and the
    full ``ρθ`` makes it crawl at ``v_min`` while it turns and fall metres behind. The
    position error at the last sample of the horizon weighs ``homing_terminal_weight``
    times: it stands for the samples after the horizon that a vehicle far from its slot
    still spends getting there, which a 5-sample horizon does not see. Not while a
    neighbour is near (separation rows in the plan): then the pull toward the slot would
    outweigh the separation's penalty. Neither applies where ``x < x̄`` (the leader
    nearer ahead, in the vehicle's frame, than the cost wants: the slot behind, when the
    heading is near the leader's): a glider cannot back up, and pulled to such a slot it
    turns round at ``v_min`` and ``w_max``; it keeps all of ``ρθ`` and slows down instead.

    Separation (collision avoidance, not in the method): every neighbour in the plane
    whose predicted path comes within ``safety_radius_m`` of this vehicle's planned path
    (the nearest ``max_neighbours`` of them) gets a constraint ``distance >=
    min_separation_m + separation_margin_m`` at each sample of the horizon, linearized
    each Gauss-Newton iteration and softened by a slack with a large exact penalty (so
    the QP is always feasible). The margin is for the neighbours' replanning: their paths
    are their broadcasts of the previous sample, and two vehicles giving way to each
    other both move off the paths the other predicted. A path from an older broadcast
    (a loss, a late channel, a modem slower than a broadcast per sample) has been
    replanned once per sample of its age: the margin is kept once per sample of it, up
    to the safety radius less one margin (the defaults: 1.1 m from a path one sample
    old, 1.4 m from one of four samples or more). A homing vehicle keeps
    ``homing_margin_m`` more, and screens at ``safety_radius_m + homing_margin_m``: far
    from its slot and fast, it replans its path by far more from one sample to the next
    than a vehicle near its slot does, so the others cannot predict it, and it gives the
    wider berth itself (it alone knows it is homing). ``min_separation_m = 0`` turns it
    off.

    Consistency (with separation rows in use, not homing): the neighbours plan against
    the path this vehicle broadcast the sample before, so its new plan comes no more
    than ``consistency_m`` nearer any near neighbour, to linearization, at k+1 ..
    k+``consistency_samples`` than that path as it flies it from its measured pose now
    does (the neighbours' copy differs by the fix noise and the wire's quantization, and
    is older after a loss); away from a neighbour it is free. Linearized hard rows, one
    per neighbour and sample; the drift past them is priced in the line search above the
    separation penalty. These are the samples a neighbour's next replanning can hardly
    change, which its separation margin must cover. Not on the first step (nothing
    broadcast yet). Farther ahead the plan is free, or it could not change speed or turn
    by more than a few centimetres a sample while anyone is near. In the manner of
    Dunbar and Murray's compatibility constraint.
    ``None`` turns it off.
    """

    horizon: int = 5
    max_iterations: int = 10
    step_tol: float = 1e-6
    cost_rtol: float = 1e-5
    max_line_search: int = 8
    terminal_constraint: bool = False
    homing_heading_rad: float = 1.0
    homing_distance_m: float = 5.0
    homing_heading_weight: float = 0.1
    homing_terminal_weight: float = 50.0
    min_separation_m: float = 1.0
    safety_radius_m: float = 1.5
    separation_margin_m: float = 0.1
    homing_margin_m: float = 0.3
    consistency_m: float | None = 0.1
    consistency_samples: int = 2
    max_neighbours: int = 4
    osqp_eps: float = 1e-5
    osqp_max_iter: int = 4000
    limits: InputLimits = field(default_factory=InputLimits)
    weights: MpcWeights = field(default_factory=MpcWeights)

    def kept_separation_m(self, homing: bool, age: int = 1) -> float:
        """The distance the separation rows keep from a neighbour's predicted path: the
        setting and the replanning margin once per sample of ``age`` (how many samples
        old the broadcast the path comes from is; 1, the previous sample's, is the
        normal case), no more than the safety radius less one margin (so a constrained
        path is always screened in), and the homing margin while homing."""
        once = self.min_separation_m + self.separation_margin_m
        grown = self.min_separation_m + self.separation_margin_m * max(1, age)
        kept = max(once, min(grown, self.safety_radius_m - self.separation_margin_m))
        return kept + (self.homing_margin_m if homing else 0.0)

    @property
    def consistency_steps(self) -> int:
        """How many samples ahead the consistency rule holds the plan (at most p)."""
        return min(self.consistency_samples, self.horizon)

    def screening_radius_m(self, homing: bool) -> float:
        """How near a neighbour's predicted path must come to be constrained: the
        safety radius, wider by the homing margin while homing."""
        return self.safety_radius_m + (self.homing_margin_m if homing else 0.0)

    def __post_init__(self) -> None:
        int_in("horizon", self.horizon, low=1, high=100)
        int_in("max_iterations", self.max_iterations, low=1, high=1000)
        int_in("max_line_search", self.max_line_search, low=0, high=60)
        int_in("osqp_max_iter", self.osqp_max_iter, low=10)
        finite_float("step_tol", self.step_tol, low=0.0)
        finite_float("cost_rtol", self.cost_rtol, low=0.0)
        finite_float("osqp_eps", self.osqp_eps, low=1e-12, high=1e-1)
        int_in("max_neighbours", self.max_neighbours, low=1, high=32)
        finite_float("min_separation_m", self.min_separation_m, low=0.0)
        finite_float("safety_radius_m", self.safety_radius_m, low=0.0)
        finite_float("separation_margin_m", self.separation_margin_m, low=0.0)
        finite_float("homing_margin_m", self.homing_margin_m, low=0.0)
        finite_float("homing_heading_weight", self.homing_heading_weight, low=0.0)
        finite_float("homing_terminal_weight", self.homing_terminal_weight, low=1.0)
        if self.consistency_m is not None:
            finite_float("consistency_m", self.consistency_m, low=0.0)
        int_in("consistency_samples", self.consistency_samples, low=1, high=100)
        kept = self.kept_separation_m(homing=False)
        if self.min_separation_m > 0 and self.safety_radius_m <= kept:
            raise ArgumentError(
                f"safety_radius_m: expected more than min_separation_m + "
                f"separation_margin_m ({kept}), got {self.safety_radius_m}"
            )
        for name in ("homing_heading_rad", "homing_distance_m"):
            value = getattr(self, name)
            number = isinstance(value, int | float) and not isinstance(value, bool)
            if not (number and value > 0):  # inf allowed: off
                raise ArgumentError(f"{name}: expected a number > 0 (inf: off), got {value!r}")
        flag: object = self.terminal_constraint  # checked at run time: configs are data
        if not isinstance(flag, bool):
            got = type(flag).__name__
            raise ArgumentError(f"terminal_constraint: expected a bool, got {got}")
