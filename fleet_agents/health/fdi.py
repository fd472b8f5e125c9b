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
heading is the commanded turns summed over the last 32 samples (exact while the
actuators do what they are told; the history restarts at an actuator fault), so each
compass is judged against its own past, not against the primary's last reading (which,
for a bias found a few samples after it began, already carries it):

- where the disagreement shifted within the history, from agreement, by at least 4 of
  its standard deviations, the faulty compass is the one whose level, net of the
  commanded turns, changed across the shift (over 3 samples each side);
- else the bias is older than the history, and the navigation fixes decide: the faulty
  compass is the one whose headings, propagated with the commanded inputs, point the
  dead-reckoned track further from the measured one.

Either gives a verdict only where the two hypotheses are 5 standard deviations apart;
until then the vehicle waits for more evidence rather than guess. While both compasses
are in use every residual is windowed under each compass's heading, and the smaller
score counts: an actuator fault moves the vehicle, so both compasses see it, while a
compass bias (its onset, one sample's turn; the rotated frame after it) is seen in one.
A backup compass once blamed is no longer compared with.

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


# Samples of fixes, compass readings and inputs kept to isolate a compass fault.
_HISTORY = 32
# The disagreement's largest mean shift within the history (between the samples before
# and after a split) counts as a bias's onset from this many standard deviations, and
# only if the compasses agreed before it (within this many standard deviations too).
_ONSET_SIGMAS = 4.0
# Samples on each side of an onset over which each compass's change is taken: few, so
# that a turn the vehicle made other than commanded (an actuator error too small to be
# found) changes both compasses alike by little.
_ONSET_SPAN = 3
# A verdict (by the onset, or by the track) is given only where the two hypotheses, one
# compass or the other is biased, are this many standard deviations apart.
_DECIDE_SIGMAS = 5.0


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
    backup_compass_ok: bool = True
    """False once the backup compass was blamed: it is no longer compared with."""
    _residuals: deque[FloatArray] = field(init=False)
    _residuals_b: deque[FloatArray] = field(init=False)
    """The residuals under the backup compass's heading, while both are in use."""
    _prev: tuple[FloatArray, FloatArray] | None = None
    _prev_b: float | None = None
    _history: deque[_Sample] = field(default_factory=lambda: deque(maxlen=_HISTORY))

    def __post_init__(self) -> None:
        # the residual windows: the last ``window`` samples
        self._residuals = deque(maxlen=self.settings.window)
        self._residuals_b = deque(maxlen=self.settings.window)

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
        self._residuals_b.clear()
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
        both = not self.use_backup_compass and self.backup_compass_ok
        if both:
            self._history.append(_sample(position, compass_a, compass_b, u_prev))
        if watching and both:
            disagree = abs(float(wrap_angle(compass_a - compass_b))) / sigma[2]
            if disagree > self.settings.threshold and self._prev is not None:
                where = self._faulty_compass()
                if where is not None:
                    self.where = where
                    self.status, self.detected_at = FaultStatus.SENSOR_FAULT, k
                    event = Isolation(self.status, k, self.where, disagree)
                    if where == "compass_b":
                        self.backup_compass_ok = False
        window = self.settings.window
        if self._prev is not None and event is None:
            prev_pose, _ = self._prev
            self._residuals.append(_residual(prev_pose, pose, u_prev))
            if both and self._prev_b is not None:
                before = np.array([prev_pose[0], prev_pose[1], self._prev_b])
                now = np.array([position[0], position[1], compass_b])
                self._residuals_b.append(_residual(before, now, u_prev))
            if len(self._residuals) == window:
                score = _score(self._residuals, sigma)
                if both and len(self._residuals_b) == window:
                    # what both compasses' frames show: the vehicle's motion, not a compass
                    score = np.minimum(score, _score(self._residuals_b, sigma))
                worst = int(np.argmax(score))
                faulty = score[worst] > self.settings.threshold
                if watching and faulty:
                    self.status, self.detected_at = FaultStatus.ACTUATOR_FAULT, k
                    self.where = CHANNELS[worst]
                    event = Isolation(self.status, k, self.where, float(score[worst]))
                    # the turns commanded are not the turns made from here on
                    self._history.clear()
        if event is None:
            backup = self.use_backup_compass
            event = self._progress(k, recoverable)
            if self.use_backup_compass != backup:
                # the next residual is taken against the compass now in use: against
                # the primary's last reading it would carry the primary's bias as one
                # sample's turn, and the window would take it for a yaw actuator fault
                pose[2] = self.heading(compass_a, compass_b)
            if event is not None and event.where in CHANNELS:
                self._history.clear()  # the backup actuator: commanded = made from here
        self._prev = (pose, u_prev.copy())
        if self.use_backup_compass or not self.backup_compass_ok:
            self._prev_b = None
            self._residuals_b.clear()
            self._history.clear()
        else:
            self._prev_b = compass_b
        return event

    # -- compass isolation -------------------------------------------------------------

    def _faulty_compass(self) -> str | None:
        """Which compass disagrees with the model: ``"compass"`` or ``"compass_b"``, or
        ``None`` while the evidence cannot tell them apart."""
        hist = list(self._history)
        if len(hist) < 2:
            return None  # no past to judge by yet
        noise = np.asarray(self.noise_std, dtype=np.float64)
        sigma_theta = max(float(noise[2]), 1e-9)
        # each compass net of the commanded turns since the oldest sample: constant
        # (plus noise) while it works, a step where a bias began
        turned = 0.0
        level_a, level_b, gaps = [], [], []
        for i, h in enumerate(hist):
            if i:
                turned += h.w
            level_a.append(float(wrap_angle(h.a - turned - hist[0].a)))
            level_b.append(float(wrap_angle(h.b - turned - hist[0].b)))
            gaps.append(float(wrap_angle(h.a - h.b)))
        split = _onset(gaps, math.sqrt(2.0) * sigma_theta)
        if split is not None:
            m = min(_ONSET_SPAN, split, len(hist) - split)
            step_a = abs(_mean(level_a[split : split + m]) - _mean(level_a[split - m : split]))
            step_b = abs(_mean(level_b[split : split + m]) - _mean(level_b[split - m : split]))
            # each step's noise: σθ·√(2/m); the two hypotheses are |step_a - step_b| apart
            if abs(step_a - step_b) >= _DECIDE_SIGMAS * sigma_theta * math.sqrt(2.0 / m):
                return "compass" if step_a > step_b else "compass_b"
        # the disagreement is older than the history, or its onset undecided: let the
        # fixes decide, if the track is long enough to tell the two headings apart
        track = _track_misfit(hist, level_a, level_b, noise)
        if track is None:
            return None
        off_a, off_b, sigma = track
        # log-likelihood ratio of the hypotheses ≥ (decide sigmas)²/2
        if abs(off_a * off_a - off_b * off_b) < _DECIDE_SIGMAS**2 * sigma * sigma:
            return None
        return "compass" if off_a > off_b else "compass_b"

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


def _sample(position: FloatArray, compass_a: float, compass_b: float, u: FloatArray) -> _Sample:
    v, sway, w = u.tolist()
    return _Sample(float(position[0]), float(position[1]), compass_a, compass_b, v, sway, w)


def _residual(before: FloatArray, now: FloatArray, u_prev: FloatArray) -> FloatArray:
    """``T(θ_before)(now - before) - u_prev`` with the heading change wrapped."""
    delta = now - before
    delta[2] = wrap_angle(float(delta[2]))
    out: FloatArray = rotation(float(before[2])) @ delta - u_prev
    return out


def _score(residuals: deque[FloatArray], sigma: FloatArray) -> FloatArray:
    """The window mean of the residuals in standard deviations of that mean."""
    n = len(residuals)
    out: FloatArray = np.abs(np.mean(np.array(residuals), axis=0)) / (sigma / n)
    return out


def _onset(gaps: list[float], sigma_d: float) -> int | None:
    """The first sample after the largest shift of the mean of the disagreement
    ``gaps`` between the samples before and after a split, if that shift is at least
    ``_ONSET_SIGMAS`` standard deviations and the compasses agreed before it; else
    ``None``."""
    n = len(gaps)
    total = sum(gaps)
    head = 0.0
    best, best_at = 0.0, 0
    for split in range(1, n):
        head += gaps[split - 1]
        before = head / split
        after = (total - head) / (n - split)
        t = abs(after - before) / (sigma_d * math.sqrt(1.0 / split + 1.0 / (n - split)))
        if t > best:
            best, best_at = t, split
    if best < _ONSET_SIGMAS:
        return None
    agreed = abs(sum(gaps[:best_at]) / best_at) <= _ONSET_SIGMAS * sigma_d / math.sqrt(best_at)
    return best_at if agreed else None


def _track_misfit(
    hist: list[_Sample], level_a: list[float], level_b: list[float], noise: FloatArray
) -> tuple[float, float, float] | None:
    """The angles (rad) between the measured track over the history and the tracks
    dead-reckoned from the commanded inputs with each compass's headings (its oldest
    reading, plus its level averaged, plus the commanded turns), and the standard
    deviation of those angles; ``None`` without a track."""
    mx, my = hist[-1].x - hist[0].x, hist[-1].y - hist[0].y
    length = math.hypot(mx, my)
    # the track with no heading offset; each compass's is it turned by that compass's
    heading = px = py = 0.0
    for h in hist[1:]:
        c, s = math.cos(heading), math.sin(heading)
        px += c * h.v - s * h.s
        py += s * h.v + c * h.s
        heading += h.w
    if length < 1e-9 or math.hypot(px, py) < 1e-9:
        return None
    measured = math.atan2(my, mx) - math.atan2(py, px)
    off_a = abs(float(wrap_angle(measured - hist[0].a - _mean(level_a))))
    off_b = abs(float(wrap_angle(measured - hist[0].b - _mean(level_b))))
    sigma = math.hypot(
        math.sqrt(2.0) * max(float(noise[0]), float(noise[1])) / length,
        max(float(noise[2]), 1e-9) * math.sqrt(1.0 / len(hist)),
    )
    return off_a, off_b, sigma
