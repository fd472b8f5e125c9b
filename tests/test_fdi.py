"""Local FDI: detection and isolation delays, no false alarms, reconfiguration, escape."""

from __future__ import annotations

import numpy as np
import pytest

from fleet_agents.control.kinematics import vehicle_step, wrap_angle
from fleet_agents.health.fdi import FaultDetector, FdiSettings
from fleet_agents.wire.messages import FaultStatus

NOISE = np.array([0.05, 0.05, 0.01])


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
    """Fly ``samples`` samples and return the FDI's verdicts. The commands are a steady
    turn, or with ``wander`` a random walk inside the bounds (speed, sway and turn)."""
    rng = np.random.default_rng(seed)
    commands = np.random.default_rng(seed + 1000)
    fdi = FaultDetector(NOISE, FdiSettings())
    q = np.zeros(3)
    u = np.array([0.3, 0.0, 0.01])
    applied = u  # the input from the sample before to this one
    verdicts = []
    for k in range(samples):
        meas = q + rng.normal(size=3) * NOISE
        comp_b = float(wrap_angle(q[2] + rng.normal() * NOISE[2]))
        comp_a = float(meas[2]) + (compass_bias if fault_at is not None and k >= fault_at else 0)
        v = fdi.update(k, meas[:2], comp_a, comp_b, applied, recoverable)
        if v is not None:
            verdicts.append(v)
        applied = u.copy()
        actual = u.copy()
        healthy = recoverable and fdi.status == FaultStatus.RECONFIGURED
        if fault_at is not None and k >= fault_at and compass_bias == 0.0 and not healthy:
            actual[channel] += value
        q = vehicle_step(q, actual)
        if wander:
            step = commands.normal(size=3) * [0.03, 0.02, 0.02]
            u = np.clip(u + step, [0.1, -0.2, -0.15], [0.5, 0.2, 0.15])
    return verdicts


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
