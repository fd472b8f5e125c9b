"""Membership views: silence, suspicion, vouches, refutation, departure, convergence."""

from __future__ import annotations

from fleet_agents.health.membership import GONE_INCARNATION, Membership
from fleet_agents.wire.messages import FaultStatus, MemberState, ViewEntry

P = 5


def _hear(
    m: Membership,
    sender: int,
    k: int,
    inc: int = 0,
    view: tuple = (),
    status: FaultStatus = FaultStatus.OK,
) -> None:
    m.heard(sender, k, inc, status, view, k)


def test_silence_suspects_at_two_samples_and_faults_at_p() -> None:
    m = Membership(1, [1, 2, 3], P)
    m.start(0)
    for k in range(1, 10):
        _hear(m, 3, k)  # 3 keeps talking, 2 is silent from the start
        m.judge(k)
        if k < 2:
            assert m.members[2].state == MemberState.ALIVE
        elif k < P:
            assert m.members[2].state == MemberState.SUSPECT
        else:
            assert m.faulty() == {2}
    kinds = [e.kind for e in m.drain_events()]
    assert kinds == ["suspected", "faulty"]


def test_a_vouch_keeps_a_vehicle_alive_through_a_bad_link() -> None:
    """1 cannot hear 2, but 3 hears 2 and vouches for it: no false fault."""
    m = Membership(1, [1, 2, 3], P)
    m.start(0)
    for k in range(1, 20):
        vouch = (ViewEntry(vehicle=2, state=MemberState.ALIVE, incarnation=0),)
        _hear(m, 3, k, view=vouch)
        m.judge(k)
    assert m.faulty() == frozenset()


def test_refutation_and_readmission() -> None:
    m = Membership(1, [1, 2], P)
    m.start(0)
    for k in range(1, P + 1):
        m.judge(k)
    assert m.faulty() == {2}
    _hear(m, 2, 7, inc=0)  # stale incarnation: still faulty
    assert m.faulty() == {2}
    _hear(m, 2, 8, inc=1)  # 2 refuted the claim: re-admitted
    assert m.faulty() == frozenset()
    # and this agent refutes a claim about itself
    _hear(m, 2, 9, inc=1, view=(ViewEntry(vehicle=1, state=MemberState.FAULTY, incarnation=0),))
    assert m.incarnation == 1
    assert any(e.kind == "refuted" for e in m.drain_events())


def test_faulty_claims_spread_and_departures_are_final() -> None:
    m = Membership(1, [1, 2, 3], P)
    m.start(0)
    _hear(m, 3, 1, view=(ViewEntry(vehicle=2, state=MemberState.FAULTY, incarnation=0),))
    assert m.faulty() == {2}
    m.fault_notice(3, 2)
    assert m.members[3].incarnation == GONE_INCARNATION
    _hear(m, 3, 3, inc=30)  # nothing brings a departed vehicle back
    assert 3 in m.faulty()
    _hear(m, 2, 3, status=FaultStatus.ESCAPING)
    assert m.faulty() == {2, 3}


def test_views_converge_within_three_samples_after_a_partition_heals() -> None:
    """Five agents, all hearing each other, split {1,2} | {3,4,5} for 10 samples."""
    ids = [1, 2, 3, 4, 5]
    agents = {v: Membership(v, ids, P) for v in ids}
    for a in agents.values():
        a.start(0)
    group = {1: 0, 2: 0, 3: 1, 4: 1, 5: 1}
    heal = 30
    for k in range(1, 45):
        sent = {v: (a.incarnation, a.view(k - 1)) for v, a in agents.items()}
        for r, a in agents.items():
            for s, (inc, view) in sent.items():
                if s != r and (k < 10 or k >= heal or group[s] == group[r]):
                    a.heard(s, k - 1, inc, FaultStatus.OK, view, k)
            a.judge(k)
        if 10 + P < k < heal:
            assert agents[1].faulty() == {3, 4, 5}
            assert agents[3].faulty() == {1, 2}
        if k >= heal + 3:
            assert all(a.faulty() == frozenset() for a in agents.values()), k
