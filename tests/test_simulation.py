"""Closed loop of a whole formation (in process): the paper's section-5 setting."""

from __future__ import annotations

import numpy as np
import pytest

from fleet_agents.control.kinematics import relative_displacement
from fleet_agents.control.params import MpcSettings
from fleet_agents.formation.shapes import place_formation, wedge
from fleet_agents.mission.paths import (
    lawnmower_path,
    random_path,
    straight_path,
    waypoint_path,
)
from fleet_agents.simulation import simulate_formation


def _paper_run(seed: int = 1) -> tuple:
    settings = MpcSettings()
    ref = random_path(150, np.random.default_rng(seed))
    return settings, simulate_formation(wedge(5), ref, settings=settings, seed=seed)


def test_paper_scenario_converges_and_never_violates_a_constraint() -> None:
    settings, run = _paper_run()
    err = run.position_error()
    assert err[0].max() > 0.5  # it starts displaced
    assert err[20:].max() < 0.5  # converged by sample 20, and stays bounded after
    assert np.sqrt((err[50:] ** 2).mean()) < 0.2
    assert run.constraint_violation(settings) <= 1e-12
    assert (run.statuses != "qp_failed").all()


def test_same_seed_same_run_other_seed_other_run() -> None:
    _, a = _paper_run(3)
    _, b = _paper_run(3)
    _, c = _paper_run(4)
    np.testing.assert_array_equal(a.true_poses, b.true_poses)
    np.testing.assert_array_equal(a.measured_poses, b.measured_poses)
    assert not np.array_equal(a.true_poses, c.true_poses)


def test_place_formation_realizes_every_desired_displacement() -> None:
    shape = wedge(7, along=3.0, across=1.5)
    v0 = np.array([10.0, -4.0, 0.7])
    poses = place_formation(shape, v0)
    for slot in range(1, 8):
        parent = shape.parent(slot)
        leader = v0 if parent == 0 else poses[parent - 1]
        np.testing.assert_allclose(
            relative_displacement(leader, poses[slot - 1]), shape.offset(slot), atol=1e-12
        )


def test_wedge_shape() -> None:
    shape = wedge(5, along=2.0, across=1.0)
    assert shape.parents == (0, 1, 1, 2, 3)
    np.testing.assert_array_equal(shape.offset(2), [2.0, -1.0, 0.0])  # left column
    np.testing.assert_array_equal(shape.offset(3), [2.0, 1.0, 0.0])  # right column
    assert shape.children(1) == [2, 3]


@pytest.mark.parametrize(
    "reference",
    [
        straight_path(200),
        lawnmower_path(200, leg_length=20.0),
        waypoint_path(200, [(20.0, 10.0), (40.0, -5.0)], np.zeros(3)),
    ],
    ids=["straight", "lawnmower", "waypoints"],
)
def test_other_reference_paths_are_followed(reference: np.ndarray) -> None:
    """Turns of 0.03 rad/sample at 0.3 m/sample (radius 10 m) ask the inner column of a
    ±4 m wedge for less than v_min = 0.2 m/sample, so errors grow in turns: bounded by
    1 m, and small on average."""
    settings = MpcSettings()
    run = simulate_formation(wedge(5), reference, settings=settings, seed=2)
    err = run.position_error()[60:]
    assert err.max() < 1.0
    assert np.sqrt((err**2).mean()) < 0.3
    assert run.constraint_violation(settings) <= 1e-12


def test_a_broadcast_from_ahead_of_the_clock_is_taken_as_fresh() -> None:
    """Realtime: a late vehicle may hear its leader's broadcast of a later sample."""
    from fleet_agents.control.brain import Broadcast, VehicleBrain

    settings = MpcSettings()
    brain = VehicleBrain(2, settings, np.array([0.3, 0.0, 0.0]))
    leader = Broadcast(1, 13, np.array([2.0, 0.0, 0.0]), np.tile([0.3, 0.0, 0.0], (5, 1)))
    res = brain.step(10, np.zeros(3), leader, np.array([2.0, 0.0, 0.0]))
    assert res.status.value in ("converged", "iteration_limit")
    assert settings.limits.violation(res.profile, np.array([0.3, 0.0, 0.0])) <= 1e-12
