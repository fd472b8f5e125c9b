"""Spatial cells: a modem hears its neighbours, not the fleet, and misses nothing in range.

Geometry (every point within a cell's side of a glider lies in the 3 x 3 block around
it), the tracker that keeps the previous block subscribed, the modem on the in-memory
bus (keys, subscriptions that follow the glider, which packets are decided), and the
in-process engine with cells on and off on a fleet whose vehicles do not all reach each
other: the same flight, and the same decisions for every packet sent from within reach.
"""

from __future__ import annotations

import math
from pathlib import Path

import hypothesis.strategies as st
import pandas as pd
import pytest
from hypothesis import given

from channel_models import Channel, ChannelParams
from fleet_agents.comm.bus import FleetKeys, InMemoryHub
from fleet_agents.comm.cells import CellGrid, CellTracker, grid_for
from fleet_agents.comm.shim import AcousticShim, ShimRecord
from fleet_agents.config import load_config
from fleet_agents.errors import ArgumentError
from fleet_agents.wire import messages as m
from fleet_agents.wire.codec import Codec
from orchestrator.inprocess import run_inprocess

ROOT = Path(__file__).resolve().parents[1]
KEYS = FleetKeys("cells-test")
CODEC = Codec(b"cells-test-key-0123456789", horizon=5)
PROFILE = tuple((0.3, 0.0, 0.0) for _ in range(5))
GRID = CellGrid(range_m=100.0, margin_m=8.0)  # cells of 108 m, decided within 104 m

coordinate = st.floats(-1e6, 1e6, allow_nan=False)


@given(coordinate, coordinate, st.floats(0.0, 1.0), st.floats(-math.pi, math.pi))
def test_every_point_within_a_side_of_a_glider_is_in_the_block_around_it(
    x: float, y: float, fraction: float, bearing: float
) -> None:
    r = fraction * GRID.size_m * (1 - 1e-9)
    qx, qy = x + r * math.cos(bearing), y + r * math.sin(bearing)
    assert GRID.cell(qx, qy) in GRID.block(GRID.cell(x, y))


@given(coordinate, coordinate, coordinate, coordinate)
def test_a_point_outside_the_block_is_farther_than_a_side(
    x: float, y: float, dx: float, dy: float
) -> None:
    qx, qy = x + dx / 1e3, y + dy / 1e3
    if GRID.cell(qx, qy) not in GRID.block(GRID.cell(x, y)):
        assert math.hypot(qx - x, qy - y) > GRID.size_m


def test_a_block_is_the_nine_cells_around_one() -> None:
    assert GRID.cell(0.0, 0.0) == (0, 0)
    assert GRID.cell(-0.001, 107.999) == (-1, 0)
    assert GRID.cell(108.0, -108.0) == (1, -1)
    assert GRID.block((0, 0)) == {(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)}
    assert (GRID.size_m, GRID.keep_m, GRID.max_step_m) == (108.0, 104.0, 2.0)


@pytest.mark.parametrize(
    ("range_m", "margin_m", "message"),
    [
        (0.0, 8.0, "range_m: expected a finite number > 0, got 0.0"),
        (100.0, math.inf, "margin_m: expected a finite number > 0, got inf"),
        ("100", 8.0, "range_m: expected a number, got '100'"),
    ],
)
def test_a_bad_grid_is_refused(range_m: object, margin_m: object, message: str) -> None:
    with pytest.raises(ArgumentError, match=message):
        CellGrid(range_m, margin_m)  # type: ignore[arg-type]


def test_the_tracker_keeps_the_previous_block_and_waits_only_for_it() -> None:
    tracker = CellTracker(GRID, 1.0, 1.0)
    assert tracker.listening == GRID.block((0, 0))
    assert not tracker.move(2.5, 1.0)  # 1.5 m: within the margin's step
    assert tracker.move(120.0, 1.0)  # 117.5 m in a sample: more than the grid allows
    assert tracker.blocks == (GRID.block((0, 0)), GRID.block((1, 0)))
    assert tracker.listening == GRID.block((0, 0)) | GRID.block((1, 0))
    assert tracker.awaits((-1, 0))  # in the block held through this sample
    assert not tracker.awaits((2, 0))  # in the new block only: not waited for
    tracker.move(121.0, 1.0)
    assert tracker.listening == GRID.block((1, 0))


def test_the_run_config_sizes_the_cells_by_range_and_input_bounds() -> None:
    paper = load_config(ROOT / "configs" / "paper.yaml")
    grid = grid_for(paper)
    assert grid is not None
    step = math.hypot(0.5, 0.1)  # the paper's v_max, s_max (m per sample)
    assert grid.range_m == 2000.0
    assert grid.margin_m == pytest.approx(8 * step)
    assert grid_for(load_config(ROOT / "configs" / "paper.yaml", ["channel.cells=false"])) is None
    unlimited = load_config(ROOT / "configs" / "paper.yaml", ["channel.max_range_m=null"])
    assert grid_for(unlimited) is None


# -- the modem --------------------------------------------------------------------------


def _modems(
    ids: tuple[int, ...], start: dict[int, tuple[float, float]]
) -> tuple[InMemoryHub, dict[int, AcousticShim], list[ShimRecord], list[str]]:
    hub = InMemoryHub()
    channel = Channel(ChannelParams(bitrate_bps=2000.0, max_range_m=GRID.range_m), 3)
    records: list[ShimRecord] = []
    keys: list[str] = []
    hub.bus().subscribe(f"{KEYS.root}/acoustic/**", lambda key, _p: keys.append(key))
    shims = {}
    for v in ids:
        shim = AcousticShim(
            hub.bus(), KEYS, CODEC, channel, v, on_record=records.append, cells=GRID
        )
        for key in shim.subscriptions:
            shim.bus.subscribe(key, shim.on_payload)
        shim.listen(lambda expr, s=shim: s.bus.subscribe(expr, s.on_payload), start[v])
        shims[v] = shim
    return hub, shims, records, keys


def _state(sender: int, sample: int) -> m.StateBroadcast:
    return m.StateBroadcast(sender=sender, sample=sample, pose=(0.0, 0.0, 0.0), profile=PROFILE)  # type: ignore[arg-type]


def test_a_modem_sends_on_its_cell_and_hears_only_the_cells_around_it() -> None:
    """Receiver 1 at the origin. Sender 2 at 90 m: in range, delivered. Sender 3 at
    103 m: beyond the range but within reach of the cells, decided and recorded
    out_of_range. Sender 4 at 200 m, in the next cell but one: the bus brings it (cell
    1 is in the block), but it is farther than ``keep``: not decided, counted. Sender 5
    at 400 m: not even brought."""
    at = {1: (0.0, 0.0), 2: (90.0, 0.0), 3: (103.0, 0.0), 4: (200.0, 0.0), 5: (400.0, 0.0)}
    _, shims, records, keys = _modems((1, 2, 3, 4, 5), at)
    for v in (2, 3, 4, 5):
        assert shims[v].send(_state(v, 0), 0.0, at[v]) == 0
    assert keys == [KEYS.acoustic_from(0, 0, 2), KEYS.acoustic_from(0, 0, 3)] + [
        KEYS.acoustic_from(1, 0, 4),
        KEYS.acoustic_from(3, 0, 5),
    ]
    got = shims[1].collect(0.99, at[1])
    assert [g.sender for g in got] == [2]  # type: ignore[attr-defined]
    mine = [r for r in records if r.receiver == 1]
    assert sorted((r.sender, r.reason) for r in mine) == [(2, "delivered"), (3, "out_of_range")]
    assert shims[1].stats["beyond_cells"] == 1  # sender 4; sender 5 never arrived
    assert shims[1].stats["envelopes_heard"] == 3


def test_a_modem_moves_its_subscriptions_with_its_glider_and_drops_the_old_ones() -> None:
    hub, shims, _, _ = _modems((1, 2), {1: (0.0, 0.0), 2: (0.0, 0.0)})
    one = shims[1]
    listened = {e[0] for e in hub._subs if e[2] is one.bus}
    assert listened == {KEYS.acoustic_cell(*c) for c in GRID.block((0, 0))} | {KEYS.chaos}
    one.collect(1.0, (110.0, 0.0))  # into cell (1, 0): both blocks
    listened = {e[0] for e in hub._subs if e[2] is one.bus}
    both = GRID.block((0, 0)) | GRID.block((1, 0))
    assert listened == {KEYS.acoustic_cell(*c) for c in both} | {KEYS.chaos}
    one.collect(2.0, (111.0, 0.0))  # the block of (0, 0) is no longer needed
    listened = {e[0] for e in hub._subs if e[2] is one.bus}
    assert listened == {KEYS.acoustic_cell(*c) for c in GRID.block((1, 0))} | {KEYS.chaos}
    assert one.stats["cell_margin_exceeded"] == 1  # 110 m in one sample


def test_what_a_modem_decides_does_not_depend_on_what_the_transport_brought() -> None:
    """A packet sent from beyond ``keep`` is neither decided nor recorded, whether the
    bus brought it or not: the decisions are a function of the positions alone."""
    at = {1: (0.0, 0.0), 2: (50.0, 0.0), 4: (200.0, 0.0)}
    outcomes = []
    for deliver_far in (True, False):
        _, shims, records, _ = _modems((1, 2, 4), at)
        shims[2].send(_state(2, 0), 0.0, at[2])
        env = m.AcousticEnvelope(
            sender=4, seq=0, time_s=0.0, position=at[4], frame=CODEC.encode(_state(4, 0))
        )
        if deliver_far:
            shims[1].take_envelope(env)
        got = shims[1].collect(0.99, at[1])
        outcomes.append(([g.sender for g in got], [r.row() for r in records if r.receiver == 1]))  # type: ignore[attr-defined]
    assert outcomes[0] == outcomes[1]
    assert outcomes[0][0] == [2]


# -- the engine ---------------------------------------------------------------------------

# a wedge 10 m apart with modems that reach 27 m: a glider hears only its neighbours (14 m
# apart on an arm; 28 m, two apart, is beyond the range but within the cells' reach),
# and the fleet's 0.3 m per sample carries some of them across cell borders
SPREAD = (
    "fleet.vehicles=9",
    "fleet.shape.along=10.0",
    "fleet.shape.across=10.0",
    "channel.max_range_m=27.0",
    "run.samples=80",
)


def test_cells_change_nothing_but_the_records_of_packets_that_could_not_reach(
    tmp_path: Path,
) -> None:
    base = ROOT / "configs" / "fleet10.yaml"
    on = run_inprocess(load_config(base, list(SPREAD)), tmp_path / "on", figures=False)
    off = run_inprocess(
        load_config(base, [*SPREAD, "channel.cells=false"]), tmp_path / "off", figures=False
    )
    assert (on.run_dir / "telemetry.csv").read_bytes() == (
        off.run_dir / "telemetry.csv"
    ).read_bytes()
    grid = grid_for(load_config(base, list(SPREAD)))
    assert grid is not None
    with_cells = pd.read_csv(on.run_dir / "channel.csv")
    without = pd.read_csv(off.run_dir / "channel.csv")
    reachable = without[without.distance_m <= grid.keep_m].reset_index(drop=True)
    pd.testing.assert_frame_equal(with_cells, reachable)
    # the fleet really is spread: most packets could not reach most modems
    assert len(with_cells) < 0.6 * len(without)
    assert (with_cells.reason == "out_of_range").any()  # between the range and keep
