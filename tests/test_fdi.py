"""Local FDI: detection and isolation delays, no false alarms, reconfiguration, escape."""

from __future__ import annotations

import numpy as np
import pytest

from fleet_agents.control.kinematics import vehicle_step, wrap_angle
from fleet_agents.health.fdi import FaultDetector, FdiSettings
from fleet_agents.wire.messages import FaultStatus

NOISE = np.array([0.05, 0.05, 0.01])


def _fly(
    samples: int,
    *,
    actuator: tuple[int, int, float] | None = None,
    compass: tuple[int, float] | None = None,
    recoverable: bool = False,
    seed: int = 0,
    wander: bool = False,
    stopped: tuple[int, int] | None = None,
    command: tuple[float, float, float] = (0.3, 0.0, 0.01),
) -> list:
    """Fly ``samples`` samples and return the FDI's verdicts. ``actuator``: (sample,
    channel, error) added to what that actuator does from then on (until the backup
    takes over, if ``recoverable``); ``compass``: (sample, bias) of the primary compass.
    The commands are steady (``command``), or with ``wander`` a random walk inside the
    bounds (speed, sway and turn); ``stopped``: (from, to) samples the node was stopped
    (the FDI is not fed), after which it restarts the FDI, as the node does."""
    rng = np.random.default_rng(seed)
    commands = np.random.default_rng(seed + 1000)
    fdi = FaultDetector(NOISE, FdiSettings())
    q = np.zeros(3)
    u = np.array(command, dtype=np.float64)
    applied = u  # the input from the sample before to this one
    verdicts = []
    spare = False  # the backup actuator took over (for good)
    for k in range(samples):
        if stopped is not None and k == stopped[1]:
            fdi.restart()
        meas = q + rng.normal(size=3) * NOISE
        comp_b = float(wrap_angle(q[2] + rng.normal() * NOISE[2]))
        comp_a = float(meas[2]) + (compass[1] if compass is not None and k >= compass[0] else 0)
        asleep = stopped is not None and stopped[0] <= k < stopped[1]
        v = None if asleep else fdi.update(k, meas[:2], comp_a, comp_b, applied, recoverable)
        if v is not None:
            verdicts.append(v)
            spare = spare or (v.status == FaultStatus.RECONFIGURED and v.where in "vsw")
        applied = u.copy()
        actual = u.copy()
        if actuator is not None and k >= actuator[0] and not spare:
            actual[actuator[1]] += actuator[2]
        q = vehicle_step(q, actual)
        if wander:
            step = commands.normal(size=3) * [0.03, 0.02, 0.02]
            u = np.clip(u + step, [0.1, -0.2, -0.15], [0.5, 0.2, 0.15])
    return verdicts


def _run(
    samples: int,
    fault_at: int | None,
    channel: int = 2,
    value: float = 0.06,
    compass_bias: float = 0.0,
    recoverable: bool = False,
    seed: int = 0,
    wander: bool = False,
) -> list:
    """One fault at ``fault_at``: of the primary compass if ``compass_bias``, else of
    actuator ``channel``."""
    at = fault_at if fault_at is not None else samples
    return _fly(
        samples,
        actuator=(at, channel, value) if not compass_bias else None,
        compass=(at, compass_bias) if compass_bias else None,
        recoverable=recoverable,
        seed=seed,
        wander=wander,
    )


@pytest.mark.parametrize("wander", [False, True])
@pytest.mark.parametrize("seed", range(5))
def test_no_false_alarm_in_2000_healthy_samples(seed: int, wander: bool) -> None:
    assert _run(2000, None, seed=seed, wander=wander) == []


@pytest.mark.parametrize("wander", [False, True])
@pytest.mark.parametrize(
    ("channel", "value", "name"),
    [(0, -0.15, "v"), (1, 0.12, "s"), (2, 0.06, "w"), (2, -0.04, "w")],
)
def test_actuator_fault_is_isolated_within_the_window(
    channel: int, value: float, name: str, wander: bool
) -> None:
    verdicts = _run(40, 10, channel=channel, value=value, wander=wander)
    first = verdicts[0]
    assert first.status == FaultStatus.ACTUATOR_FAULT
    assert first.where == name
    assert 10 <= first.sample <= 10 + FdiSettings().window
    assert verdicts[-1].status == FaultStatus.ESCAPING  # unrecoverable
    assert verdicts[-1].sample == first.sample + FdiSettings().escape_after


def test_recoverable_actuator_fault_is_reconfigured() -> None:
    verdicts = _run(40, 10, recoverable=True)
    assert [v.status for v in verdicts] == [FaultStatus.ACTUATOR_FAULT, FaultStatus.RECONFIGURED]


@pytest.mark.parametrize("bias", [0.3, -0.63, 1.5])
@pytest.mark.parametrize("seed", range(3))
def test_compass_fault_is_isolated_and_the_backup_compass_takes_over(
    bias: float, seed: int
) -> None:
    """And nothing else is found after it: the residuals after the switch are taken
    against the backup's readings (against the primary's last one, the bias looked
    like one sample's turn and was isolated as a yaw actuator fault, found in a random
    schedule, seed 2011)."""
    verdicts = _run(120, 10, compass_bias=bias, recoverable=True, seed=seed)
    assert [(v.status, v.sample, v.where) for v in verdicts] == [
        (FaultStatus.SENSOR_FAULT, 10, "compass"),
        (FaultStatus.RECONFIGURED, 12, "compass"),
    ]


@pytest.mark.parametrize("wander", [False, True])
@pytest.mark.parametrize("bias", [0.03, 0.04, 0.05, -0.05, 0.06, 0.08, -0.3])
@pytest.mark.parametrize("seed", range(8))
def test_a_compass_bias_is_blamed_on_the_biased_compass_or_on_nothing(
    bias: float, seed: int, wander: bool
) -> None:
    """A bias of 2-4 σ of the two compasses' disagreement is often found late, when the
    primary's previous reading already carries it: judged against that reading, the
    healthy backup looked wrong (found 5 times in 120 samples at 0.05 rad, dozens at
    0.06), and the bias's onset, one sample's turn in the primary alone, looked like a
    yaw actuator fault. Whatever is found must be the primary compass, once; from
    0.05 rad (3.5 σ) on it is found."""
    verdicts = _run(240, 10, compass_bias=bias, recoverable=True, seed=seed, wander=wander)
    found = [(v.status, v.where) for v in verdicts]
    isolated = [(FaultStatus.SENSOR_FAULT, "compass"), (FaultStatus.RECONFIGURED, "compass")]
    assert found == isolated or (found == [] and abs(bias) < 0.05), found


_COMPASS_ISOLATED = [(FaultStatus.SENSOR_FAULT, "compass"), (FaultStatus.RECONFIGURED, "compass")]


@pytest.mark.parametrize("bias", [0.03, 0.04])
@pytest.mark.parametrize("seed", range(8))
def test_a_bias_within_the_noise_is_never_blamed_on_the_backup_over_a_long_run(
    bias: float, seed: int
) -> None:
    """Over 1500 samples the disagreement test fires many times on a 2-3 σ bias; a
    spurious shift of the disagreement taken for its onset would make the blame a coin
    toss. It is the primary or nothing."""
    found = [
        (v.status, v.where) for v in _fly(1500, compass=(10, bias), recoverable=True, seed=seed)
    ]
    assert found in ([], _COMPASS_ISOLATED), found


@pytest.mark.parametrize(("yaw", "bias"), [(-0.06, 0.3), (0.1, -0.3), (0.06, -0.1)])
@pytest.mark.parametrize("seed", range(4))
def test_a_compass_bias_after_a_yaw_actuator_fault_is_the_compass(
    yaw: float, bias: float, seed: int
) -> None:
    """Before the backup actuator took over, the turns made were not the turns
    commanded: both compasses drift alike against them, which must not hide which one
    jumped (the history restarts at an actuator fault)."""
    verdicts = _fly(90, actuator=(10, 2, yaw), compass=(30, bias), recoverable=True, seed=seed)
    assert [(v.status, v.where) for v in verdicts] == [
        (FaultStatus.ACTUATOR_FAULT, "w"),
        (FaultStatus.RECONFIGURED, "w"),
        *_COMPASS_ISOLATED,
    ]


@pytest.mark.parametrize(("yaw", "bias"), [(0.01, -0.1), (-0.01, 0.3), (0.005, -0.3)])
@pytest.mark.parametrize("seed", range(4))
def test_a_compass_bias_beside_a_yaw_error_too_small_to_find_is_the_compass(
    yaw: float, bias: float, seed: int
) -> None:
    """A yaw error of 0.005-0.01 rad per sample (a window score of 1-3) drifts both
    compasses against the commanded turns; the onset is judged over a few samples, where
    the drift is small. (On the backup compass alone, the yaw error itself may be found
    later: it is real.)"""
    verdicts = _fly(90, actuator=(0, 2, yaw), compass=(30, bias), recoverable=True, seed=seed)
    found = [(v.status, v.where) for v in verdicts]
    assert found[:2] == _COMPASS_ISOLATED, found
    assert all(where == "w" for _, where in found[2:]), found


@pytest.mark.parametrize("wander", [False, True])
@pytest.mark.parametrize("bias", [0.1, 0.3, -1.5])
@pytest.mark.parametrize("seed", range(4))
def test_a_bias_that_began_while_stopped_is_found_by_the_track(
    bias: float, seed: int, wander: bool
) -> None:
    """The bias began while the node was stopped: after the restart the history holds
    no onset, so the fixes decide; until they can, nothing is blamed, and meanwhile the
    biased frame is not taken for a sway or speed actuator fault (before, the backup
    was blamed at once)."""
    verdicts = _fly(
        150,
        compass=(30, bias),
        recoverable=True,
        seed=seed,
        stopped=(25, 40),
        command=(0.3, 0.0, 0.05),
        wander=wander,
    )
    assert [(v.status, v.where) for v in verdicts] == _COMPASS_ISOLATED, verdicts
    assert verdicts[0].sample >= 40


@pytest.mark.parametrize("bias", [0.3, -1.5])
def test_a_vehicle_that_does_not_move_makes_no_guess(bias: float) -> None:
    """Stopped, with the bias older than the history, nothing tells the compasses
    apart: no verdict (before, the backup was blamed)."""
    verdicts = _fly(120, compass=(5, bias), recoverable=True, stopped=(3, 10), command=(0, 0, 0))
    assert verdicts == []
