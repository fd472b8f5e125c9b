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
) -> list:
    rng = np.random.default_rng(seed)
    fdi = FaultDetector(NOISE, FdiSettings())
    q = np.zeros(3)
    u = np.array([0.3, 0.0, 0.01])
    verdicts = []
    for k in range(samples):
        meas = q + rng.normal(size=3) * NOISE
        comp_b = float(wrap_angle(q[2] + rng.normal() * NOISE[2]))
        comp_a = float(meas[2]) + (compass_bias if fault_at is not None and k >= fault_at else 0)
        v = fdi.update(k, meas[:2], comp_a, comp_b, u, recoverable)
        if v is not None:
            verdicts.append(v)
        actual = u.copy()
        healthy = recoverable and fdi.status == FaultStatus.RECONFIGURED
        if fault_at is not None and k >= fault_at and compass_bias == 0.0 and not healthy:
            actual[channel] += value
        q = vehicle_step(q, actual)
    return verdicts


@pytest.mark.parametrize("seed", range(5))
def test_no_false_alarm_in_2000_healthy_samples(seed: int) -> None:
    assert _run(2000, None, seed=seed) == []


@pytest.mark.parametrize(
    ("channel", "value", "name"), [(0, -0.15, "v"), (1, 0.12, "s"), (2, 0.06, "w")]
)
def test_actuator_fault_is_isolated_within_the_window(
    channel: int, value: float, name: str
) -> None:
    verdicts = _run(40, 10, channel=channel, value=value)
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
