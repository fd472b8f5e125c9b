"""The simulated plant of one glider: its true pose, its sensors and its hardware faults.

This is what the engines drive and the vehicle's decision code never sees: the truth
(kinematics (2) from the true pose), the seeded sensors (a Gaussian pose fix and two
compasses) and the hardware faults injected from the config (``faults:``): an actuator
stuck or biased, a biased primary compass, a modem dead, mute or deaf. A fault with
``recoverable: true`` has a working backup: the plant reports it (the hardware's own
redundancy, which the vehicle's FDI asks about), and once the vehicle has reconfigured
(:attr:`Command.backup`) the backup actuator does what was commanded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.config import FaultSpec, RunConfig
from fleet_agents.control.brain import STREAM_SENSOR, STREAM_SENSOR_B, seed_stream
from fleet_agents.control.kinematics import wrap_angle
from fleet_agents.simulation import SimulatedGlider, initial_poses

__all__ = ["PLANT_FAULTS", "GliderPlant", "Measurement"]

PLANT_FAULTS = ("actuator", "compass", "modem")
"""The fault kinds that are hardware (the others, ``kill`` and ``stop``, are the engines')."""


@dataclass(frozen=True)
class Measurement:
    """What a vehicle's own instruments report at one sample.

    ``position`` (2,) is the navigation fix (m); ``compass_a`` and ``compass_b`` the
    two compasses (rad); ``redundant`` whether the hardware has a working backup for
    whatever has failed (True when nothing has).
    """

    position: FloatArray
    compass_a: float
    compass_b: float
    redundant: bool


class GliderPlant:
    """Vehicle ``vehicle``'s glider in the run ``config`` (start pose from the run seed)."""

    def __init__(self, config: RunConfig, vehicle: int, u_init: FloatArray) -> None:
        seed = config.run.seed
        poses = initial_poses(
            config.fleet.shape_for(),
            np.asarray(config.fleet.v0_start),
            seed,
            np.asarray(config.fleet.initial_error_std),
            config.controller.min_separation_m,
        )
        self.noise_std = np.asarray(config.sensors.noise_std, dtype=np.float64)
        self.glider = SimulatedGlider(
            poses[vehicle - 1], self.noise_std, seed_stream(seed, STREAM_SENSOR, vehicle)
        )
        self._compass_b = seed_stream(seed, STREAM_SENSOR_B, vehicle)
        self.faults = [f for f in config.faults if f.vehicle == vehicle and f.kind in PLANT_FAULTS]
        self.last_input = np.asarray(u_init, dtype=np.float64).copy()

    @property
    def pose(self) -> FloatArray:
        """The true pose (3,) (heading accumulated, not wrapped)."""
        return self.glider.pose

    @property
    def position(self) -> tuple[float, float]:
        """The true (x, y) (m): where the modem physically is."""
        return (float(self.glider.pose[0]), float(self.glider.pose[1]))

    def active(self, kind: str, k: int) -> list[FaultSpec]:
        return [
            f
            for f in self.faults
            if f.kind == kind
            and f.at_sample <= k
            and (f.duration is None or k < f.at_sample + f.duration)
        ]

    def transmits(self, k: int) -> bool:
        """Whether the modem's transmitter works at sample ``k`` (not dead, not mute)."""
        return all(f.mode == "deaf" for f in self.active("modem", k))

    def receives(self, k: int) -> bool:
        """Whether the modem's receiver works at sample ``k`` (not dead, not deaf)."""
        return all(f.mode == "mute" for f in self.active("modem", k))

    def injected(self, k: int) -> list[str]:
        """A description of every fault that starts at ``k`` (for the event log)."""
        return [
            f"{f.kind} {f.channel if f.kind == 'actuator' else ''} {f.mode} {f.value} "
            f"recoverable={f.recoverable}"
            for f in self.faults
            if f.at_sample == k
        ]

    def measure(self, k: int) -> Measurement:
        """Read the instruments (draws the sensor noise of sample ``k``)."""
        fix = self.glider.measure()
        true_heading = float(self.glider.pose[2])
        compass_b = float(wrap_angle(true_heading + self._compass_b.normal() * self.noise_std[2]))
        compass_a = float(fix[2]) + sum(f.value for f in self.active("compass", k))
        failed = self.active("actuator", k) + self.active("compass", k)
        return Measurement(fix[:2].copy(), compass_a, compass_b, all(f.recoverable for f in failed))

    def apply(self, k: int, commanded: FloatArray, backup: bool) -> FloatArray:
        """Move one sample with what the actuators really do: an injected actuator fault,
        unless its backup took over (``backup``: the vehicle reconfigured); returns that."""
        u = np.array(commanded, dtype=np.float64)
        for f in self.active("actuator", k):
            if f.recoverable and backup:
                continue
            j = "vsw".index(f.channel)
            u[j] = f.value if f.mode == "stuck" else u[j] + f.value
        self.last_input = u
        self.glider.apply(u)
        return u

    def coast(self, samples: int) -> None:
        """The vehicle's computer was stopped: the glider kept its last input."""
        for _ in range(samples):
            self.glider.apply(self.last_input)
