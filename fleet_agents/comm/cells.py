"""Spatial cells: a modem hears only the part of the fleet its packets can come from.

The plane is cut into square cells of side ``range + margin`` (the channel's maximum
range plus a margin for the glider's own motion). A modem publishes each packet on the
key of the cell it sends from and listens to the 3 x 3 block of cells around itself, so
an agent receives, decodes and judges the packets of its neighbours, not of the whole
fleet: its cost grows with the vehicles within range, not with the fleet's size.

Why nothing in range is missed, and why both engines decide the same packets:

- The block around a point covers every point within ``size`` of it (the point lies
  inside the middle cell, and each neighbouring cell is ``size`` wide).
- A modem keeps the block of its previous sample subscribed while it subscribes the
  new one (:meth:`CellTracker.move`), so the block of sample k-1 is subscribed through
  the whole of sample k, whenever in that sample the modem moves on: every packet sent
  during sample k from within ``size`` of its position at k-1 reaches it.
- The packets of sample k are decided at k+1, against the position then. A glider that
  moves at most ``margin / 4`` per sample is within ``margin / 2`` of its position at
  k-1, so every sender within ``keep = range + margin / 2`` of it at k+1 is within
  ``size`` of it at k-1: its packet has arrived. The modem decides exactly the packets
  sent from within ``keep`` (the channel then drops those beyond ``range``, recorded
  ``out_of_range``); one from farther is not decided and not recorded, only counted
  (``beyond_cells``), whether the transport happened to bring it or not. So which
  packets are decided depends on positions only, never on the timing of subscriptions.
- A modem that moved more than ``margin / 4`` in one sample (a glider coasting after a
  long stop) counts ``cell_margin_exceeded``: a packet from near the edge of its range
  may then not have reached it.

Transmissions from beyond ``keep`` are also left out of the CDMA interference sum: at
that distance their level at the receiver is below that of any packet it can decode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fleet_agents.config import RunConfig
from fleet_agents.errors import ArgumentError

__all__ = ["Cell", "CellGrid", "CellTracker", "grid_for"]

Cell = tuple[int, int]


@dataclass(frozen=True)
class CellGrid:
    """Cells of side ``range_m + margin_m`` (m) for a channel of maximum range
    ``range_m`` and gliders that move at most ``margin_m / 4`` per sample."""

    range_m: float
    margin_m: float

    def __post_init__(self) -> None:
        for name in ("range_m", "margin_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ArgumentError(f"{name}: expected a number, got {value!r}")
            if not math.isfinite(value) or value <= 0:
                raise ArgumentError(f"{name}: expected a finite number > 0, got {value!r}")

    @classmethod
    def for_motion(cls, range_m: float, step_m: float) -> CellGrid:
        """The grid for a glider that moves at most ``step_m`` per sample under its input
        bounds: a margin of 8 steps, so the guarantee holds up to twice that speed."""
        if not math.isfinite(step_m) or step_m <= 0:
            raise ArgumentError(f"step_m: expected a finite number > 0, got {step_m!r}")
        return cls(range_m, 8.0 * step_m)

    @property
    def size_m(self) -> float:
        """The side of a cell (m)."""
        return self.range_m + self.margin_m

    @property
    def keep_m(self) -> float:
        """Packets sent from within this distance of the receiver are decided (m)."""
        return self.range_m + 0.5 * self.margin_m

    @property
    def max_step_m(self) -> float:
        """The motion per sample the guarantee holds for (m)."""
        return 0.25 * self.margin_m

    def cell(self, x: float, y: float) -> Cell:
        """The cell of the point (x, y) (m)."""
        size = self.size_m
        return (math.floor(x / size), math.floor(y / size))

    def block(self, cell: Cell) -> frozenset[Cell]:
        """The 3 x 3 cells around ``cell`` (itself included)."""
        cx, cy = cell
        return frozenset((cx + i, cy + j) for i in (-1, 0, 1) for j in (-1, 0, 1))


class CellTracker:
    """Which cells one modem listens to, sample by sample (see the module docstring).

    ``blocks`` is ``(previous, current)``: the block of the position at the previous
    call of :meth:`move` and at the last one. Both are subscribed; the previous one is
    the one guaranteed subscribed through the whole of the sample that is running, so
    the lockstep barrier waits only for the packets sent from it (:meth:`awaits`).
    """

    def __init__(self, grid: CellGrid, x: float, y: float) -> None:
        self.grid = grid
        block = grid.block(grid.cell(x, y))
        self.blocks = (block, block)
        self._position = (x, y)

    @property
    def listening(self) -> frozenset[Cell]:
        """The cells to be subscribed now."""
        return self.blocks[0] | self.blocks[1]

    def move(self, x: float, y: float) -> bool:
        """The modem is at (x, y) at the start of a sample; returns whether it moved
        more than the grid's margin allows in one sample."""
        px, py = self._position
        self._position = (x, y)
        self.blocks = (self.blocks[1], self.grid.block(self.grid.cell(x, y)))
        return math.hypot(x - px, y - py) > self.grid.max_step_m

    def awaits(self, cell: Cell) -> bool:
        """Whether a packet sent from ``cell`` during the running sample is sure to
        arrive (the lockstep barrier waits for it)."""
        return cell in self.blocks[0]


def grid_for(config: RunConfig) -> CellGrid | None:
    """The cells of the run ``config``: sized by its channel's maximum range and its
    gliders' input bounds; ``None`` when the channel has no maximum range or
    ``channel.cells`` is off."""
    channel = config.channel
    if not channel.cells or channel.max_range_m is None:
        return None
    lim = config.controller.settings().limits
    step = math.hypot(max(abs(lim.v_min), abs(lim.v_max)), max(abs(lim.s_min), abs(lim.s_max)))
    return CellGrid.for_motion(channel.max_range_m, step)
