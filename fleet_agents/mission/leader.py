"""The virtual leader V0: computed from the mission plan, by every vehicle and engine.

The paper's V0 is "a virtual reference vehicle which moves according to the unicycle
model": it exactly tracks the planned reference inputs (the config's ``reference``)
from its start pose, so its pose at sample k is a function of the plan and k alone.
Every vehicle computes it; nothing on the control path depends on a process or on a
message that bypasses the acoustic medium. Its *broadcast* at sample k (what a follower
of V0 uses at k + 1, as from any leader) is its exact pose, heading wrapped to
(-π, π], and the next p reference inputs.
"""

from __future__ import annotations

import numpy as np

from channel_models.checks import FloatArray, as_array, int_in
from fleet_agents.control.brain import Broadcast
from fleet_agents.control.kinematics import vehicle_step, wrap_angle
from fleet_agents.wire.messages import V0State, triple

__all__ = ["VirtualLeader", "v0_profile"]

_CHECKPOINT = 4096


def v0_profile(reference: FloatArray, k: int, horizon: int) -> FloatArray:
    """The virtual leader's profile broadcast at sample k: rows ``reference[k..k+p-1]``.

    Indices before 0 or past the end hold the first or last input. Shape (p, 3).
    """
    idx = np.clip(np.arange(k, k + horizon), 0, len(reference) - 1)
    out: FloatArray = reference[idx]
    return out


class VirtualLeader:
    """V0 for the plan ``reference`` (K, 3) from pose ``start`` (3,), horizon p."""

    def __init__(
        self, reference: FloatArray, horizon: int, period_s: float, start: FloatArray
    ) -> None:
        self.reference = as_array("reference", reference, (len(reference), 3))
        self.horizon = int_in("horizon", horizon, low=1)
        self.period_s = float(period_s)
        # poses are cumulative: the newest is kept, and one every _CHECKPOINT samples, so
        # memory does not grow with the mission (100,000 samples are routine) while an
        # older pose is recomputed, with the same operations, from the nearest checkpoint
        self._checkpoints: dict[int, FloatArray] = {0: as_array("start", start, (3,)).copy()}
        self._k, self._pose = 0, self._checkpoints[0]

    def pose(self, k: int) -> FloatArray:
        """V0's exact pose at sample ``k`` (3,), heading accumulated."""
        k = int_in("k", k, low=0, high=len(self.reference))
        if k < self._k:  # back to the nearest checkpoint before it
            self._k = (k // _CHECKPOINT) * _CHECKPOINT
            self._pose = self._checkpoints[self._k]
        while self._k < k:
            self._pose = vehicle_step(self._pose, self.reference[self._k])
            self._k += 1
            if self._k % _CHECKPOINT == 0:
                self._checkpoints[self._k] = self._pose
        return self._pose

    def state(self, k: int) -> V0State:
        """V0 at sample ``k`` as the record stores it (``telemetry_v0.csv``)."""
        pose = self.pose(k)
        return V0State(
            sample=k,
            time_s=k * self.period_s,
            pose=(float(pose[0]), float(pose[1]), float(wrap_angle(float(pose[2])))),
            profile=tuple(triple(r) for r in v0_profile(self.reference, k, self.horizon)),
        )

    def broadcast(self, k: int) -> Broadcast:
        """What a follower of V0 knows of it from sample ``k`` (its leader's broadcast)."""
        state = self.state(k)
        return Broadcast(0, k, np.array(state.pose), np.array(state.profile))
