"""Glider kinematics on the horizontal plane: eqs. (2)-(4) of the paper.

A configuration is ``q = [x, y, θ]`` (m, m, rad); an input is ``u = [v, s, w]``, the
surge, sway and yaw movements over one sample (m, m, rad). Frames follow the paper's
rotation ``T(α)``: x forward, y to the left.
"""

from __future__ import annotations

import math

import numpy as np

from channel_models.checks import FloatArray

__all__ = [
    "formation_step",
    "relative_displacement",
    "rotation",
    "rotation_inverse",
    "vehicle_step",
    "wrap_angle",
]


def wrap_angle(angle: float | FloatArray) -> float | FloatArray:
    """Wrap an angle (rad) to ``(-π, π]``; an angle already in range is returned as is
    (bit for bit: the modular formula alone would round it)."""
    if isinstance(angle, float):  # the common case, without numpy's overhead
        x = float(angle)  # np.float64 too, returned as a float as before
        if -math.pi < x <= math.pi:
            return x
        return math.pi - (math.pi - x) % (2.0 * math.pi)  # np.mod's rule, exactly
    a = np.asarray(angle, dtype=np.float64)
    inside = (a > -np.pi) & (a <= np.pi)
    wrapped = np.where(inside, a, np.pi - np.mod(np.pi - a, 2.0 * np.pi))
    if np.ndim(wrapped) == 0:
        return float(wrapped)
    return wrapped


def rotation(alpha: float) -> FloatArray:
    """The paper's ``T(α)`` (3, 3): world-to-body rotation on x, y; identity on θ."""
    c, s = math.cos(alpha), math.sin(alpha)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_inverse(alpha: float) -> FloatArray:
    """``T(α)^-1 = T(-α)`` (3, 3): body-to-world rotation."""
    return rotation(-alpha)


def vehicle_step(q: FloatArray, u: FloatArray) -> FloatArray:
    """Eq. (2): ``q_{k+1} = q_k + T(θ_k)^-1 u_k``. ``q``, ``u`` shape (3,); returns (3,)."""
    c, s = math.cos(q[2]), math.sin(q[2])
    return np.array(
        [q[0] + c * u[0] - s * u[1], q[1] + s * u[0] + c * u[1], q[2] + u[2]], dtype=np.float64
    )


def relative_displacement(q_leader: FloatArray, q_follower: FloatArray) -> FloatArray:
    """``d^{ji} = T(θ_i)(q_j - q_i)``: the leader j seen from the follower i.

    The θ component is the heading difference wrapped to ``(-π, π]``. Shapes (3,).
    """
    d = rotation(float(q_follower[2])) @ (q_leader - q_follower)
    d[2] = wrap_angle(float(d[2]))
    return d


def formation_step(d: FloatArray, u_follower: FloatArray, u_leader: FloatArray) -> FloatArray:
    """Eqs. (3)-(4): ``d_{k+1} = A d_k + B u^i_k + E u^j_k``.

    ``A = T(w^i)``, ``B = -T(w^i)``, ``E = T(w^i) T^-1(θ^{ji})``. Exact for the
    kinematics (2); shapes (3,). The θ component is not wrapped.
    """
    a = rotation(float(u_follower[2]))
    e = a @ rotation_inverse(float(d[2]))
    out: FloatArray = a @ d - a @ u_follower + e @ u_leader
    return out
