"""Formation shapes: a slot tree with the desired displacement of each slot (section 3).

A *shape* for n vehicles is a tree over slots 1..n: slot 1 follows the virtual vehicle
V0 (slot 0), every other slot follows a parent slot with a smaller number, and each
slot s wants its parent at the displacement ``d̄_s`` (in its own frame, x forward,
y left, θ the heading difference). See docs/DESIGN.md, section 4.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from channel_models.checks import FloatArray, as_array, finite_float, int_in
from fleet_agents.control.kinematics import rotation_inverse
from fleet_agents.control.params import InputLimits
from fleet_agents.errors import ArgumentError

__all__ = ["Shape", "place_formation", "slot_demand", "slot_velocities", "wedge"]


@dataclass(frozen=True, eq=False)
class Shape:
    """A slot tree. ``parents[s-1]`` is the parent slot of slot ``s`` (0 is V0).

    ``offsets`` (n, 3): row ``s-1`` is ``d̄`` of slot ``s``, the parent seen from slot s.
    """

    parents: tuple[int, ...]
    offsets: FloatArray

    def __post_init__(self) -> None:
        n = len(self.parents)
        if n < 1:
            raise ArgumentError("Shape: expected at least one slot, got 0")
        object.__setattr__(self, "offsets", as_array("offsets", self.offsets, (n, 3)))
        if self.parents[0] != 0:
            raise ArgumentError(f"Shape: slot 1 must follow V0 (parent 0), got {self.parents[0]}")
        for s, parent in enumerate(self.parents, start=1):
            int_in(f"parent of slot {s}", parent, low=0)
            if s > 1 and not 1 <= parent < s:
                raise ArgumentError(
                    f"Shape: slot {s} must follow a slot in [1, {s - 1}], got {parent}"
                )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Shape):
            return NotImplemented
        return self.parents == other.parents and np.array_equal(self.offsets, other.offsets)

    def __hash__(self) -> int:
        return hash((self.parents, self.offsets.tobytes()))

    @property
    def size(self) -> int:
        """Number of slots n."""
        return len(self.parents)

    def parent(self, slot: int) -> int:
        """Parent slot of ``slot`` (1-based); 0 is V0."""
        return self.parents[slot - 1]

    def offset(self, slot: int) -> FloatArray:
        """``d̄`` (3,) of ``slot``."""
        out: FloatArray = self.offsets[slot - 1]
        return out

    def children(self, slot: int) -> list[int]:
        """Child slots of ``slot`` in increasing order."""
        return [s for s, par in enumerate(self.parents, start=1) if par == slot]


def wedge(n: int, along: float = 2.0, across: float = 2.0, lead: float | None = None) -> Shape:
    """The default wedge (docs/DESIGN.md, section 4): slot 1 the apex, 2 left and 3
    right of it, every slot s >= 4 behind slot s-2 (each side extends its own column).

    ``along`` and ``across`` (m) are the spacings a, b; ``lead`` (m, default ``along``)
    is how far slot 1 keeps behind V0. A left-column slot wants its leader at
    ``(a, -b, 0)``, a right-column slot at ``(a, +b, 0)``.
    """
    int_in("n", n, low=1)
    a = finite_float("along", along, low=0.0)
    b = finite_float("across", across, low=0.0)
    lead_x = a if lead is None else finite_float("lead", lead, low=0.0)
    parents = [0]
    offsets = [[lead_x, 0.0, 0.0]]
    for s in range(2, n + 1):
        parents.append(1 if s <= 3 else s - 2)
        left = s % 2 == 0
        offsets.append([a, -b if left else b, 0.0])
    return Shape(tuple(parents), np.array(offsets))


def place_formation(shape: Shape, q_leader: FloatArray) -> FloatArray:
    """Poses (n, 3) that hold ``shape`` exactly behind V0 at pose ``q_leader`` (3,).

    Each slot's pose satisfies ``T(θ_s)(q_parent - q_s) = d̄_s``.
    """
    q0 = as_array("q_leader", q_leader, (3,))
    poses = np.zeros((shape.size + 1, 3))
    poses[0] = q0
    for s in range(1, shape.size + 1):
        qp = poses[shape.parent(s)]
        off = shape.offset(s)
        theta = qp[2] - off[2]
        poses[s, :2] = qp[:2] - (rotation_inverse(theta) @ off)[:2]
        poses[s, 2] = theta
    out: FloatArray = poses[1:]
    return out


def slot_velocities(shape: Shape, u_leader: FloatArray) -> FloatArray:
    """What holding ``shape`` asks of each slot while V0 applies ``u_leader`` (K, 3), rows
    ``[v, s, w]``: (n, K, 2), the surge and sway of slot s's vehicle, in its own frame,
    at each sample.

    Held exactly, the shape turns with V0 as one body, so a slot at ``r`` in V0's frame
    moves at ``(v - w r_y, s + w r_x)`` there, which is turned into the slot's heading
    (V0's less the offsets' θ along the tree); its yaw rate is V0's ``w``. A slot behind
    a turning V0 slides sideways (``w r_x``), one on the inside of the turn slows down
    and one on the outside speeds up (``-w r_y``): with the input bounds (1a) this says
    which slots the fleet can keep in V0's turns.
    """
    u = np.asarray(u_leader, dtype=np.float64)
    if u.ndim != 2 or u.shape[1] != 3:
        raise ArgumentError(f"u_leader: expected shape (K, 3), got {u.shape}")
    u = as_array("u_leader", u, u.shape)  # finite
    poses = place_formation(shape, np.zeros(3))
    rx, ry, theta = poses[:, 0:1], poses[:, 1:2], poses[:, 2:3]  # (n, 1) each
    vx = u[None, :, 0] - u[None, :, 2] * ry
    vy = u[None, :, 1] + u[None, :, 2] * rx
    c, sn = np.cos(theta), np.sin(theta)
    out: FloatArray = np.stack([c * vx + sn * vy, -sn * vx + c * vy], axis=2)
    return out


def slot_demand(shape: Shape, u_leader: FloatArray, limits: InputLimits) -> list[dict[str, float]]:
    """Per slot of ``shape``, over V0's inputs ``u_leader`` (K, 3): the least and largest
    surge and the largest |sway| that holding it asks (:func:`slot_velocities`), and at
    how many samples the surge is outside the bounds (1a)."""
    return [
        {
            "surge_min": round(float(v[:, 0].min()), 4),
            "surge_max": round(float(v[:, 0].max()), 4),
            "sway_max": round(float(abs(v[:, 1]).max()), 4),
            "samples_off_v_bounds": int(
                ((v[:, 0] < limits.v_min - 1e-9) | (v[:, 0] > limits.v_max + 1e-9)).sum()
            ),
        }
        for v in slot_velocities(shape, u_leader)
    ]
