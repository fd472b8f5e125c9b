"""Horizon prediction (5), interaction prediction (8), performance measure (6), cost (7).

Everything here is pure numpy on small arrays; shapes use ``p`` for the horizon.

The prediction (5) is the formation model (3) iterated over the horizon. It is computed
here in closed form, in the follower's frame at time k (origin at the follower, x along
its heading). With ``ψ_h = Σ_{m<h} w_m`` the follower's heading change,
``χ_h = θ^{ji}_k + Σ_{m<h} w^j_m`` the leader's heading, and the positions

    p^i_h = Σ_{m<h} R(ψ_m) [v_m, s_m],     p^j_h = d_k + Σ_{m<h} R(χ_m) [v^j_m, s^j_m],

the displacement is ``d_h = [R(-ψ_h)(p^j_h - p^i_h), χ_h - ψ_h]`` (``R(α) = T(-α)`` on
x, y). This equals (3) iterated step by step (a test checks it) and gives the exact
Jacobian in closed form: for ``m < h``

    ∂d_h/∂v_m = -[cos(ψ_m-ψ_h), sin(ψ_m-ψ_h), 0]
    ∂d_h/∂s_m = -[-sin(ψ_m-ψ_h), cos(ψ_m-ψ_h), 0]
    ∂d_h/∂w_m = [b, -a, -1]   with  [a, b] = R(-ψ_h)(p^j_h - p^i_{m+1})

and zero for ``m >= h``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.control.params import MpcWeights

__all__ = [
    "HorizonModel",
    "Linearization",
    "leader_inputs",
    "measure",
    "own_path",
    "own_positions",
    "predict_displacements",
    "slot_target",
]


def leader_inputs(profile: FloatArray, age: int) -> FloatArray:
    """Eq. (8): the leader's inputs over ``k..k+p-1`` from a profile ``age`` samples old.

    ``profile`` (p, 3) is the leader's optimal profile computed at ``k - age``; its row
    ``l`` is the input at ``k - age + l``. Row ``l`` of the result is row ``l + age`` of
    the profile, holding the last row once it runs out. ``age = 0`` means a profile for
    the current sample (e.g. the virtual leader's known reference).
    """
    p = profile.shape[0]
    idx = np.minimum(np.arange(p) + age, p - 1)
    out: FloatArray = profile[idx]
    return out


def measure(d: FloatArray, d_bar: FloatArray, weights: MpcWeights) -> FloatArray:
    """Eq. (6) for a stack of displacements ``d`` (..., 3): returns ``<d - d̄>^2`` (...)."""
    e = d - d_bar
    out: FloatArray = (
        weights.rho_x * e[..., 0] ** 2
        + weights.rho_y * e[..., 1] ** 2
        + weights.rho_theta * np.sin(0.5 * e[..., 2]) ** 2
    )
    return out


def predict_displacements(d0: FloatArray, u: FloatArray, u_leader: FloatArray) -> FloatArray:
    """Eq. (5): displacements ``d_{k+h|k}`` for ``h = 0..m`` (m+1, 3).

    ``d0`` (3,) is the displacement now; ``u`` and ``u_leader`` (m, 3) are the follower's
    and the leader's inputs over the horizon.
    """
    return np.array(_rollout(d0.tolist(), u.tolist(), u_leader.tolist())[0])


Rows = list[list[float]]


def _path(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """cos ψ, sin ψ of the headings at k..k+p-1 and the positions (p, 2) under ``u``."""
    p = u.shape[0]
    psi = np.concatenate([[0.0], np.cumsum(u[:, 2])])[:p]
    c, s = np.cos(psi), np.sin(psi)
    steps = np.stack([c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1]], axis=1)
    pos: FloatArray = np.cumsum(steps, axis=0)  # row h-1 is p_h
    return c, s, pos


def own_path(u: FloatArray) -> FloatArray:
    """The positions of :func:`own_positions` without their Jacobian (p, 2)."""
    return _path(u)[2]


def own_positions(u: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The follower's positions ``p^i_h`` (p, 2), ``h = 1..p``, under the profile ``u``
    (p, 3), in its frame at k, and their exact Jacobian ``∂p_h/∂U`` (p, 2, 3p):

        ∂p_h/∂v_m = [cos ψ_m, sin ψ_m],   ∂p_h/∂s_m = [-sin ψ_m, cos ψ_m],
        ∂p_h/∂w_m = [-(y_h - y_{m+1}), x_h - x_{m+1}]     for m < h, zero otherwise.
    """
    p = u.shape[0]
    c, s, pos = _path(u)
    blocks = np.zeros((p, 2, p, 3))
    lower = np.tril(np.ones((p, p)))  # [h, m]: m <= h (input m moves p_{h+1})
    blocks[:, 0, :, 0] = lower * c
    blocks[:, 1, :, 0] = lower * s
    blocks[:, 0, :, 1] = -lower * s
    blocks[:, 1, :, 1] = lower * c
    rel = pos[:, None, :] - pos[None, :, :]  # [h, m] = p_{h+1} - p_{m+1}
    blocks[:, 0, :, 2] = -lower * rel[:, :, 1]
    blocks[:, 1, :, 2] = lower * rel[:, :, 0]
    jac: FloatArray = blocks.reshape(p, 2, 3 * p)
    return pos, jac


def _rollout(
    d0: list[float], u: Rows, u_leader: Rows
) -> tuple[Rows, list[float], list[float], list[float]]:
    """Closed-form prediction on plain floats (several times faster than numpy at p ~ 5).

    Returns ``(d, ψ, p^i, p^j_rel)``: ``d`` the m+1 displacements, ``ψ`` the m+1 follower
    headings, ``p^i`` the follower positions flattened ``[x1, y1, …, xm, ym]`` for
    ``h = 1..m`` and ``p^j_rel`` the leader positions in the same layout.
    """
    cos, sin = math.cos, math.sin
    x0, y0, phi0 = d0
    psi = 0.0
    chi = phi0
    pix = piy = 0.0
    pjx, pjy = x0, y0
    d = [[x0, y0, phi0]]
    psis = [0.0]
    pis: list[float] = []
    pjs: list[float] = []
    for (v, s, w), (vj, sj, wj) in zip(u, u_leader, strict=True):
        c, sn = cos(psi), sin(psi)
        pix += c * v - sn * s
        piy += sn * v + c * s
        cc, sc = cos(chi), sin(chi)
        pjx += cc * vj - sc * sj
        pjy += sc * vj + cc * sj
        psi += w
        chi += wj
        c, sn = cos(psi), sin(psi)
        rx, ry = pjx - pix, pjy - piy
        d.append([c * rx + sn * ry, -sn * rx + c * ry, chi - psi])
        psis.append(psi)
        pis += (pix, piy)
        pjs += (pjx, pjy)
    return d, psis, pis, pjs


def slot_target(x_bar: float, y_bar: float, turn: float) -> tuple[float, float]:
    """``R(turn) [x̄, ȳ]``: the desired displacement of the leader as seen from a vehicle
    turned ``turn`` (= θ - θ̄) off its slot's heading; ``[x, y]`` minus it is the
    vehicle's offset from its slot, in the vehicle's frame (the slot frame's error)."""
    c, s = math.cos(turn), math.sin(turn)
    return x_bar * c - y_bar * s, x_bar * s + y_bar * c


@dataclass(frozen=True)
class Linearization:
    """Tracking residuals and their Jacobian at one profile.

    ``residuals`` (3p,) stacks ``[√ρx (x_h-x̄), √ρy (y_h-ȳ), √ρθ sin((θ_h-θ̄)/2)]`` for
    ``h = 1..p`` (with ``slot_frame``, ``[x̄, ȳ]`` turned by ``θ_h - θ̄``);
    ``jacobian`` (3p, 3p) is ``∂residuals/∂U`` with ``U`` the profile flattened row by
    row; ``displacements`` (p+1, 3) is the prediction (5).
    """

    residuals: FloatArray
    jacobian: FloatArray
    displacements: FloatArray


class HorizonModel:
    """Prediction, residuals, cost (7) and exact Jacobians for one horizon length ``p``.

    Holds the constant part of the cost; pure, no state changes after construction.
    ``terminal_weight`` multiplies the position terms of (6) at the last sample ``k+p``
    (1: the method's cost). With ``slot_frame`` the position error is taken against the
    desired displacement turned by the heading error, ``[x, y] - R(θ - θ̄)[x̄, ȳ]``: with
    x and y weighed alike that is the vehicle's distance to its slot (in the leader's
    frame), which turning in place does not change (homing, turned round; the method's
    cost (6) has it in the vehicle's frame).
    """

    def __init__(
        self,
        horizon: int,
        weights: MpcWeights,
        terminal_weight: float = 1.0,
        slot_frame: bool = False,
    ) -> None:
        p = horizon
        self.horizon = p
        self.weights = weights
        self.terminal_weight = terminal_weight
        self.slot_frame = slot_frame
        self._sqrt_terminal = math.sqrt(terminal_weight)
        self._sqrt_rho = (
            math.sqrt(weights.rho_x),
            math.sqrt(weights.rho_y),
            math.sqrt(weights.rho_theta),
        )
        n = 3 * p
        diff = np.eye(n) - np.eye(n, k=-3)
        sel = np.zeros((3 * (p - 1), n))
        sel[:, : 3 * (p - 1)] = np.eye(3 * (p - 1))
        self.difference = diff
        """(3p, 3p) maps U to [Δu_0 + u_prev, Δu_1, ...]: the rate rows of (1b)."""
        self.quadratic_hessian = 2.0 * (
            weights.mu * np.eye(n) + weights.sigma * diff.T @ diff + weights.eta * sel.T @ sel
        )
        """(3p, 3p) Hessian of the effort, smoothness and broadcast terms of (7)."""

    # -- the cost (7) ------------------------------------------------------------------

    def quadratic_offsets(
        self, u_prev: FloatArray, own_previous: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Offsets ``c_σ`` (3p,) and ``c_η`` (3(p-1),) of the quadratic terms of (7).

        The smoothness term is ``σ|D U - c_σ|^2`` and the broadcast term
        ``η|S U - c_η|^2``, where ``own_previous`` (p, 3) is the profile this agent
        broadcast at ``k-1`` (its row ``l`` is the input at ``k-1+l``).
        """
        c_sigma = np.zeros(3 * self.horizon)
        c_sigma[:3] = u_prev
        c_eta = own_previous[1:].reshape(-1)
        return c_sigma, c_eta

    def quadratic_cost(self, u: Rows, u_prev: list[float], own_previous: Rows) -> float:
        """Effort, smoothness and broadcast terms of (7) for a profile ``u`` (p rows)."""
        w = self.weights
        effort = smooth = dev = 0.0
        prev = u_prev
        last = len(u) - 1
        for h, row in enumerate(u):
            x0, x1, x2 = row
            effort += x0 * x0
            effort += x1 * x1
            effort += x2 * x2
            dx = x0 - prev[0]
            smooth += dx * dx
            dx = x1 - prev[1]
            smooth += dx * dx
            dx = x2 - prev[2]
            smooth += dx * dx
            if h < last:
                nxt = own_previous[h + 1]
                de = x0 - nxt[0]
                dev += de * de
                de = x1 - nxt[1]
                dev += de * de
                de = x2 - nxt[2]
                dev += de * de
            prev = row
        return w.mu * effort + w.sigma * smooth + w.eta * dev

    def tracking_cost(self, d: Rows, d_bar: list[float]) -> float:
        """The sum of (6) over ``d[1:]`` (the first row, the present, is not counted),
        the position terms of the last row weighed ``terminal_weight`` times."""
        rx, ry, rt = self.weights.rho_x, self.weights.rho_y, self.weights.rho_theta
        xb, yb, tb = d_bar
        total = 0.0
        ex = ey = 0.0
        for x, y, t in d[1:]:
            st = math.sin(0.5 * (t - tb))
            if self.slot_frame:
                tx, ty = slot_target(xb, yb, t - tb)
                ex, ey = x - tx, y - ty
            else:
                ex, ey = x - xb, y - yb
            total += rx * ex * ex + ry * ey * ey + rt * st * st
        if self.terminal_weight != 1.0:
            total += (self.terminal_weight - 1.0) * (rx * ex * ex + ry * ey * ey)
        return total

    def cost(
        self,
        u: Rows,
        d0: list[float],
        u_leader: Rows,
        d_bar: list[float],
        u_prev: list[float],
        own_previous: Rows,
    ) -> float:
        """The true nonlinear cost (7) of a profile ``u`` (p rows of [v, s, w])."""
        return self.cost_and_prediction(u, d0, u_leader, d_bar, u_prev, own_previous)[0]

    def cost_and_prediction(
        self,
        u: Rows,
        d0: list[float],
        u_leader: Rows,
        d_bar: list[float],
        u_prev: list[float],
        own_previous: Rows,
    ) -> tuple[float, Rows]:
        """:meth:`cost` and the prediction (5) it was computed on (p+1 rows)."""
        d = _rollout(d0, u, u_leader)[0]
        return self.tracking_cost(d, d_bar) + self.quadratic_cost(u, u_prev, own_previous), d

    def cost_array(
        self,
        u: FloatArray,
        d0: FloatArray,
        u_leader: FloatArray,
        d_bar: FloatArray,
        u_prev: FloatArray,
        own_previous: FloatArray,
    ) -> float:
        """:meth:`cost` for numpy arguments: ``u``, ``u_leader``, ``own_previous`` (p, 3)."""
        return self.cost(
            u.tolist(),
            d0.tolist(),
            u_leader.tolist(),
            d_bar.tolist(),
            u_prev.tolist(),
            own_previous.tolist(),
        )

    # -- linearization -------------------------------------------------------------------

    def linearize(
        self, u: FloatArray, d0: FloatArray, u_leader: FloatArray, d_bar: FloatArray
    ) -> Linearization:
        """Residuals of (6) over the horizon and their exact Jacobian at profile ``u``."""
        d, jac, res = self._jacobian(u.tolist(), d0.tolist(), u_leader.tolist(), d_bar.tolist())
        return Linearization(np.array(res), jac, np.array(d))

    def residuals_and_jacobian(
        self, u: Rows, d0: list[float], u_leader: Rows, d_bar: list[float]
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`linearize` on plain floats, without the prediction: ``(residuals (3p,),
        jacobian (3p, 3p))`` (the controller's inner loop)."""
        _, jac, res = self._jacobian(u, d0, u_leader, d_bar)
        return np.array(res), jac

    def displacement_jacobian(
        self, u: FloatArray, d0: FloatArray, u_leader: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """Prediction ``d`` (p+1, 3) and its exact Jacobian ``∂d_h/∂u_m`` (p, 3, p, 3).

        Index ``[h-1, i, m, j]`` is ``∂d_h[i]/∂u_m[j]`` for ``h = 1..p``.
        """
        p = self.horizon
        d, jac, _ = self._jacobian(u.tolist(), d0.tolist(), u_leader.tolist(), None)
        return np.array(d), jac.reshape(p, 3, p, 3)

    def _jacobian(
        self, u: Rows, d0: list[float], u_leader: Rows, d_bar: list[float] | None
    ) -> tuple[Rows, FloatArray, list[float]]:
        """Rollout, ``∂r/∂U`` (3p, 3p) and the residuals (3p); with ``d_bar=None`` the
        raw ``∂d/∂U`` (and no residuals)."""
        p = len(u)
        cos, sin = math.cos, math.sin
        d, psis, pis, pjs = _rollout(d0, u, u_leader)
        res: list[float] = []
        targets: list[tuple[float, float]] = []  # slot_frame: R(θ_h - θ̄) [x̄, ȳ]
        if d_bar is None:
            kx = ky = 1.0
            kts = [1.0] * p
        else:
            kx, ky, st = self._sqrt_rho
            xb, yb, tb = d_bar
            kts = []
            for x, y, t in d[1:]:
                half = 0.5 * (t - tb)
                kts.append(0.5 * st * cos(half))
                if self.slot_frame:
                    tx, ty = slot_target(xb, yb, t - tb)
                    targets.append((tx, ty))
                    res += (kx * (x - tx), ky * (y - ty), st * sin(half))
                else:
                    res += (kx * (x - xb), ky * (y - yb), st * sin(half))
            res[-3] *= self._sqrt_terminal
            res[-2] *= self._sqrt_terminal
        n = 3 * p
        flat = [0.0] * (n * n)
        cps = [cos(a) for a in psis]
        sps = [sin(a) for a in psis]
        for h in range(1, p + 1):
            ch, sh = cps[h], sps[h]
            pjx, pjy = pjs[2 * h - 2], pjs[2 * h - 1]
            rx = (3 * (h - 1)) * n  # start of the x row of block h
            ry = rx + n
            rt = ry + n
            kt = kts[h - 1]
            if h == p and d_bar is not None:
                kx, ky = kx * self._sqrt_terminal, ky * self._sqrt_terminal
            # the rotated target moves with θ_h, which each w_m (m < h) turns by -1
            tx, ty = targets[h - 1] if targets else (0.0, 0.0)
            for m in range(h):
                cm, sm = cps[m], sps[m]
                c = cm * ch + sm * sh  # cos(ψ_m - ψ_h)
                s = sm * ch - cm * sh  # sin(ψ_m - ψ_h)
                gx = pjx - pis[2 * m]
                gy = pjy - pis[2 * m + 1]
                col = 3 * m
                flat[rx + col] = -c * kx
                flat[rx + col + 1] = s * kx
                flat[rx + col + 2] = (-sh * gx + ch * gy - ty) * kx
                flat[ry + col] = -s * ky
                flat[ry + col + 1] = -c * ky
                flat[ry + col + 2] = (tx - (ch * gx + sh * gy)) * ky
                flat[rt + col + 2] = -kt
        return d, np.array(flat).reshape(n, n), res
