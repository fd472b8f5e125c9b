"""Hierarchy, substitution and re-formation (section 4.2, eqs. (11)-(12)).

A :class:`ShapeSet` is the paper's set S: one :class:`Shape` for every fleet size. An
*assignment* lists the vehicles in slot order (slot s holds ``assignment[s-1]``);
initially vehicle i is in slot i, and a lower vehicle number is a higher priority.

Removing the vehicle in slot s (docs/DESIGN.md, section 4): if s has child slots, the
substitute is the child with the fewest total descendants (rule i), ties going to the
lowest vehicle number (rule ii); it moves into s, and the slot it left is filled the
same way, recursively, until a leaf slot is emptied. The remaining n-1 vehicles, in slot
order, then take slots 1..n-1 of the shape for n-1.

:func:`formation_for` makes the hierarchy a function of the *set* of removed vehicles:
it always starts from the original assignment and removes them one at a time in
ascending vehicle number, so every agent that knows the same set computes the same
formation without another round of messages.

The matrix forms (eqs. (11)-(12)) describe one removal's substitution on the
vehicle-labelled graph: each step of the chain swaps the labels of the faulty vehicle
and its substitute (a permutation P), which moves the faulty vehicle down to the
emptied leaf; the faulty vertex is then eliminated from the adjacency matrix
(``Ã = E P A Pᵀ Eᵀ``) and its last edge removed from the incidence matrix, which
isolates it (``C̃ = P C I``). The paper writes the elimination with the substitute's
index; eliminating the faulty vertex is what makes the matrix form agree with the
substitution (a test checks that it does).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.errors import ArgumentError
from fleet_agents.formation.shapes import Shape, wedge

__all__ = [
    "Formation",
    "ShapeSet",
    "Substitution",
    "adjacency_matrix",
    "descendants",
    "formation_for",
    "incidence_matrix",
    "matrix_substitution",
    "remove_vehicle",
]


@dataclass(frozen=True)
class ShapeSet:
    """The set S: the shape for every fleet size 1..``size`` (default: wedges)."""

    size: int
    shapes: Mapping[int, Shape] = field(default_factory=dict)
    along: float = 2.0
    across: float = 2.0
    lead: float | None = None

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ArgumentError(f"size: expected >= 1, got {self.size}")
        for n, shape in self.shapes.items():
            if shape.size != n:
                raise ArgumentError(f"shapes[{n}]: expected a shape of {n} slots, got {shape.size}")

    def shape(self, n: int) -> Shape:
        """The pre-assigned shape for ``n`` vehicles (built once per size)."""
        if not 1 <= n <= self.size:
            raise ArgumentError(f"n: expected 1..{self.size}, got {n}")
        cache: dict[int, Shape] = self.__dict__.setdefault("_cache", {})
        if n not in cache:
            cache[n] = self.shapes.get(n) or wedge(n, self.along, self.across, self.lead)
        return cache[n]


def descendants(shape: Shape, slot: int) -> int:
    """Total number of slots below ``slot`` in the tree."""
    return _descendant_counts(shape)[slot - 1]


def _children_table(shape: Shape) -> list[list[int]]:
    table = shape.__dict__.get("_children")
    if table is None:
        table = [[] for _ in range(shape.size + 1)]
        for s, parent in enumerate(shape.parents, start=1):
            table[parent].append(s)
        shape.__dict__["_children"] = table
    return table


def _descendant_counts(shape: Shape) -> list[int]:
    """Descendants of every slot, computed once per shape (parents precede children)."""
    counts = shape.__dict__.get("_descendants")
    if counts is None:
        counts = [0] * shape.size
        for s in range(shape.size, 1, -1):
            counts[shape.parents[s - 1] - 1] += 1 + counts[s - 1]
        shape.__dict__["_descendants"] = counts
    return counts


@dataclass(frozen=True)
class Substitution:
    """One removal: ``faulty`` left slot ``slot``; ``chain`` lists (vehicle, from slot,
    to slot) for every vehicle that moved up; ``substitute`` took the faulty's slot
    (``None`` if it was a leaf)."""

    faulty: int
    slot: int
    chain: tuple[tuple[int, int, int], ...]

    @property
    def substitute(self) -> int | None:
        return self.chain[0][0] if self.chain else None


def remove_vehicle(
    shape: Shape, assignment: list[int], vehicle: int
) -> tuple[list[int], Substitution]:
    """Remove ``vehicle`` from ``assignment`` (slot order) on ``shape``.

    Returns the n-1 remaining vehicles in slot order (they take slots 1..n-1 of the
    shape for n-1) and the substitution that happened.
    """
    if len(assignment) != shape.size:
        raise ArgumentError(f"assignment: expected {shape.size} vehicles, got {len(assignment)}")
    if vehicle not in assignment:
        raise ArgumentError(f"vehicle: expected one of {assignment}, got {vehicle}")
    slots: list[int | None] = list(assignment)
    start = s = assignment.index(vehicle) + 1
    chain = []
    children = _children_table(shape)
    counts = _descendant_counts(shape)
    while children[s]:
        sub = min(children[s], key=lambda c: (counts[c - 1], slots[c - 1]))
        moving = slots[sub - 1]
        assert moving is not None
        chain.append((moving, sub, s))
        slots[s - 1] = moving
        s = sub
    slots[s - 1] = None
    return [v for v in slots if v is not None], Substitution(vehicle, start, tuple(chain))


@dataclass(frozen=True)
class Formation:
    """Who is where: ``assignment`` (vehicles in slot order) on ``shape``."""

    shape: Shape | None
    assignment: tuple[int, ...]
    removed: frozenset[int]
    substitutions: tuple[Substitution, ...] = ()

    def slot(self, vehicle: int) -> int | None:
        """Slot of ``vehicle`` (1-based), or ``None`` if it is not in the formation."""
        return self._slots.get(vehicle)

    @cached_property
    def _slots(self) -> dict[int, int]:
        """Slot by vehicle (a fleet of hundreds looks slots up along its shape tree)."""
        return {v: s for s, v in enumerate(self.assignment, start=1)}

    def leader(self, vehicle: int) -> int | None:
        """The vehicle ``vehicle`` follows (0 is V0), or ``None`` if it is out."""
        s = self.slot(vehicle)
        if s is None or self.shape is None:
            return None
        parent = self.shape.parent(s)
        return 0 if parent == 0 else self.assignment[parent - 1]

    def target(self, vehicle: int) -> FloatArray | None:
        """The desired displacement of ``vehicle`` from its leader."""
        s = self.slot(vehicle)
        return None if s is None or self.shape is None else self.shape.offset(s)

    def as_dict(self) -> dict[str, object]:
        rows = []
        for v in self.assignment:
            target = self.target(v)
            assert target is not None
            rows.append(
                {
                    "vehicle": v,
                    "slot": self.slot(v),
                    "leader": self.leader(v),
                    "target": [float(x) for x in target],
                }
            )
        return {
            "removed": sorted(self.removed),
            "vehicles": rows,
            "substitutions": [
                {
                    "faulty": s.faulty,
                    "slot": s.slot,
                    "substitute": s.substitute,
                    "chain": [list(c) for c in s.chain],
                }
                for s in self.substitutions
            ],
        }


def formation_for(shapes: ShapeSet, removed: Iterable[int]) -> Formation:
    """The formation of the fleet with the vehicles ``removed`` (a set; order ignored)."""
    gone = frozenset(removed)
    bad = sorted(v for v in gone if not 1 <= v <= shapes.size)
    if bad:
        raise ArgumentError(f"removed: expected vehicle ids in 1..{shapes.size}, got {bad}")
    assignment = list(range(1, shapes.size + 1))
    shape: Shape | None = shapes.shape(shapes.size)
    subs = []
    for v in sorted(gone):
        assert shape is not None
        assignment, sub = remove_vehicle(shape, assignment, v)
        subs.append(sub)
        shape = shapes.shape(len(assignment)) if assignment else None
    return Formation(shape, tuple(assignment), gone, tuple(subs))


# -- matrix forms (11)-(12) -------------------------------------------------------------


def adjacency_matrix(shape: Shape, assignment: list[int], labels: list[int]) -> FloatArray:
    """``A[a, b] = 1`` iff vehicle ``labels[a]`` leads vehicle ``labels[b]``."""
    index = {v: i for i, v in enumerate(labels)}
    a = np.zeros((len(labels), len(labels)))
    for s, v in enumerate(assignment, start=1):
        parent = shape.parent(s)
        if parent:
            a[index[assignment[parent - 1]], index[v]] = 1.0
    return a


def incidence_matrix(
    shape: Shape, assignment: list[int], labels: list[int], edges: list[int]
) -> FloatArray:
    """``C[a, e]`` is 1 if edge e leaves vehicle ``labels[a]``, -1 if it enters it.

    ``edges[e]`` names edge e by the vehicle it enters (every vehicle but the root's
    has exactly one incoming edge: from its leader).
    """
    index = {v: i for i, v in enumerate(labels)}
    c = np.zeros((len(labels), len(edges)))
    slot = {v: s for s, v in enumerate(assignment, start=1)}
    for e, follower in enumerate(edges):
        parent = shape.parent(slot[follower])
        if parent:
            c[index[assignment[parent - 1]], e] = 1.0
            c[index[follower], e] = -1.0
    return c


def _swap(n: int, i: int, j: int) -> FloatArray:
    p = np.eye(n)
    p[[i, j]] = p[[j, i]]
    return p


def matrix_substitution(
    a: FloatArray, c: FloatArray, labels: list[int], edges: list[int], sub: Substitution
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Apply one removal to the matrices: returns ``(Ã, C̃, C̃ without the isolated row)``.

    ``Ã = E P A Pᵀ Eᵀ`` with P the product of the chain's label swaps and E eliminating
    the faulty vehicle's row; ``C̃ = P C I`` with I removing the column of the edge that
    ends at the faulty vehicle once it sits at the emptied leaf (its row becomes zero:
    isolated). Rows of the results follow ``labels`` without the faulty vehicle.
    """
    n = len(labels)
    f = labels.index(sub.faulty)
    perm = np.eye(n)
    for moving, _from, _to in sub.chain:
        perm = _swap(n, f, labels.index(moving)) @ perm
    keep = [i for i in range(n) if i != f]
    elim = np.eye(n)[keep]
    a_new = elim @ perm @ a @ perm.T @ elim.T
    pc = perm @ c
    # the edge that ends at the faulty vehicle's final place (a leaf): remove its column
    entering = [e for e in range(pc.shape[1]) if pc[f, e] == -1.0]
    cols = [e for e in range(pc.shape[1]) if e not in entering]
    iso = np.eye(pc.shape[1])[:, cols]
    c_new = pc @ iso
    if np.any(c_new[f] != 0.0):  # pragma: no cover - the faulty vertex must end isolated
        raise AssertionError("faulty vertex not isolated")
    return a_new, c_new, c_new[keep]
