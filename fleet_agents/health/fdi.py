"""Local fault detection and isolation (section 4.1): model-based residuals.

The vehicle knows what it commanded, ``u_{k-1}``, and what its sensors say it did, so
the residual in its own frame

    r_k = T(θ̂_{k-1}) (q̂_k - q̂_{k-1}) - u_{k-1}        (θ component wrapped)

estimates the actuator error on each input channel (v, s, w) directly; without a fault
it is measurement noise. Consecutive residuals share a measurement, so their sum over a
window of W samples telescopes to the difference of two measurements: the window mean
has standard deviation √2·σ/W (exactly for θ, up to the slow rotation for x and y). A
fault is detected on a channel when that mean exceeds ``threshold`` such standard
deviations, and isolated to the channel with the largest score: a fault of size m is
caught within ⌈threshold·√2·σ/m⌉ samples (at most W).
A second compass (the paper's suggested redundancy) isolates compass faults: the two
readings disagree, and the faulty one is the one the model disagrees with.

States: OK → ACTUATOR_FAULT / SENSOR_FAULT (detected, isolated) → RECONFIGURED (the
redundant actuator or compass took over, ``reconfigure_after`` samples later, if the
fault is recoverable: the hardware reports a working spare) or, without a spare,
ESCAPING ``escape_after`` samples after detection (unrecoverable: broadcast, modem off,
leave).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.control.kinematics import rotation, wrap_angle
from fleet_agents.wire.messages import FaultStatus

__all__ = ["FaultDetector", "FdiSettings", "InjectedFault", "Isolation"]

CHANNELS = ("v", "s", "w")


@dataclass(frozen=True)
class FdiSettings:
    window: int = 4
    threshold: float = 5.0
    reconfigure_after: int = 2
    escape_after: int = 5


@dataclass(frozen=True)
class InjectedFault:
    """A fault of the simulated vehicle, from ``at`` (sample) on.

    ``kind``: "actuator" (``channel`` v, s or w, ``mode`` "stuck" at ``value`` or "bias"
    by ``value``), "compass" (primary compass biased by ``value`` rad), or "modem"
    (silent for ``duration`` samples, ``None`` = for good). ``recoverable``: the
    redundant actuator or compass works (for "modem": it comes back).
    """

    kind: str
    at: int
    channel: str = "w"
    mode: str = "bias"
    value: float = 0.0
    recoverable: bool = False
    duration: int | None = None


@dataclass(frozen=True)
class Isolation:
    """The FDI's verdict when it changes: what, which channel or sensor, since when."""

    status: FaultStatus
    sample: int
    where: str
    score: float


@dataclass
class FaultDetector:
    """The residual detector of one vehicle (pure; the agent feeds it every sample)."""

    noise_std: FloatArray
    settings: FdiSettings = field(default_factory=FdiSettings)
    status: FaultStatus = FaultStatus.OK
    detected_at: int | None = None
    where: str = ""
    use_backup_compass: bool = False
    _residuals: deque[FloatArray] = field(default_factory=deque)
    _prev: tuple[FloatArray, FloatArray] | None = None

    def _sigma(self) -> FloatArray:
        s = np.asarray(self.noise_std, dtype=np.float64)
        out: FloatArray = np.maximum(math.sqrt(2.0) * np.array([s[0], s[1], s[2]]), 1e-6)
        return out

    def restart(self) -> None:
        """Forget the motion seen so far (the vehicle was not stepped for a while: the
        next sample's motion spans the gap, not one sample's input). Verdicts stay."""
        self._prev = None
        self._residuals.clear()

    def heading(self, compass_a: float, compass_b: float) -> float:
        """The heading the vehicle should trust now."""
        return compass_b if self.use_backup_compass else compass_a

    def update(
        self,
        k: int,
        position: FloatArray,
        compass_a: float,
        compass_b: float,
        u_prev: FloatArray,
        recoverable: bool,
    ) -> Isolation | None:
        """Feed sample ``k``; returns an :class:`Isolation` when the verdict changes.

        ``recoverable`` says whether the vehicle's redundancy can take over the faulty
        part (the simulator knows; a real vehicle would know its spare parts).
        """
        sigma = self._sigma()
        pose = np.array([position[0], position[1], self.heading(compass_a, compass_b)])
        event: Isolation | None = None
        # watching for a fault: with everything working, or on a backup after one (a
        # second fault, of another part, must be found too: the backup may be the last)
        watching = self.status in (FaultStatus.OK, FaultStatus.RECONFIGURED)
        if watching and not self.use_backup_compass:
            disagree = abs(float(wrap_angle(compass_a - compass_b))) / sigma[2]
            if disagree > self.settings.threshold and self._prev is not None:
                expected = self._prev[0][2] + u_prev[2]
                err_a = abs(float(wrap_angle(compass_a - expected)))
                err_b = abs(float(wrap_angle(compass_b - expected)))
                self.where = "compass" if err_a >= err_b else "compass_b"
                self.status, self.detected_at = FaultStatus.SENSOR_FAULT, k
                event = Isolation(self.status, k, self.where, disagree)
        if self._prev is not None and event is None:
            prev_pose, _ = self._prev
            delta = pose - prev_pose
            delta[2] = wrap_angle(float(delta[2]))
            r = rotation(float(prev_pose[2])) @ delta - u_prev
            self._residuals.append(r)
            while len(self._residuals) > self.settings.window:
                self._residuals.popleft()
            if len(self._residuals) == self.settings.window:
                mean = np.mean(np.array(self._residuals), axis=0)
                score = np.abs(mean) / (sigma / self.settings.window)
                worst = int(np.argmax(score))
                faulty = score[worst] > self.settings.threshold
                if watching and faulty:
                    self.status, self.detected_at = FaultStatus.ACTUATOR_FAULT, k
                    self.where = CHANNELS[worst]
                    event = Isolation(self.status, k, self.where, float(score[worst]))
        if event is None:
            backup = self.use_backup_compass
            event = self._progress(k, recoverable)
            if self.use_backup_compass != backup:
                # the next residual is taken against the compass now in use: against
                # the primary's last reading it would carry the primary's bias as one
                # sample's turn, and the window would take it for a yaw actuator fault
                pose[2] = self.heading(compass_a, compass_b)
        self._prev = (pose, u_prev.copy())
        return event

    def _progress(self, k: int, recoverable: bool) -> Isolation | None:
        s = self.settings
        if self.detected_at is None or self.status in (FaultStatus.OK, FaultStatus.ESCAPING):
            return None
        since = k - self.detected_at
        if self.status in (FaultStatus.ACTUATOR_FAULT, FaultStatus.SENSOR_FAULT):
            if recoverable and since >= s.reconfigure_after:
                self.status = FaultStatus.RECONFIGURED
                if self.where == "compass":
                    self.use_backup_compass = True
                self._residuals.clear()
                return Isolation(self.status, k, self.where, 0.0)
            if not recoverable and since >= s.escape_after:
                self.status = FaultStatus.ESCAPING
                return Isolation(self.status, k, self.where, 0.0)
        return None
