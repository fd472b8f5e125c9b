"""The D-MPC controller: known answers, the reference solver, fallbacks, bad arguments."""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np
import pytest

from fleet_agents.control.kinematics import formation_step, relative_displacement, vehicle_step
from fleet_agents.control.mpc import DmpcController, SolveStatus
from fleet_agents.control.params import InputLimits, MpcSettings, MpcWeights
from fleet_agents.control.prediction import own_positions
from fleet_agents.control.qp import QpResult, QpStatus
from fleet_agents.errors import ArgumentError
from fleet_agents.formation.shapes import wedge
from fleet_agents.mission.paths import straight_path
from fleet_agents.simulation import simulate_formation
from orchestrator.bench.instances import random_instances
from orchestrator.bench.reference_solver import reference_cost, solve_reference

P = 5
D_BAR = np.array([2.0, -1.0, 0.0])
CRUISE = np.array([0.3, 0.0, 0.0])


def _follow_straight_leader(
    settings: MpcSettings, d0: np.ndarray, samples: int
) -> tuple[np.ndarray, np.ndarray, list[SolveStatus]]:
    """Noise-free closed loop of one follower behind a leader cruising straight."""
    ctrl = DmpcController(settings)
    lead = np.tile(CRUISE, (P, 1))
    d, u_prev, own = d0.copy(), CRUISE.copy(), lead.copy()
    ds, us, statuses = [], [], []
    for _ in range(samples):
        res = ctrl.step(d, u_prev, own, lead, 1, D_BAR)
        d = formation_step(d, res.u, CRUISE)
        u_prev, own = res.u, res.profile
        ds.append(d)
        us.append(res.u)
        statuses.append(res.status)
    return np.array(ds), np.array(us), statuses


def test_equilibrium_is_held_exactly_without_effort_weight() -> None:
    """At d = d̄ behind a leader cruising straight, with μ = 0 every term of (7) is zero
    at "keep the leader's speed", so that is the optimum: held to 1e-6 for 100 samples.
    (With μ > 0 the effort term makes d̄ itself not an equilibrium: next test.)"""
    settings = MpcSettings(weights=MpcWeights(mu=0.0))
    ds, us, statuses = _follow_straight_leader(settings, D_BAR, 100)
    np.testing.assert_allclose(us, np.tile(CRUISE, (100, 1)), atol=1e-6)
    np.testing.assert_allclose(ds, np.tile(D_BAR, (100, 1)), atol=1e-6)
    assert set(statuses) == {SolveStatus.CONVERGED}


def test_equilibrium_with_paper_weights_keeps_the_leader_speed() -> None:
    """With the paper's μ = 0.5, d̄ itself is not an equilibrium (the effort term plans a
    slowdown it never makes). The follower settles within 1 cm of d̄ into a constant input
    whose world velocity equals the leader's to 1e-6, and holds it to 1e-6. (The settled
    input carries a sway of ~2e-5 m that offsets a heading difference of ~8e-5 rad: both
    are part of the optimum of (7) for a lateral d̄.) Solver tolerances are tightened,
    since the default OSQP eps of 1e-5 leaves that much error in the input."""
    settings = MpcSettings(cost_rtol=1e-12, step_tol=1e-12, osqp_eps=1e-9, max_iterations=50)
    ds, us, _ = _follow_straight_leader(settings, D_BAR, 200)
    np.testing.assert_allclose(us[-50:], np.tile(us[-1], (50, 1)), atol=1e-6)
    np.testing.assert_allclose(ds[-50:], np.tile(ds[-1], (50, 1)), atol=1e-6)
    assert np.linalg.norm(ds[-1] - D_BAR) < 0.01
    heading = -ds[-1, 2]  # follower heading relative to the leader's
    v, s = us[-1, 0], us[-1, 1]
    world = [v * np.cos(heading) - s * np.sin(heading), v * np.sin(heading) + s * np.cos(heading)]
    np.testing.assert_allclose(world, CRUISE[:2], atol=1e-6)
    assert abs(us[-1, 2]) < 1e-9  # no turning


@pytest.mark.parametrize(
    "d0", [D_BAR + [1.5, 0.0, 0.0], D_BAR + [-1.0, 1.0, 0.2], D_BAR + [0.5, -2.0, -0.4]]
)
def test_displaced_follower_converges(d0: np.ndarray) -> None:
    ds, us, _ = _follow_straight_leader(MpcSettings(), np.asarray(d0), 120)
    err = np.linalg.norm(ds[:, :2] - D_BAR[:2], axis=1)
    assert err[0] > 0.2
    assert err[-20:].max() < 0.02
    assert MpcSettings().limits.violation(us, CRUISE) <= 1e-12


# follower poses in the frame of a leader at the origin cruising along x
_FAR = {
    "reversed 2.5 rad, 2 m behind": [-2.0, 0.0, 2.5],
    "reversed 3.0 rad, 2 m behind": [-2.0, 0.0, 3.0],
    "25 m ahead": [25.0, 0.0, 0.0],
    "20 m aside, pointing away": [0.0, 20.0, 1.57],
    "38 m ahead, turned 0.4 rad": [38.0, 0.0, -0.4],
}


@pytest.mark.parametrize("pose", list(_FAR.values()), ids=list(_FAR))
def test_a_follower_far_from_its_slot_comes_home(pose: list[float]) -> None:
    """With the method's weights (ρy = 10 ρx, in the follower's frame) every one of these
    starts is a trap: turning towards the slot rotates a long displacement into the
    lateral axis, so the follower flies straight on and ends 50-200 m away. Homing (x and
    y weighed alike while far) brings it to its slot: within 4 mm by 400 samples."""
    d0 = relative_displacement(np.zeros(3), np.asarray(pose))
    off = MpcSettings(homing_heading_rad=1e9, homing_distance_m=1e9)
    trapped, _, _ = _follow_straight_leader(off, d0, 400)
    assert np.linalg.norm(trapped[-1, :2] - D_BAR[:2]) > 40.0
    ds, us, _ = _follow_straight_leader(MpcSettings(), d0, 400)
    err = np.linalg.norm(ds[:, :2] - D_BAR[:2], axis=1)
    assert err[-20:].max() < 0.01
    assert MpcSettings().limits.violation(us, CRUISE) <= 1e-12


_AHEAD = [(6.0, 0.0, 0.0), (8.0, 3.0, 0.0), (6.0, 0.0, -1.2), (4.0, -3.0, -1.2), (8.0, 0.0, -1.2)]
# these looped even with the old homing weights: turned past a right angle towards the
# leader, on round at w_max for 51-61 samples, back after 86-97
_AHEAD_LOOPED = [(8.0, 0.0, 0.0), (8.0, -2.0, 0.0), (6.0, -2.0, -1.0)]


@pytest.mark.parametrize(("ahead", "aside", "heading"), _AHEAD + _AHEAD_LOOPED)
def test_a_follower_ahead_of_its_slot_does_not_turn_round_for_it(
    ahead: float, aside: float, heading: float
) -> None:
    """A slot behind (the follower 4-8 m ahead of it) is homed to with the old homing
    weights (x and y alike, all of ρθ, no weight on the horizon's end): pulled to it with
    the crossing's weights, the follower turned round at ``v_min`` and ``w_max``, a loop
    of 49-62 samples, and was back after 73-93 samples. With these, in the vehicle's
    frame, the error still shrinks as it turns towards the leader, which is on round
    once past a right angle: from 8 m ahead it looped too. Past a right angle, and
    nearer than the ground a half turn loses, the error is measured in the slot's frame:
    30-47 samples, at most 26 at ``w_max`` in a row, less than half a turn (π / w_max,
    31 samples). (Over 27 such starts, 4-8 m ahead, 0-3 m aside, heading off by 0-1.2
    rad: 35.7 samples on average, 39.3 in the vehicle's frame alone, where the longest
    run at ``w_max`` was 61.)"""
    pose = np.array([-2.0 + ahead, 1.0 + aside, heading])  # the slot is at (-2, 1)
    ds, us, _ = _follow_straight_leader(
        MpcSettings(), relative_displacement(np.zeros(3), pose), 120
    )
    err = np.linalg.norm(ds[:, :2] - D_BAR[:2], axis=1)
    back = next(k for k in range(len(err)) if err[k:].max() < 0.5)
    assert back <= 50
    w_max = MpcSettings().limits.w_max
    run = longest = 0
    for u in us:
        run = run + 1 if abs(u[2]) >= w_max - 1e-3 else 0
        longest = max(longest, run)
    assert longest < math.pi / w_max  # never half a turn at full rate


@pytest.mark.parametrize(
    ("ahead", "aside", "heading", "lateral"),
    [
        (6.0, 0.0, 0.0, -1.6),
        (6.0, 0.0, 0.0, -1.7),
        (8.0, 0.0, -1.2, -1.6),
        (6.0, -2.0, -1.0, -1.5),
        (8.0, -2.0, 0.0, -1.5),
        (8.0, 0.0, -1.0, -1.7),
        (8.0, 2.0, 1.0, -1.7),
        (4.0, -3.0, -1.2, 1.6),
    ],
)
def test_a_follower_ahead_of_its_slot_passing_a_neighbour_does_not_turn_round(
    ahead: float, aside: float, heading: float, lateral: float
) -> None:
    """Dropping back to its slot past a neighbour cruising ``lateral`` to its side (from
    halfway to the slot), a follower is pushed to turn away and, in the vehicle's frame,
    went on round: loops of 46-61 samples at ``w_max``, back after 77-99 (the first six
    here; 22 of 108 such starts). Measured in the slot's frame past a right angle: no
    half turn, back within 65 samples (41 on average over the 108, at most 61), and the
    neighbour kept at the homing berth."""
    leader = np.zeros(3)
    lead = np.tile(CRUISE, (P, 1))
    me = np.array([-2.0 + ahead, 1.0 + aside, heading])  # the slot is at (-2, 1)
    other = np.array([-2.0 + 0.5 * ahead, 1.0 + aside + lateral, 0.0])
    settings = MpcSettings()
    ctrl = DmpcController(settings)
    u_prev, own = CRUISE, None
    err, turning, closest = [], [], np.inf
    for _ in range(120):
        seen = [_frame(me, _path(other, lead))]
        res = ctrl.step(relative_displacement(leader, me), u_prev, own, lead, 1, D_BAR, seen)
        u_prev, own = res.u, res.profile
        me, other, leader = (
            vehicle_step(me, res.u),
            vehicle_step(other, CRUISE),
            vehicle_step(leader, CRUISE),
        )
        d = relative_displacement(leader, me)
        err.append(float(np.hypot(*(d[:2] - D_BAR[:2]))))
        turning.append(abs(res.u[2]) >= settings.limits.w_max - 1e-3)
        closest = min(closest, float(np.hypot(*(me[:2] - other[:2]))))
    back = next(k for k in range(len(err)) if max(err[k:]) < 0.5)
    assert back <= 65
    run = longest = 0
    for at_w_max in turning:
        run = run + 1 if at_w_max else 0
        longest = max(longest, run)
    assert longest < math.pi / settings.limits.w_max
    assert closest >= settings.kept_separation_m(homing=True, age=1) - 0.1


def test_a_glider_that_cannot_turn_is_never_taken_for_one_turning_round() -> None:
    """``w_max = 0`` (allowed): reversed near a slot behind, the turn-round rule, whose
    half turn takes π / w_max, is off rather than a division by zero."""
    limits = InputLimits(w_max=0.0, dw_max=0.0)
    ctrl = DmpcController(MpcSettings(limits=limits))
    lead = np.tile(CRUISE, (P, 1))
    res = ctrl.step(np.array([-3.0, 0.0, 3.0]), CRUISE, None, lead, 1, D_BAR)
    assert res.homing
    assert res.u[2] == 0.0


def test_homing_has_hysteresis_and_leaves_near_the_slot() -> None:
    """Entered beyond a threshold, left only below half of both: no chattering."""
    ctrl = DmpcController(MpcSettings(homing_heading_rad=1.0, homing_distance_m=10.0))
    lead = np.tile(CRUISE, (P, 1))
    flags = []
    for d in ([2.0, -1.0, 1.2], [2.0, -1.0, 0.8], [2.0, -1.0, 0.4], [2.0, 6.0, 0.0]):
        res = ctrl.step(np.array(d), CRUISE, lead, lead, 1, D_BAR)
        flags.append(res.homing)
    assert flags == [True, True, False, False]
    assert ctrl.step(np.array([2.0, 10.0, 0.0]), CRUISE, lead, lead, 1, D_BAR).homing


def _frame(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """World points (n, 2) in the frame of ``pose`` (origin at it, x along its heading)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rel = points - pose[:2]
    return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], axis=1)


def _path(pose: np.ndarray, profile: np.ndarray) -> np.ndarray:
    """Positions at k+1..k+p of a vehicle at ``pose`` (k) with the profile it broadcast
    at k-1 (row l is its input at k-1+l, the last row held)."""
    out, q = [], pose.copy()
    for h in range(P):
        q = vehicle_step(q, profile[min(h + 1, P - 1)])
        out.append(q[:2])
    return np.array(out)


def _swap_slots(
    settings: MpcSettings, lag: float, samples: int = 300
) -> tuple[float, float, float]:
    """Two followers of one leader swap sides of the wedge, 4 m apart across (the
    re-formation after a substitution, in miniature), each told the other's state and
    profile every sample. Returns (closest approach, worst final slot error, drift): the
    drift is how much nearer the neighbour (m, along the line from the neighbour's path
    to this vehicle's) a plan made with a neighbour near, not homing, comes than the path
    broadcast the sample before, the one the neighbour planned against, over the samples
    the consistency rule holds."""
    cruise = np.array([0.3, 0.0, 0.0])
    lead_profile = np.tile(cruise, (P, 1))
    leader = np.zeros(3)
    poses = [np.array([-2.0, 2.0, 0.0]), np.array([-2.0 - lag, -2.0, 0.0])]
    targets = [np.array([2.0, 2.0, 0.0]), np.array([2.0, -2.0, 0.0])]  # the other side
    ctrls = [DmpcController(settings), DmpcController(settings)]
    inputs = [cruise, cruise]
    profiles = [lead_profile, lead_profile]
    closest, drift = np.inf, 0.0
    for _ in range(samples):
        results = []
        for i in (0, 1):
            other = 1 - i
            seen = [_frame(poses[i], _path(poses[other], profiles[other]))]
            d = relative_displacement(leader, poses[i])
            res = ctrls[i].step(d, inputs[i], profiles[i], lead_profile, 1, targets[i], seen)
            if res.neighbours and not res.homing:
                broadcast = _frame(poses[i], _path(poses[i], profiles[i]))
                ahead = settings.consistency_steps
                planned = own_positions(res.profile)[0][:ahead]
                away = broadcast[:ahead] - seen[0][:ahead]
                away /= np.linalg.norm(away, axis=1, keepdims=True)
                nearer = ((broadcast[:ahead] - planned) * away).sum(axis=1)
                drift = max(drift, float(nearer.max()))
            results.append(res)
        for i in (0, 1):
            poses[i] = vehicle_step(poses[i], results[i].u)
            inputs[i], profiles[i] = results[i].u, results[i].profile
            assert settings.limits.violation(results[i].u[None, :], inputs[i]) <= 1e-12
        leader = vehicle_step(leader, cruise)
        closest = min(closest, float(np.hypot(*(poses[0][:2] - poses[1][:2]))))
    errors = [
        float(np.hypot(*(relative_displacement(leader, q)[:2] - t[:2])))
        for q, t in zip(poses, targets, strict=True)
    ]
    return closest, max(errors), drift


@pytest.mark.parametrize("lag", [0.0, 0.5, 1.5])
def test_two_followers_swapping_sides_keep_their_separation(lag: float) -> None:
    """Without separation constraints the two pass 0.3-0.9 m apart (exactly side by
    side, lag 0, they meet head on at the wedge's axis). With them they keep
    1 m, to 2 cm, and both still reach their new slots: the give-way rule breaks the
    mirror symmetry that would otherwise stop both where their paths meet."""
    off, _, _ = _swap_slots(MpcSettings(min_separation_m=0.0), lag)
    assert off < 0.95
    closest, error, _ = _swap_slots(MpcSettings(min_separation_m=1.0, safety_radius_m=1.5), lag)
    assert closest >= 1.0 - 0.02
    assert error < 0.01


@pytest.mark.parametrize("lag", [0.0, 0.5, 1.5])
def test_a_vehicle_giving_way_comes_no_nearer_than_the_path_it_broadcast(lag: float) -> None:
    """Each of two vehicles giving way plans against the other's broadcast of the sample
    before; both replan, so neither may come nearer the other than the path it broadcast
    by more than the other's separation margin covers (``consistency_m``, at the
    ``consistency_samples`` next samples); away from it, it may go as far as it likes.
    Without the rule the two swapping sides come nearer by up to 0.10 / 0.17 / 0.05 m
    (lag 0 / 0.5 / 1.5 m) in one sample; with it by at most the setting, to
    linearization (measured 0.096 / 0.100 / 0.052 m), and they still keep their
    separation and reach their slots."""
    settings = MpcSettings()
    assert (settings.consistency_m, settings.consistency_samples) == (0.1, 2)
    closest, error, drift = _swap_slots(settings, lag)
    assert drift <= 0.1 + 0.002
    assert closest >= 1.0 - 0.02
    assert error < 0.01


def test_without_the_consistency_rule_a_vehicle_comes_nearer_than_it_broadcast() -> None:
    """The case above that the rule changes: with a lag of 0.5 m, a plan without it
    comes 0.17 m nearer the other than its broadcast path."""
    _, _, free = _swap_slots(MpcSettings(consistency_m=None), 0.5)
    assert free > 0.15


@pytest.mark.parametrize("lag", [0.0, 0.5, 1.5])
def test_the_consistency_rows_alone_hold_the_plan(
    monkeypatch: pytest.MonkeyPatch, lag: float
) -> None:
    """The QP's rows, not only the line search's price on the drift, keep the plan: with
    the price at 0 the plans still come no more than the setting nearer, to
    linearization."""
    from fleet_agents.control import mpc

    monkeypatch.setattr(mpc, "_DRIFT_PRICE", 0.0)
    _, _, drift = _swap_slots(MpcSettings(), lag)
    assert drift <= 0.1 + 0.002


def test_nothing_broadcast_holds_nothing() -> None:
    """On a vehicle's first step there is no broadcast path to keep to: the rows are
    off even with a neighbour near."""
    lead = np.tile(CRUISE, (P, 1))
    alongside = np.tile([0.0, 1.2], (P, 1)) + np.arange(1, P + 1)[:, None] * [0.3, 0.0]
    ctrl = DmpcController()
    first = ctrl.step(D_BAR + [0.3, 0.2, 0.0], CRUISE, None, lead, 1, D_BAR, [alongside])
    assert first.neighbours == 1
    qp = ctrl._separated
    assert qp is not None
    assert np.isneginf(qp.l[qp.compat_row :]).all()
    assert np.isposinf(qp.u[qp.compat_row :]).all()


def test_a_homing_vehicle_is_not_held_to_its_broadcast_path() -> None:
    """The consistency rows are loaded for a plan with a neighbour near and cleared
    for a homing one (which replans too much to be held, and gives a wider berth),
    never left over from the sample before."""
    lead = np.tile(CRUISE, (P, 1))
    alongside = np.tile([0.0, 1.2], (P, 1)) + np.arange(1, P + 1)[:, None] * [0.3, 0.0]
    ctrl = DmpcController()
    near = ctrl.step(D_BAR + [0.3, 0.2, 0.0], CRUISE, lead, lead, 1, D_BAR, [alongside])
    assert near.neighbours == 1
    assert not near.homing
    qp = ctrl._separated
    assert qp is not None
    assert qp.compat == 2 * 4  # k+1 and k+2, for each of up to 4 neighbours
    rows = qp.l[qp.compat_row :]
    assert np.isfinite(rows[:2]).all()  # the one neighbour's
    assert np.isneginf(rows[2:]).all()
    assert np.isposinf(qp.u[qp.compat_row :]).all()  # one-sided: away is free
    far = ctrl.step(D_BAR + [15.0, 0.0, 0.0], near.u, near.profile, lead, 1, D_BAR, [alongside])
    assert far.neighbours == 1
    assert far.homing
    assert np.isneginf(qp.l[qp.compat_row :]).all()
    assert np.isposinf(qp.u[qp.compat_row :]).all()


def test_each_near_neighbour_has_its_own_consistency_rows_and_none_are_left_over() -> None:
    """Two neighbours near: rows for k+1 and k+2 of each, every used row holding the
    current plan (its floor lowered to it where needed); one neighbour the next sample:
    the second neighbour's rows are cleared, not left from the sample before."""
    lead = np.tile(CRUISE, (P, 1))
    ahead = np.arange(1, P + 1)[:, None] * [0.3, 0.0]
    left, right = np.tile([0.0, 1.2], (P, 1)) + ahead, np.tile([0.0, -1.2], (P, 1)) + ahead
    ctrl = DmpcController()
    two = ctrl.step(D_BAR + [0.3, 0.0, 0.0], CRUISE, lead, lead, 1, D_BAR, [left, right])
    assert two.neighbours == 2
    qp = ctrl._separated
    assert qp is not None
    rows = qp.l[qp.compat_row :]
    assert np.isfinite(rows[:4]).all()  # 2 neighbours x 2 samples
    assert np.isneginf(rows[4:]).all()
    one = ctrl.step(D_BAR + [0.3, 0.0, 0.0], two.u, two.profile, lead, 1, D_BAR, [left])
    assert one.neighbours == 1
    rows = qp.l[qp.compat_row :]
    assert np.isfinite(rows[:2]).all()
    assert np.isneginf(rows[2:]).all()
    assert np.isposinf(qp.u[qp.compat_row :]).all()


def test_the_separation_kept_grows_with_the_age_of_the_broadcast() -> None:
    """A path predicted from an older broadcast has been replanned once per sample of
    its age: the margin is kept once per sample, up to the safety radius less one
    margin, and the homing margin comes on top."""
    s = MpcSettings()
    assert (s.min_separation_m, s.separation_margin_m, s.safety_radius_m) == (1.0, 0.1, 1.5)
    kept = [s.kept_separation_m(homing=False, age=a) for a in (0, 1, 2, 3, 4, 5, 40)]
    assert kept == pytest.approx([1.1, 1.1, 1.2, 1.3, 1.4, 1.4, 1.4])
    assert s.kept_separation_m(homing=True, age=3) == pytest.approx(1.3 + 0.3)
    # a safety radius just above one margin: the margin is kept once, whatever the age
    tight = MpcSettings(safety_radius_m=1.15)
    assert tight.kept_separation_m(homing=False, age=6) == pytest.approx(1.1)


def test_an_older_neighbours_path_gets_a_wider_berth() -> None:
    """A neighbour cruising alongside at 1.2 m: from a broadcast of the sample before
    the plan keeps 1.1 m, from one 2 samples old 1.2 m, and from one 4 samples old or
    more 1.4 m once the sway's rate allows it (the same plan at 4 and at 9: the cap)."""
    lead = np.tile(CRUISE, (P, 1))
    alongside = np.tile([0.0, 1.2], (P, 1)) + np.arange(1, P + 1)[:, None] * [0.3, 0.0]
    d = D_BAR + [0.3, 0.2, 0.0]

    def gaps(age: int) -> tuple[np.ndarray, np.ndarray]:
        res = DmpcController().step(d, CRUISE, lead, lead, 1, D_BAR, [alongside], [age])
        assert res.neighbours == 1
        assert res.separation_shortfall == 0.0
        return np.hypot(*(own_positions(res.profile)[0] - alongside).T), res.profile

    one, _ = gaps(1)
    two, _ = gaps(2)
    four, plan4 = gaps(4)
    _, plan9 = gaps(9)
    assert one.min() >= 1.1 - 1e-3
    assert two.min() >= 1.2 - 1e-3
    assert two.min() > one.min() + 0.05
    assert four[2:].min() >= 1.4 - 0.02
    np.testing.assert_array_equal(plan4, plan9)
    with pytest.raises(ArgumentError, match="ages: expected one per neighbour"):
        DmpcController().step(d, CRUISE, lead, lead, 1, D_BAR, [alongside], [1, 2])
    # one array given twice keeps both ages (found by a review: ages went by identity)
    twice = DmpcController().step(d, CRUISE, lead, lead, 1, D_BAR, [alongside] * 2, [4, 1])
    copies = [alongside, alongside.copy()]
    apart = DmpcController().step(d, CRUISE, lead, lead, 1, D_BAR, copies, np.array([4, 1]))
    np.testing.assert_array_equal(twice.profile, apart.profile)
    kept = np.hypot(*(own_positions(twice.profile)[0] - alongside).T)
    assert kept[2:].min() >= 1.4 - 0.02  # the older age's berth, not the last one given


def test_a_neighbour_beyond_the_safety_radius_changes_nothing() -> None:
    """A path that never comes within the safety radius is not a constraint: the step
    is bit-identical to one without neighbours (the plain QP is used)."""
    lead = np.tile(CRUISE, (P, 1))
    d = np.array([2.5, -0.5, 0.1])
    far = np.tile([0.0, 3.0], (P, 1)) + np.arange(P)[:, None] * [0.3, 0.0]
    a = DmpcController().step(d, CRUISE, lead, lead, 1, D_BAR)
    b = DmpcController().step(d, CRUISE, lead, lead, 1, D_BAR, [far])
    assert b.neighbours == 0
    np.testing.assert_array_equal(a.profile, b.profile)
    near = far - [0.0, 2.0]  # 1 m to the left, alongside: within 1.5 m
    c = DmpcController().step(d, CRUISE, lead, lead, 1, D_BAR, [near])
    assert c.neighbours == 1
    assert c.separation_shortfall == 0.0


def test_random_instances_match_the_reference_solver() -> None:
    """200 seeded instances, constraints active in many: every constraint holds to 1e-6
    and the true cost is within 1% of SLSQP's (or lower). The method's problem: homing
    (another cost, for a vehicle far from its slot; one instance is 6.4 m off) is off."""
    settings = MpcSettings(homing_heading_rad=math.inf, homing_distance_m=math.inf)
    ctrl = DmpcController(settings)
    gaps, active = [], 0
    lim = settings.limits
    for inst in random_instances(seed=2024, count=200, horizon=P):
        res = ctrl.step(*inst.args())
        assert lim.violation(res.profile, inst.u_prev) <= 1e-6
        ref = solve_reference(*inst.args(), settings)
        assert lim.violation(ref.profile, inst.u_prev) <= 1e-6
        ours = reference_cost(res.profile, *inst.args(), settings)
        assert ours == pytest.approx(res.cost, rel=1e-9)
        gaps.append((ours - ref.cost) / ref.cost)
        seq = np.vstack([inst.u_prev, res.profile])
        at_box = np.isclose(res.profile, lim.lower, atol=1e-7) | np.isclose(
            res.profile, lim.upper, atol=1e-7
        )
        at_rate = np.isclose(np.abs(np.diff(seq, axis=0)), lim.rate, atol=1e-7)
        active += bool(at_box.any() or at_rate.any())
    assert max(gaps) <= 0.01
    assert active >= 50, f"only {active} instances had an active constraint"


def test_stability_condition_holds_where_it_is_consistent() -> None:
    """Condition (9)-(10) with μ = 0 and no noise: it stays in force (relaxed in at most
    1% of samples) and the wedge converges to within 1e-4 m."""
    settings = MpcSettings(terminal_constraint=True, weights=MpcWeights(mu=0.0))
    run = simulate_formation(
        wedge(5), straight_path(150), settings=settings, seed=1, noise_std=(0.0, 0.0, 0.0)
    )
    counts = Counter(run.statuses.ravel())
    assert counts[SolveStatus.TERMINAL_RELAXED.value] <= 0.01 * run.statuses.size
    assert run.position_error()[-1].max() < 1e-4
    assert run.constraint_violation(settings) <= 1e-12


def test_stability_condition_infeasible_is_relaxed_not_raised() -> None:
    settings = MpcSettings(terminal_constraint=True)
    ctrl = DmpcController(settings)
    lead = np.tile(CRUISE, (P, 1))
    first = ctrl.step(D_BAR, CRUISE, lead, lead, 1, D_BAR)
    assert first.terminal_margin is None  # no history yet
    # the leader suddenly changes plan and the follower is knocked far off: r_k < 0
    swerve = np.tile([0.5, 0.1, 0.1], (P, 1))
    res = ctrl.step(D_BAR + [1.5, 1.5, 0.3], first.u, first.profile, swerve, 1, D_BAR)
    assert res.status is SolveStatus.TERMINAL_RELAXED
    assert res.terminal_margin is not None
    assert res.terminal_margin < 0
    assert settings.limits.violation(res.profile, first.u) <= 1e-12
    ctrl.reset()
    again = ctrl.step(D_BAR, CRUISE, lead, lead, 1, D_BAR)
    assert again.terminal_margin is None


@pytest.mark.parametrize(
    "qp_status",
    [QpStatus.NON_CVX, QpStatus.UNSOLVED, QpStatus.DUAL_INFEASIBLE],
)
def test_failed_qp_returns_a_safe_input(
    monkeypatch: pytest.MonkeyPatch, qp_status: QpStatus
) -> None:
    settings = MpcSettings()
    ctrl = DmpcController(settings)
    failed = QpResult(qp_status, np.full(3 * P, np.nan), np.zeros(6 * P), np.nan, 10)

    def solve(*_: Any, **__: Any) -> QpResult:
        return failed

    monkeypatch.setattr(ctrl._plain.solver, "solve", solve)
    u_prev = np.array([0.5, 0.1, -0.1])  # at the bounds: the fallback must still respect (1b)
    own = np.tile([0.2, -0.1, 0.1], (P, 1))  # far from u_prev: shifted guess must be clipped
    res = ctrl.step(D_BAR + 1.0, u_prev, own, np.tile(CRUISE, (P, 1)), 1, D_BAR)
    assert res.status is SolveStatus.QP_FAILED
    assert settings.limits.violation(res.profile, u_prev) <= 1e-12
    assert np.isfinite(res.cost)


def test_first_step_without_a_previous_profile() -> None:
    res = DmpcController().step(D_BAR, CRUISE, None, np.tile(CRUISE, (P, 1)), 1, D_BAR)
    assert res.profile.shape == (P, 3)
    assert res.status is SolveStatus.CONVERGED


GOOD: dict[str, Any] = {
    "d": D_BAR,
    "u_prev": CRUISE,
    "own_profile": np.tile(CRUISE, (P, 1)),
    "leader_profile": np.tile(CRUISE, (P, 1)),
    "leader_age": 1,
    "d_bar": D_BAR,
}


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("d", np.zeros(2), r"d: expected shape \(3,\), got \(2,\)"),
        ("d", np.array([0.0, np.nan, 0.0]), "d: expected finite values, got nan"),
        ("u_prev", np.array([0.0, 0.0, 0.0]), "u_prev: expected an input inside the bounds"),
        ("u_prev", "fast", "u_prev: expected a numeric array"),
        ("own_profile", np.zeros((4, 3)), r"own_profile: expected shape \(5, 3\), got \(4, 3\)"),
        ("leader_profile", np.full((P, 3), np.inf), "leader_profile: expected finite values"),
        ("leader_age", -1, r"leader_age: expected an integer in \[0, inf\], got -1"),
        ("leader_age", 1.5, "leader_age: expected an integer, got float"),
        ("d_bar", [1.0, 2.0], r"d_bar: expected shape \(3,\), got \(2,\)"),
    ],
)
def test_bad_arguments_name_argument_expected_and_got(name: str, value: Any, message: str) -> None:
    args = dict(GOOD, **{name: value})
    with pytest.raises(ArgumentError, match=message):
        DmpcController().step(**args)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"v_min": 0.6}, "expected v_min <= v_max, got v_min=0.6 > v_max=0.5"),
        ({"s_min": 0.2, "s_max": 0.1}, "expected s_min <= s_max"),
        ({"w_max": -0.1}, r"w_max: expected a finite number in \[0.0, inf\], got -0.1"),
        ({"dv_max": float("nan")}, "dv_max: expected a finite number"),
    ],
)
def test_inconsistent_limits_are_rejected(kwargs: dict[str, float], message: str) -> None:
    with pytest.raises(ArgumentError, match=message):
        InputLimits(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"horizon": 0}, "horizon: expected an integer in"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"terminal_constraint": 1}, "terminal_constraint: expected a bool"),
        ({"osqp_eps": 0.0}, "osqp_eps"),
        ({"homing_heading_rad": 0.0}, "homing_heading_rad: expected a number > 0"),
        ({"homing_distance_m": True}, "homing_distance_m: expected a number > 0"),
        ({"homing_heading_weight": -0.1}, r"homing_heading_weight: expected a finite number"),
        ({"homing_terminal_weight": 0.5}, r"homing_terminal_weight: expected a finite number"),
        ({"homing_terminal_weight": float("inf")}, "homing_terminal_weight"),
        ({"min_separation_m": -1.0}, "min_separation_m"),
        ({"safety_radius_m": 0.5}, "safety_radius_m: expected more than min_separation_m"),
        ({"max_neighbours": 0}, "max_neighbours"),
        ({"consistency_m": -0.1}, "consistency_m"),
        ({"consistency_m": float("nan")}, "consistency_m"),
        ({"consistency_samples": 0}, "consistency_samples"),
    ],
)
def test_bad_settings_are_rejected(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ArgumentError, match=message):
        MpcSettings(**kwargs)


@pytest.mark.parametrize("horizon", [1, 2, 3, 8, 12])
def test_other_horizons(horizon: int) -> None:
    settings = MpcSettings(horizon=horizon)
    ctrl = DmpcController(settings)
    lead = np.tile(CRUISE, (horizon, 1))
    res = ctrl.step(D_BAR + [0.5, 0.5, 0.1], CRUISE, lead, lead, 1, D_BAR)
    assert res.profile.shape == (horizon, 3)
    assert settings.limits.violation(res.profile, CRUISE) <= 1e-12


def test_every_neighbour_the_final_plan_comes_near_is_constrained() -> None:
    """Neighbours are screened on the initial guess, but the solution may move into a
    path that the guess passed beyond the safety radius (a homing vehicle cutting across
    a slower one: 0.32 m apart in a random schedule). Every path the final plan comes
    within the safety radius of is constrained (up to ``max_neighbours``)."""
    from fleet_agents.control.mpc import initial_guess
    from fleet_agents.control.prediction import own_positions

    settings = MpcSettings()
    lim = settings.limits
    rng = np.random.default_rng(11)
    ctrl = DmpcController(settings)
    late = 0
    for inst in random_instances(5, 150, settings.horizon, lim):
        guess = initial_guess(inst.own_profile, inst.u_prev, lim.lower, lim.upper, lim.rate)
        own = own_positions(guess)[0]
        paths = []
        for _ in range(int(rng.integers(1, 4))):  # just outside the radius of the guess
            meet = int(rng.integers(1, settings.horizon))
            angle = rng.uniform(-np.pi, np.pi)
            miss = rng.uniform(1.55, 2.3) * np.array([np.cos(angle), np.sin(angle)])
            heading = rng.uniform(-np.pi, np.pi)
            velocity = rng.uniform(0.0, 0.3) * np.array([np.cos(heading), np.sin(heading)])
            path = own[meet] + miss + (np.arange(settings.horizon)[:, None] - meet) * velocity
            if np.sqrt(((own - path) ** 2).sum(axis=1)).min() >= settings.safety_radius_m:
                paths.append(path)
        res = ctrl.step(*inst.args(), neighbours=paths)
        plan = own_positions(res.profile)[0]
        close = [
            q
            for q in paths
            if np.sqrt(((plan - q) ** 2).sum(axis=1)).min() < settings.safety_radius_m
        ]
        late += bool(close)
        assert res.neighbours >= min(len(close), settings.max_neighbours), inst
    assert late >= 10  # the case is exercised: plans that moved into a path left out


def _overtake(
    settings: MpcSettings,
    samples: int = 80,
    offset: float = 0.3,
    slow_speed: float = 0.2,
    side: float = -1.0,
) -> tuple[float, bool]:
    """A follower 18 m behind its slot (homing) overtakes a slower vehicle cruising in its
    way, ``offset`` to one side of its line at ``slow_speed``; the slow one's path is
    known exactly. The slot is 2 m behind the leader and 1 m to one side (``side``: -1,
    its left). Returns (closest approach, homing at it)."""
    leader = np.zeros(3)
    cruise = np.array([0.3, 0.0, 0.0])
    lead_profile = np.tile(cruise, (P, 1))
    slow_u = np.array([slow_speed, 0.0, 0.0])
    slow = np.array([-10.0, 1.0 + offset, 0.0])
    me = np.array([-20.0, 1.0, 0.0])
    target = np.array([2.0, side, 0.0])
    ctrl = DmpcController(settings)
    u_prev, own = cruise, None
    closest, homing_there = np.inf, False
    for _ in range(samples):
        seen = [_frame(me, _path(slow, np.tile(slow_u, (P, 1))))]
        res = ctrl.step(
            relative_displacement(leader, me), u_prev, own, lead_profile, 1, target, seen
        )
        u_prev, own = res.u, res.profile
        me, slow, leader = (
            vehicle_step(me, res.u),
            vehicle_step(slow, slow_u),
            vehicle_step(leader, cruise),
        )
        gap = float(np.hypot(*(me[:2] - slow[:2])))
        if gap < closest:
            closest, homing_there = gap, res.homing
    return closest, homing_there


def test_a_homing_vehicle_gives_a_wider_berth() -> None:
    """Far from its slot a vehicle replans its path by 0.4-0.8 m a sample 3-4 samples
    ahead (random schedule 173: a homing V11 passing V9 came to 0.90 m with 1.1 m kept
    between predicted paths); it keeps ``homing_margin_m`` more while homing. Overtaking
    a slow vehicle on its way home, it passes 1.17 m off without the margin and 1.49 m off
    with it, and is homing as it passes."""
    plain, homing = _overtake(MpcSettings(homing_margin_m=0.0))
    assert homing
    assert 1.1 - 0.02 <= plain < 1.3
    wide, homing = _overtake(MpcSettings())
    assert homing
    assert wide >= 1.0 + 0.1 + 0.3 - 0.02


@pytest.mark.parametrize("side", [-1.0, 1.0])
@pytest.mark.parametrize("slow_speed", [0.2, 0.25])
@pytest.mark.parametrize("offset", [-0.6, -0.3, 0.0, 0.3, 0.6])
def test_a_homing_vehicle_overtaking_keeps_the_wider_berth(
    offset: float, slow_speed: float, side: float
) -> None:
    """The class of the overtaking above: the slow vehicle on either side of the line or
    on it, two speeds, the slot on either side. Planning with the weight on the horizon's
    end while passing, two of these 20 came to 1.352 and 1.379 m (at a weight of 20, one
    to 1.362 m); passing, a homing vehicle plans without it: 1.410 m at the least."""
    gap, homing = _overtake(MpcSettings(), 90, offset, slow_speed, side)
    assert homing
    assert gap >= 1.0 + 0.1 + 0.3 - 0.02
