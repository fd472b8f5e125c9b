"""Substitution and re-formation: the paper's case, rules (i)-(ii), properties, matrices."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet_agents.errors import ArgumentError
from fleet_agents.formation.hierarchy import (
    ShapeSet,
    adjacency_matrix,
    descendants,
    formation_for,
    incidence_matrix,
    matrix_substitution,
    remove_vehicle,
)
from fleet_agents.formation.shapes import Shape

WEDGE5 = ShapeSet(5)


def test_paper_case_v2_fails_and_v4_takes_its_slot() -> None:
    f = formation_for(WEDGE5, {2})
    assert f.slot(4) == 2
    assert f.leader(4) == 1
    assert f.substitutions[0].substitute == 4
    assert f.assignment == (1, 4, 3, 5)
    assert f.shape is not None
    assert f.shape.size == 4


def test_rule_i_fewest_descendants_then_rule_ii_lowest_number() -> None:
    # slot 1 has children 2 (with two descendants) and 3 (with none): rule (i) picks 3
    shape = Shape((0, 1, 1, 2, 2), np.zeros((5, 3)))
    _, sub = remove_vehicle(shape, [1, 2, 3, 4, 5], 1)
    assert sub.substitute == 3
    # equal descendants: rule (ii) picks the lower vehicle number, wherever it sits
    shape = Shape((0, 1, 1), np.zeros((3, 3)))
    _, sub = remove_vehicle(shape, [1, 7, 4], 1)
    assert sub.substitute == 4


def test_recursive_refill_down_to_a_leaf() -> None:
    chain = Shape((0, 1, 2, 3), np.zeros((4, 3)))  # a column 1 <- 2 <- 3 <- 4
    remaining, sub = remove_vehicle(chain, [1, 2, 3, 4], 1)
    assert remaining == [2, 3, 4]
    assert sub.chain == ((2, 2, 1), (3, 3, 2), (4, 4, 3))


def test_order_of_faults_would_matter_but_the_set_does_not() -> None:
    """docs/DESIGN.md, section 4: applied in fault order, 6 of the 20 ordered pairs of
    removals from a wedge of 5 end in different formations; as a set they cannot."""
    differ = 0
    for a, b in itertools.permutations(range(1, 6), 2):
        first, _ = remove_vehicle(WEDGE5.shape(5), [1, 2, 3, 4, 5], a)
        ab, _ = remove_vehicle(WEDGE5.shape(4), first, b)
        first, _ = remove_vehicle(WEDGE5.shape(5), [1, 2, 3, 4, 5], b)
        ba, _ = remove_vehicle(WEDGE5.shape(4), first, a)
        differ += ab != ba
        assert formation_for(WEDGE5, [a, b]) == formation_for(WEDGE5, [b, a])
    # 6 ordered pairs (3 unordered ones, in both orders) end differently from the other order
    assert differ == 6


@st.composite
def shape_sets(draw: st.DrawFn) -> ShapeSet:
    size = draw(st.integers(1, 12))
    shapes = {}
    for n in range(1, size + 1):
        parents = [0] + [draw(st.integers(1, s - 1)) for s in range(2, n + 1)]
        offsets = np.array(
            draw(st.lists(st.tuples(*[st.floats(-5, 5)] * 3), min_size=n, max_size=n))
        )
        shapes[n] = Shape(tuple(parents), offsets)
    return ShapeSet(size, shapes)


@settings(max_examples=300, deadline=None)
@given(shape_sets(), st.data())
def test_properties_over_random_shapes_and_removals(shapes: ShapeSet, data: st.DataObject) -> None:
    removed = data.draw(st.sets(st.integers(1, shapes.size)))
    f = formation_for(shapes, removed)
    survivors = set(range(1, shapes.size + 1)) - removed
    assert set(f.assignment) == survivors  # a tree over exactly the survivors
    if survivors:
        roots = [v for v in f.assignment if f.leader(v) == 0]
        assert roots == [f.assignment[0]]  # one root, following V0
        for v in survivors:
            leader = f.leader(v)
            assert leader == 0 or leader in survivors  # exactly one leader, alive
            # following the leaders always reaches V0: no cycle
            seen, cur = set(), v
            while cur != 0:
                assert cur not in seen
                seen.add(cur)
                cur = f.leader(cur)  # type: ignore[assignment]
    # any order of learning the faults, and restoring them, gives back the same answers
    order = data.draw(st.permutations(sorted(removed)))
    assert formation_for(shapes, order) == f
    assert formation_for(shapes, set()).assignment == tuple(range(1, shapes.size + 1))
    if removed:
        back = data.draw(st.sets(st.sampled_from(sorted(removed))))
        assert formation_for(shapes, removed - back) == formation_for(shapes, set(removed) - back)


def _substituted_slots(
    assignment: list[int], chain: tuple[tuple[int, int, int], ...], start: int
) -> list[int | None]:
    slots: list[int | None] = list(assignment)
    s = start
    for moving, from_slot, to_slot in chain:
        slots[to_slot - 1] = moving
        s = from_slot
    slots[s - 1] = None
    return slots


@settings(max_examples=300, deadline=None)
@given(shape_sets(), st.data())
def test_matrix_forms_agree_with_the_graph_operation(shapes: ShapeSet, data: st.DataObject) -> None:
    n = shapes.size
    if n < 2:
        return
    shape = shapes.shape(n)
    assignment = data.draw(st.permutations(list(range(1, n + 1))))
    faulty = data.draw(st.sampled_from(assignment))
    labels = sorted(assignment)
    edges = [v for s, v in enumerate(assignment, start=1) if s > 1]
    a = adjacency_matrix(shape, assignment, labels)
    c = incidence_matrix(shape, assignment, labels, edges)
    _, sub = remove_vehicle(shape, assignment, faulty)
    a_new, c_full, c_new = matrix_substitution(a, c, labels, edges, sub)
    # the graph after the substitution (before re-mapping onto the shape for n-1)
    slots = _substituted_slots(assignment, sub.chain, sub.slot)
    survivors = [v for v in labels if v != faulty]
    idx = {v: i for i, v in enumerate(survivors)}
    expected_a = np.zeros((n - 1, n - 1))
    for s, v in enumerate(slots, start=1):
        parent = shape.parent(s)
        if v is not None and parent and slots[parent - 1] is not None:
            expected_a[idx[slots[parent - 1]], idx[v]] = 1.0  # type: ignore[index]
    np.testing.assert_array_equal(a_new, expected_a)
    # incidence: every surviving edge still goes from leader to follower
    assert c_full.shape == (n, n - 2)
    for e in range(c_new.shape[1]):
        col = c_new[:, e]
        assert sorted(col.tolist()).count(1.0) == 1
        assert sorted(col.tolist()).count(-1.0) == 1
        src, dst = int(np.argmax(col)), int(np.argmin(col))
        assert expected_a[src, dst] == 1.0
    assert int(abs(c_new).sum()) == 2 * int(expected_a.sum())


def test_descendants_and_bad_input() -> None:
    shape = WEDGE5.shape(5)
    assert [descendants(shape, s) for s in range(1, 6)] == [4, 1, 1, 0, 0]
    with pytest.raises(ArgumentError, match=r"removed: expected vehicle ids in 1..5, got \[9\]"):
        formation_for(WEDGE5, {9})
    with pytest.raises(ArgumentError, match="expected a shape of 3 slots"):
        ShapeSet(5, {3: WEDGE5.shape(2)})
    assert formation_for(WEDGE5, range(1, 6)).assignment == ()


def test_fleet_formation_cli(capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from orchestrator.cli import main

    assert main(["formation", "configs/paper.yaml", "--fail", "2,5", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["removed"] == [2, 5]
    assert [(v["vehicle"], v["slot"], v["leader"]) for v in data["vehicles"]] == [
        (1, 1, 0),
        (4, 2, 1),
        (3, 3, 1),
    ]
    assert data["substitutions"][0] == {
        "faulty": 2,
        "slot": 2,
        "substitute": 4,
        "chain": [[4, 4, 2]],
    }
    assert main(["formation", "configs/paper.yaml", "--fail", "x"]) == 2


# -- what a shape asks of its slots in V0's turns ---------------------------------------


def test_a_slot_asks_the_speed_of_its_place_in_the_turning_shape() -> None:
    """Straight on, every slot flies at V0's speed with no sway; turning left at w, a
    slot at r (V0's frame) flies at v - w r_y and slides at w r_x: the wedge's left
    (inner) slots slow down, the right ones speed up, and the rear ones slide outwards."""
    from fleet_agents.formation.shapes import place_formation, slot_velocities, wedge

    shape = wedge(5)
    straight = slot_velocities(shape, np.tile([0.3, 0.0, 0.0], (4, 1)))
    np.testing.assert_allclose(straight[..., 0], 0.3)
    np.testing.assert_allclose(straight[..., 1], 0.0)
    w = 0.03
    turning = slot_velocities(shape, np.tile([0.3, 0.0, w], (4, 1)))
    r = place_formation(shape, np.zeros(3))
    np.testing.assert_allclose(turning[:, 0, 0], 0.3 - w * r[:, 1])
    np.testing.assert_allclose(turning[:, 0, 1], w * r[:, 0])
    assert turning[3, 0, 0] < 0.3 < turning[4, 0, 0]  # slot 4 on the left, 5 on the right
    with pytest.raises(ArgumentError, match=r"u_leader: expected shape \(K, 3\), got \(4,\)"):
        slot_velocities(shape, np.zeros(4))


def test_a_formation_held_in_a_steady_turn_flies_what_its_slots_ask() -> None:
    """The closed loop (ideal links, no noise, bounds wide enough not to bind) settles in
    a steady left turn into the inputs :func:`slot_velocities` gives, within 5 mm/s (the
    effort weight μ keeps a small offset)."""
    from fleet_agents.control.params import InputLimits, MpcSettings
    from fleet_agents.formation.shapes import slot_velocities, wedge
    from fleet_agents.simulation import simulate_formation

    shape = wedge(5)
    ref = np.tile([0.3, 0.0, 0.02], (305, 1))
    wide = MpcSettings(limits=InputLimits(v_min=0.0, v_max=1.0, s_min=-0.5, s_max=0.5, w_max=0.2))
    run = simulate_formation(
        shape, ref, settings=wide, noise_std=(0, 0, 0), initial_error_std=(0, 0, 0), samples=300
    )
    need = slot_velocities(shape, ref[:300])
    np.testing.assert_allclose(run.inputs[-1, :, :2], need[:, -1], atol=5e-3)
    assert abs(need[:, -1, 1]).max() > 0.1  # the sway this turn asks is not small


def test_fleet_formation_says_which_slots_the_turns_ask_too_much_of(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import json

    from orchestrator.cli import main

    assert main(["formation", "configs/paper.yaml", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["bounds"] == {"v_min": 0.2, "v_max": 0.5, "s_max": 0.1}
    need = {v["slot"]: v["demand"] for v in data["vehicles"]}
    assert need[1]["surge_min"] >= 0.3  # right behind V0
    assert need[4]["surge_min"] < 0.2  # the inner rear slot, in the sharpest turns
    assert need[4]["samples_off_v_bounds"] > 0
    assert main(["formation", "configs/paper.yaml"]) == 0
    err = capsys.readouterr().err
    assert "warning: in V0's turns the shape asks a surge outside 0.2-0.5 m/s of slot 4 at" in err
    assert main(["formation", "configs/paper.yaml", "--set", "reference={kind: straight}"]) == 0
    assert "warning" not in capsys.readouterr().err
