"""Kinematics (2) and the formation vector model (3)-(4)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fleet_agents.control.kinematics import (
    formation_step,
    relative_displacement,
    rotation,
    rotation_inverse,
    vehicle_step,
    wrap_angle,
)


def test_rotation_is_orthonormal_and_inverse() -> None:
    for alpha in np.linspace(-4, 4, 17):
        t = rotation(alpha)
        np.testing.assert_allclose(t @ t.T, np.eye(3), atol=1e-15)
        np.testing.assert_allclose(t @ rotation_inverse(alpha), np.eye(3), atol=1e-15)


def test_vehicle_step_moves_along_heading_and_sideways_to_the_left() -> None:
    q = np.array([1.0, 2.0, math.pi / 2])  # facing +y
    np.testing.assert_allclose(
        vehicle_step(q, np.array([0.5, 0.0, 0.0])), [1.0, 2.5, math.pi / 2], atol=1e-15
    )
    # sway is to the vehicle's left: facing +y, left is -x
    np.testing.assert_allclose(
        vehicle_step(q, np.array([0.0, 0.1, 0.0])), [0.9, 2.0, math.pi / 2], atol=1e-15
    )


def test_relative_displacement_of_leader_ahead_and_to_the_right() -> None:
    follower = np.array([0.0, 0.0, 0.0])
    leader = np.array([2.0, -1.0, 0.3])
    np.testing.assert_allclose(relative_displacement(leader, follower), [2.0, -1.0, 0.3])


@pytest.mark.parametrize("seed", range(20))
def test_formation_model_equals_two_vehicles_moved_by_kinematics(seed: int) -> None:
    """Eq. (3)-(4) is exact for the kinematics (2), including the heading term."""
    rng = np.random.default_rng(seed)
    qi = rng.normal(size=3) * [5, 5, 3]
    qj = rng.normal(size=3) * [5, 5, 3]
    d = relative_displacement(qj, qi)
    for _ in range(10):
        ui, uj = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3
        d = formation_step(d, ui, uj)
        qi, qj = vehicle_step(qi, ui), vehicle_step(qj, uj)
    expected = relative_displacement(qj, qi)
    np.testing.assert_allclose(d[:2], expected[:2], atol=1e-12)
    assert wrap_angle(d[2] - expected[2]) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    ("angle", "wrapped"),
    [
        (0.0, 0.0),
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (math.pi + 0.1, -math.pi + 0.1),
        (-0.5, -0.5),
        (7.0, 7.0 - 2 * math.pi),
    ],
)
def test_wrap_angle_range(angle: float, wrapped: float) -> None:
    assert wrap_angle(angle) == pytest.approx(wrapped, abs=1e-12)
