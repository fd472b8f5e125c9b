"""One D-MPC problem instance: everything one :meth:`DmpcController.step` takes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from channel_models.checks import FloatArray

__all__ = ["MpcInstance"]


@dataclass(frozen=True)
class MpcInstance:
    """One control-step problem: the arguments of ``DmpcController.step``."""

    d: FloatArray
    u_prev: FloatArray
    own_profile: FloatArray
    leader_profile: FloatArray
    leader_age: int
    d_bar: FloatArray

    def args(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int, FloatArray]:
        """``(d, u_prev, own_profile, leader_profile, leader_age, d_bar)``: the arguments of
        ``DmpcController.step`` and of the reference solver, in that order."""
        return (
            self.d,
            self.u_prev,
            self.own_profile,
            self.leader_profile,
            self.leader_age,
            self.d_bar,
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (lists of floats)."""
        return {
            "d": self.d.tolist(),
            "u_prev": self.u_prev.tolist(),
            "own_profile": self.own_profile.tolist(),
            "leader_profile": self.leader_profile.tolist(),
            "leader_age": self.leader_age,
            "d_bar": self.d_bar.tolist(),
        }
