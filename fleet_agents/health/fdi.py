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
readings disagree, and the faulty one is the one the model disagrees with. The model's
heading is the commanded turns summed over the last ``history`` samples (exact when the
actuators work), so each compass is judged against its own past, not against the
primary's last reading (which, for a bias found a few samples after it began, already
carries it):

- where the disagreement changed within the history (its largest two-sample step is
  significant), the faulty compass is the one whose level, net of the commanded turns,
  changed across that step;
- where it did not (the bias is older than the history), the navigation fixes decide:
  the faulty compass is the one whose headings, propagated with the commanded inputs,
  point the dead-reckoned track further from the measured one.

A yaw actuator fault turns the vehicle, so both compasses see it; while both are in use
the yaw residual of each is windowed and the smaller score counts (the onset of a
compass bias is one sample's turn in that compass alone).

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
from typing import NamedTuple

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
    history: int = 32
    """Samples of fixes, compass readings and inputs kept to isolate a compass fault."""


# the largest step of the disagreement within the history counts as its onset from this
# many standard deviations (the largest of ~30 noise-only steps rarely exceeds it)
_ONSET_SIGMAS = 4.0
# the track decides between the compasses only where the two hypotheses (one or the
# other is biased) are this many standard deviations of its direction apart
_TRACK_SIGMAS = 4.0


class _Sample(NamedTuple):
    """One sample of the isolation history: the fix, both compasses, and the input
    applied from the sample before to this one."""

    x: float
    y: float
    a: float
    b: float
    v: float
    s: float
    w: float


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
    _yaw_b: deque[float] = field(default_factory=deque)
    """The yaw residuals by the backup compass, while both are in use."""
    _prev: tuple[FloatArray, FloatArray] | None = None
    _prev_b: float | None = None
    _history: deque[_Sample] = field(default_factory=deque)

    def _sigma(self) -> FloatArray:
        s = np.asarray(self.noise_std, dtype=np.float64)
        out: FloatArray = np.maximum(math.sqrt(2.0) * np.array([s[0], s[1], s[2]]), 1e-6)
        return out

    def restart(self) -> None:
        """Forget the motion seen so far (the vehicle was not stepped for a while: the
        next sample's motion spans the gap, not one sample's input). Verdicts stay."""
        self._prev = None
        self._prev_b = None
        self._residuals.clear()
        self._yaw_b.clear()
        self._history.clear()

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
        both = not self.use_backup_compass
        if both:
            self._remember(position, compass_a, compass_b, u_prev)
        if watching and both:
            disagree = abs(float(wrap_angle(compass_a - compass_b))) / sigma[2]
            if disagree > self.settings.threshold and self._prev is not None:
                where = self._faulty_compass(u_prev)
                if where is not None:
                    self.where = where
                    self.status, self.detected_at = FaultStatus.SENSOR_FAULT, k
                    event = Isolation(self.status, k, self.where, disagree)
        window = self.settings.window
        if self._prev is not None and event is None:
            prev_pose, _ = self._prev
            delta = pose - prev_pose
            delta[2] = wrap_angle(float(delta[2]))
            r = rotation(float(prev_pose[2])) @ delta - u_prev
            self._residuals.append(r)
            while len(self._residuals) > window:
                self._residuals.popleft()
            if both and self._prev_b is not None:
                self._yaw_b.append(float(wrap_angle(compass_b - self._prev_b)) - float(u_prev[2]))
                while len(self._yaw_b) > window:
                    self._yaw_b.popleft()
            if len(self._residuals) == window:
                mean = np.mean(np.array(self._residuals), axis=0)
                score = np.abs(mean) / (sigma / window)
                if both and len(self._yaw_b) == window:
                    # a turn both compasses saw: the backup's score caps the primary's
                    yaw_b = abs(sum(self._yaw_b) / window) / (sigma[2] / window)
                    score[2] = min(float(score[2]), yaw_b)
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
        if self.use_backup_compass:
            self._prev_b = None
            self._yaw_b.clear()
            self._history.clear()
        else:
            self._prev_b = compass_b
        return event

    # -- compass isolation -------------------------------------------------------------

    def _remember(
        self, position: FloatArray, compass_a: float, compass_b: float, u_prev: FloatArray
    ) -> None:
        u = u_prev.tolist()
        self._history.append(
            _Sample(float(position[0]), float(position[1]), compass_a, compass_b, u[0], u[1], u[2])
        )
        while len(self._history) > self.settings.history:
            self._history.popleft()

    def _faulty_compass(self, u_prev: FloatArray) -> str | None:
        """Which compass disagrees with the model: ``"compass"`` or ``"compass_b"``, or
        ``None`` while the evidence cannot tell them apart yet."""
        hist = list(self._history)
        n = len(hist)
        if n < 2:
            # no past to judge by: the reading further from the last heading plus the turn
            assert self._prev is not None
            expected = self._prev[0][2] + u_prev[2]
            err_a = abs(float(wrap_angle(hist[-1].a - expected)))
            err_b = abs(float(wrap_angle(hist[-1].b - expected)))
            return "compass" if err_a >= err_b else "compass_b"
        # each compass net of the commanded turns since the oldest sample: constant
        # (plus noise) while it works, a step where a bias began
        turned = 0.0
        level_a, level_b = [], []
        for i, h in enumerate(hist):
            if i:
                turned += h.w
            level_a.append(float(wrap_angle(h.a - turned - hist[0].a)))
            level_b.append(float(wrap_angle(h.b - turned - hist[0].b)))
        split = self._onset(level_a, level_b)
        if split is not None:
            step_a = abs(_mean(level_a[split:]) - _mean(level_a[:split]))
            step_b = abs(_mean(level_b[split:]) - _mean(level_b[:split]))
            return "compass" if step_a >= step_b else "compass_b"
        # the disagreement is older than the history: let the fixes decide, if the track
        # is long enough to tell the two headings apart (else wait for more of it)
        track = self._track_misfit(hist, hist[0].a, level_a, hist[0].b, level_b)
        if track is None:
            return None
        off_a, off_b, sigma = track
        if abs(off_a * off_a - off_b * off_b) < 2.0 * _TRACK_SIGMAS**2 * sigma * sigma:
            return None
        return "compass" if off_a >= off_b else "compass_b"

    def _onset(self, level_a: list[float], level_b: list[float]) -> int | None:
        """The first sample after the largest step of the disagreement within the
        history, if that step is significant; else ``None``."""
        sigma_d = math.sqrt(2.0) * float(np.asarray(self.noise_std, dtype=np.float64)[2])
        gaps = [x - y for x, y in zip(level_a, level_b, strict=True)]
        n = len(gaps)
        total = sum(gaps)
        head = 0.0
        best, best_at = 0.0, None
        for split in range(1, n):
            head += gaps[split - 1]
            before = head / split
            after = (total - head) / (n - split)
            spread = max(sigma_d, 1e-9) * math.sqrt(1.0 / split + 1.0 / (n - split))
            t = abs(after - before) / spread
            if t > best:
                best, best_at = t, split
        return best_at if best >= _ONSET_SIGMAS else None

    def _track_misfit(
        self,
        hist: list[_Sample],
        base_a: float,
        level_a: list[float],
        base_b: float,
        level_b: list[float],
    ) -> tuple[float, float, float] | None:
        """The angles (rad) between the measured track over the history and the tracks
        dead-reckoned from the commanded inputs with each compass's headings (its oldest
        reading ``base``, plus its ``level`` averaged, plus the commanded turns), and
        the standard deviation of the measured track's direction; ``None`` without a
        track."""
        mx, my = hist[-1].x - hist[0].x, hist[-1].y - hist[0].y
        length = math.hypot(mx, my)
        if length < 1e-9:
            return None
        # the track with no heading offset; each compass's is it turned by its offset
        heading = px = py = 0.0
        for h in hist[1:]:
            c, s = math.cos(heading), math.sin(heading)
            px += c * h.v - s * h.s
            py += s * h.v + c * h.s
            heading += h.w
        if math.hypot(px, py) < 1e-9:
            return None
        measured = math.atan2(my, mx) - math.atan2(py, px)
        off_a = abs(float(wrap_angle(measured - base_a - _mean(level_a))))
        off_b = abs(float(wrap_angle(measured - base_b - _mean(level_b))))
        noise = np.asarray(self.noise_std, dtype=np.float64)
        sigma = math.hypot(
            math.sqrt(2.0) * float(noise[0]) / length,
            float(noise[2]) * math.sqrt(2.0 / len(hist)),
        )
        return off_a, off_b, sigma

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


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)
