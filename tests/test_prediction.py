"""Horizon prediction (5), interaction prediction (8), cost (6)-(7), exact Jacobians."""

from __future__ import annotations

import numpy as np
import pytest

from fleet_agents.control.kinematics import formation_step, vehicle_step
from fleet_agents.control.params import MpcSettings, MpcWeights
from fleet_agents.control.prediction import (
    HorizonModel,
    leader_inputs,
    own_positions,
    predict_displacements,
)
from orchestrator.bench.reference_solver import reference_cost


def _random_problem(seed: int, p: int = 5) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    return (
        rng.normal(size=3) * [3, 3, 1],
        rng.normal(size=(p, 3)) * 0.3,
        rng.normal(size=(p, 3)) * 0.3,
        rng.normal(size=3) * [3, 3, 1],
    )


@pytest.mark.parametrize("seed", range(10))
def test_closed_form_prediction_equals_formation_model_iterated(seed: int) -> None:
    d0, u, uj, _ = _random_problem(seed, p=8)
    pred = predict_displacements(d0, u, uj)
    d = d0.copy()
    np.testing.assert_allclose(pred[0], d0)
    for h in range(8):
        d = formation_step(d, u[h], uj[h])
        np.testing.assert_allclose(pred[h + 1], d, atol=1e-12)


@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("horizon", [1, 5, 9])
@pytest.mark.parametrize(
    ("terminal", "slot_frame"),
    [(1.0, False), (50.0, False), (1.0, True), (50.0, True)],
    ids=["method", "homing-terminal", "slot-frame", "slot-frame-terminal"],
)
def test_residual_jacobian_matches_central_differences(
    seed: int, horizon: int, terminal: float, slot_frame: bool
) -> None:
    d0, u, uj, d_bar = _random_problem(seed, p=horizon)
    model = HorizonModel(horizon, MpcWeights(), terminal_weight=terminal, slot_frame=slot_frame)
    lin = model.linearize(u, d0, uj, d_bar)
    flat = u.reshape(-1)
    h = 1e-6
    numeric = np.zeros_like(lin.jacobian)
    for c in range(flat.size):
        e = np.zeros_like(flat)
        e[c] = h
        plus = model.linearize((flat + e).reshape(u.shape), d0, uj, d_bar).residuals
        minus = model.linearize((flat - e).reshape(u.shape), d0, uj, d_bar).residuals
        numeric[:, c] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(lin.jacobian, numeric, atol=1e-7, rtol=1e-6)
    # the residuals themselves square to the tracking part of (7)
    assert lin.residuals @ lin.residuals == pytest.approx(
        model.tracking_cost(lin.displacements.tolist(), d_bar.tolist()), rel=1e-12
    )


def test_displacement_jacobian_is_zero_on_future_inputs() -> None:
    d0, u, uj, _ = _random_problem(3)
    _, jac = HorizonModel(5, MpcWeights()).displacement_jacobian(u, d0, uj)
    for h in range(1, 6):
        assert np.all(jac[h - 1, :, h:, :] == 0.0)  # d_h does not depend on u_m, m >= h
        np.testing.assert_array_equal(jac[h - 1, 2, :h, 2], -1.0)  # ∂θ_h/∂w_m = -1


@pytest.mark.parametrize(
    ("age", "rows"),
    [
        (0, [0, 1, 2, 3, 4]),
        (1, [1, 2, 3, 4, 4]),
        (2, [2, 3, 4, 4, 4]),
        (4, [4, 4, 4, 4, 4]),
        (9, [4, 4, 4, 4, 4]),
    ],
)
def test_interaction_prediction_shifts_and_holds_the_last_sample(age: int, rows: list[int]) -> None:
    profile = np.arange(15, dtype=float).reshape(5, 3)
    np.testing.assert_array_equal(leader_inputs(profile, age), profile[rows])


@pytest.mark.parametrize("seed", range(10))
def test_cost_equals_term_by_term_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    settings = MpcSettings()
    d0, u, lead, d_bar = _random_problem(seed)
    u_prev, own = rng.normal(size=3) * 0.2, rng.normal(size=(5, 3)) * 0.2
    age = int(rng.integers(0, 5))
    model = HorizonModel(5, settings.weights)
    ours = model.cost_array(u, d0, leader_inputs(lead, age), d_bar, u_prev, own)
    ref = reference_cost(u, d0, u_prev, own, lead, age, d_bar, settings)
    assert ours == pytest.approx(ref, rel=1e-12)


@pytest.mark.parametrize("seed", range(10))
def test_in_the_slot_frame_the_position_error_is_the_distance_to_the_slot(seed: int) -> None:
    """With x and y weighed alike, the slot frame's position terms are ρ times the
    squared distance from the vehicle to its slot, whatever the vehicle's heading: the
    vehicle turned in place (the leader's displacement rotated in its frame, the
    relative heading changed by as much) keeps them; in the vehicle's frame they change.
    At the slot's heading both frames agree."""
    rng = np.random.default_rng(seed)
    alike = MpcWeights(rho_x=10.0, rho_y=10.0, rho_theta=0.0)
    slot = HorizonModel(1, alike, slot_frame=True)
    plain = HorizonModel(1, alike)
    d_bar = [float(rng.normal() * 3), float(rng.normal() * 3), float(rng.normal() * 0.3)]
    x, y = rng.normal(size=2) * 4
    # the vehicle at the origin heading 0, the leader at (x, y) heading d_bar[2] + turn:
    # the slot is at -R(-θ̄)d̄ in the leader's frame; its distance from the vehicle
    costs = []
    for turn in (0.0, 0.7, -1.9, 3.0):
        c, s = np.cos(turn), np.sin(turn)
        # the vehicle turned by -turn in place: the leader's position rotates by +turn
        d = [[0.0, 0.0, 0.0], [c * x - s * y, s * x + c * y, d_bar[2] + turn]]
        costs.append((slot.tracking_cost(d, d_bar), plain.tracking_cost(d, d_bar)))
    (at_slot_heading, plain_there), *turned = costs
    assert at_slot_heading == pytest.approx(plain_there, rel=1e-12)
    for in_slot_frame, in_vehicle_frame in turned:
        assert in_slot_frame == pytest.approx(at_slot_heading, rel=1e-9, abs=1e-12)
        assert in_vehicle_frame != pytest.approx(at_slot_heading, rel=1e-3)


@pytest.mark.parametrize("seed", range(4))
def test_a_terminal_weight_weighs_the_last_position_error_alone(seed: int) -> None:
    """``terminal_weight`` K adds (K - 1) times the last sample's position terms of (6)
    to the cost, and nothing else: not its heading term, not the other samples."""
    rng = np.random.default_rng(seed)
    w = MpcWeights()
    d0, u, lead, d_bar = _random_problem(seed)
    u_prev, own = rng.normal(size=3) * 0.2, rng.normal(size=(5, 3)) * 0.2
    plain = HorizonModel(5, w)
    heavy = HorizonModel(5, w, terminal_weight=50.0)
    last = predict_displacements(d0, u, lead)[-1] - d_bar
    extra = 49.0 * (w.rho_x * last[0] ** 2 + w.rho_y * last[1] ** 2)
    assert heavy.cost_array(u, d0, lead, d_bar, u_prev, own) == pytest.approx(
        plain.cost_array(u, d0, lead, d_bar, u_prev, own) + extra, rel=1e-12
    )


@pytest.mark.parametrize("seed", range(6))
def test_the_inner_loops_forms_are_the_public_ones_value_for_value(seed: int) -> None:
    """The controller's list-based calls (cost with its prediction, residuals with their
    Jacobian) give exactly what ``cost``, ``predict_displacements`` and ``linearize``
    give: same floats, not merely close."""
    rng = np.random.default_rng(seed)
    d0, u, lead, d_bar = _random_problem(seed)
    u_prev, own = rng.normal(size=3) * 0.2, rng.normal(size=(5, 3)) * 0.2
    model = HorizonModel(5, MpcSettings().weights)
    lists = (d0.tolist(), lead.tolist(), d_bar.tolist(), u_prev.tolist(), own.tolist())
    cost, pred = model.cost_and_prediction(u.tolist(), *lists)
    assert cost == model.cost_array(u, d0, lead, d_bar, u_prev, own)
    assert np.array_equal(np.array(pred), predict_displacements(d0, u, lead))
    residuals, jac = model.residuals_and_jacobian(u.tolist(), *lists[:3])
    lin = model.linearize(u, d0, lead, d_bar)
    assert np.array_equal(residuals, lin.residuals)
    assert np.array_equal(jac, lin.jacobian)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("horizon", [1, 5, 9])
def test_own_positions_are_the_kinematics_iterated_with_an_exact_jacobian(
    seed: int, horizon: int
) -> None:
    """The positions the separation constraints use: (2) iterated from the origin of the
    follower's frame, and their closed-form Jacobian against central differences."""
    _, u, _, _ = _random_problem(seed, p=horizon)
    pos, jac = own_positions(u)
    q = np.zeros(3)
    for h in range(horizon):
        q = vehicle_step(q, u[h])
        np.testing.assert_allclose(pos[h], q[:2], atol=1e-12)
    flat = u.reshape(-1)
    step = 1e-6
    for c in range(flat.size):
        e = np.zeros_like(flat)
        e[c] = step
        plus = own_positions((flat + e).reshape(u.shape))[0]
        minus = own_positions((flat - e).reshape(u.shape))[0]
        np.testing.assert_allclose(jac[:, :, c], (plus - minus) / (2 * step), atol=1e-8)
