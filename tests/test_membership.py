"""Membership views: silence, suspicion, vouches, refutation, departure, convergence."""

from __future__ import annotations

from collections.abc import Iterable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleet_agents.health.membership import Membership, epoch_of, newer, next_incarnation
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
    assert m.members[3].state == MemberState.GONE
    for inc in (1, 100, 200, 255):  # nothing brings a departed vehicle back
        _hear(m, 3, 3, inc=inc)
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


def test_incarnations_are_serial_numbers_that_wrap() -> None:
    """RFC 1982 arithmetic on 8 bits: 0 follows 255 and is newer than it."""
    assert next_incarnation(255) == 0
    assert newer(0, 255)
    assert newer(1, 0)
    assert not newer(0, 1)
    assert not newer(5, 5)
    assert newer(127, 0)
    assert not newer(128, 0)  # half the circle away: not comparable, not newer
    for a in range(256):
        b = next_incarnation(a)
        assert newer(b, a)
        assert not newer(a, b)


def test_refutation_goes_on_past_the_wrap_for_ever() -> None:
    """A long lossy mission: a vehicle is falsely claimed faulty 1000 times; every claim
    is refuted and every refutation re-admits it (no cap, no stuck verdict)."""
    me, other = Membership(1, [1, 2], P), Membership(2, [1, 2], P)
    me.start(0)
    other.start(0)
    for i in range(1000):
        k = 10 * i + 1
        claim = ViewEntry(vehicle=1, state=MemberState.FAULTY, incarnation=me.incarnation)
        # vehicle 2 held 1 faulty at 1's current incarnation, and says so
        other.members[1].state = MemberState.FAULTY
        other.members[1].incarnation = me.incarnation
        me.heard(2, k, other.incarnation, FaultStatus.OK, (claim,), k)
        assert me.incarnation == (i + 1) % 256  # refuted, wrapping after 255
        other.heard(1, k + 1, me.incarnation, FaultStatus.OK, (), k + 1)
        assert other.faulty() == frozenset(), i  # re-admitted every time
    assert [e.kind for e in me.drain_events()].count("refuted") == 1000


def test_own_evidence_beats_a_claim_heard_from_another() -> None:
    """1 hears 2 itself; 3 claims 2 faulty: 1 keeps 2 and vouches for it."""
    m = Membership(1, [1, 2, 3], P)
    m.start(0)
    for k in range(1, 4):
        _hear(m, 2, k)
        _hear(m, 3, k)
        m.judge(k)
    claim = (ViewEntry(vehicle=2, state=MemberState.FAULTY, incarnation=0),)
    _hear(m, 3, 4, view=claim)
    assert m.faulty() == frozenset()
    assert any(e.kind == "ignored" for e in m.drain_events())
    assert ViewEntry(vehicle=2, state=MemberState.ALIVE, incarnation=0) in m.view(4)
    # once 1 has not heard 2 for the suspicion window itself, the claim stands
    for k in range(5, 7):
        _hear(m, 3, k)
        m.judge(k)
    _hear(m, 3, 7, view=claim)
    assert m.faulty() == {2}


@pytest.mark.parametrize("vehicles", [3, 5, 8])
def test_a_vehicle_that_hears_almost_nobody_spreads_no_verdicts(vehicles: int) -> None:
    ids = list(range(1, vehicles + 1))
    m = Membership(1, ids, P)
    m.start(0)
    talkers = ids[1 : 1 + (vehicles - 2) // 2]  # fewer than half of the others
    for k in range(1, 2 * P):
        for v in talkers:
            _hear(m, v, k)
        m.judge(k)
    silent = set(ids[1:]) - set(talkers)
    assert m.faulty() == silent  # it judges for itself ...
    assert not m.healthy(2 * P - 1)
    assert all(e.state != MemberState.FAULTY for e in m.view(2 * P - 1))  # ... no verdict
    # a departure is still news worth spreading
    m.fault_notice(ids[-1], 2 * P)
    assert ViewEntry(vehicle=ids[-1], state=MemberState.GONE, incarnation=0) in m.view(2 * P)


@pytest.mark.parametrize("vehicles", [3, 5, 8])
def test_a_vehicle_that_hears_half_the_fleet_spreads_its_verdicts(vehicles: int) -> None:
    ids = list(range(1, vehicles + 1))
    m = Membership(1, ids, P)
    m.start(0)
    talkers = ids[1 : 1 + -(-(vehicles - 1) // 2)]  # at least half of the others
    for k in range(1, 2 * P):
        for v in talkers:
            _hear(m, v, k)
        m.judge(k)
    assert m.healthy(2 * P - 1)
    claims = {e.vehicle for e in m.view(2 * P - 1) if e.state == MemberState.FAULTY}
    assert claims == set(ids[1:]) - set(talkers)


def _lossy_history(m: Membership, samples: int, lost_every: int) -> None:
    """Vehicles 2..n are heard at every sample except every ``lost_every``-th one."""
    for k in range(1, samples + 1):
        for v in m.members:
            if k % lost_every:
                _hear(m, v, k)
        m.judge(k)


def test_the_faulty_timeout_is_p_on_a_clean_channel_and_grows_with_the_miss_rate() -> None:
    clean = Membership(1, [1, 2, 3, 4], P)
    clean.start(0)
    _lossy_history(clean, 8 * P, lost_every=10**6)
    assert clean.timeout() == P
    lossy = Membership(1, [1, 2, 3, 4], P)
    lossy.start(0)
    _lossy_history(lossy, 8 * P, lost_every=2)  # half the broadcasts missed
    assert lossy.faulty() == frozenset()  # no one silent for long: nobody out
    assert lossy.timeout() == P * (1 + 2)  # floor(5 * 0.5) = 2
    # vehicle 4 falls silent: out only after the longer timeout
    k0 = 8 * P
    last = k0 - 1  # (k0 is even: its broadcast of k0 was lost)
    for k in range(k0 + 1, k0 + 3 * P + 1):
        _hear(lossy, 2, k)
        _hear(lossy, 3, k)
        lossy.judge(k)
        silence = k - last
        assert (4 in lossy.faulty()) == (silence >= lossy.timeout()), k
    assert lossy.faulty() == {4}


def test_a_new_fault_on_a_clean_channel_is_found_within_p() -> None:
    """The newest horizon is left out of the miss rate: vehicles falling silent now do
    not lengthen the timeout that judges them."""
    m = Membership(1, [1, 2, 3, 4, 5], P)
    m.start(0)
    _lossy_history(m, 8 * P, lost_every=10**6)
    k0 = 8 * P
    for k in range(k0 + 1, k0 + P + 1):  # 4 and 5 die at once; 2 and 3 go on
        _hear(m, 2, k)
        _hear(m, 3, k)
        m.judge(k)
    assert m.faulty() == {4, 5}


def test_after_a_gap_the_channel_history_starts_again() -> None:
    m = Membership(1, [1, 2, 3], P)
    m.start(0)
    _lossy_history(m, 8 * P, lost_every=2)
    assert m.timeout() > P
    m.start(100, listen=True)  # it was stopped: what it missed is no loss
    assert m.timeout() == P


def test_the_epoch_is_the_removed_set_itself_in_fleets_of_up_to_eight() -> None:
    """Agreement compares epochs, so two different hierarchies must not share one: in a
    fleet of at most 8 the epoch is the set (bit v - 1), every subset its own; in larger
    fleets it is a digest (the CRC-32 low byte, in which {1, 2} and {3} collide)."""
    subsets = [{v for v in range(1, 9) if mask >> (v - 1) & 1} for mask in range(256)]
    assert sorted(epoch_of(s, 8) for s in subsets) == list(range(256))
    assert epoch_of({1, 2}, 5) != epoch_of({3}, 5)
    assert epoch_of({1, 2}, 12) == epoch_of({3}, 12) == 155  # the digest's collision
    m = Membership(2, [1, 2, 3, 4, 5], horizon=5)
    for k in range(12):
        m.heard(1, k, 0, FaultStatus.OK, (), k)
        m.judge(k)
    assert m.faulty() == {3, 4, 5}
    assert m.epoch() == 0b11100


@pytest.mark.parametrize("stagger", [0, 1])
def test_a_minority_has_no_quorum_when_the_majority_goes_quiet_a_sample_apart(
    stagger: int,
) -> None:
    """A partition {2, 4} | {1, 3, 5}: 2 hears 4 only. The broadcasts of one sample
    reach it up to a sample apart, so 3 may go FAULTY a sample after 1 and 5 (random
    schedule 821). At the sample 1 and 5 go FAULTY, 2 must already have no quorum: it
    would otherwise re-form, in a minority, for that sample."""
    m = Membership(2, [1, 2, 3, 4, 5], P)
    m.start(0)
    cut = 10
    for k in range(1, cut + P + 3):
        _hear(m, 4, k)
        for v in (1, 5):
            if k < cut:
                _hear(m, v, k)
        if k < cut + stagger:
            _hear(m, 3, k)
        m.judge(k)
        if k < cut + P - 2:
            assert m.quorum(k), k  # all four still counted
        if m.faulty() & {1, 5}:
            assert not m.quorum(k), (k, m.faulty())
    assert m.faulty() >= {1, 5}


@pytest.mark.parametrize(("fleet", "agreed"), [(3, {1, 2, 3}), (4, {1, 3, 4}), (5, {1, 3, 4, 5})])
def test_the_formation_agreed_on_never_shrinks_below_three(fleet: int, agreed: set[int]) -> None:
    """V2 falls silent and is held faulty; the commit drops it, except where that would
    leave two voters: two have no majority once either is lost, and only a majority of
    them could change them again (random schedule 1226: a fleet of three left out of the
    plane for good). Kept at three, V3 holds a quorum with V1 while it lasts, and loses
    it when V1 falls silent too."""
    m = Membership(3, list(range(1, fleet + 1)), P)
    m.start(0)
    others = [v for v in range(1, fleet + 1) if v not in (2, 3)]
    for k in range(1, 3 * P):
        for v in others:
            _hear(m, v, k)
        m.judge(k)
    assert m.faulty() == {2}
    assert m.quorum(3 * P - 1)
    m.commit()
    assert m.agreed == agreed
    if fleet == 3:
        for k in range(3 * P, 5 * P):
            m.judge(k)  # V1 silent too
        assert not m.quorum(5 * P - 1)


@pytest.mark.parametrize("stepped_down", [True, False])
def test_one_that_stepped_down_readmits_a_rejoining_vehicle_it_hears(stepped_down: bool) -> None:
    """V1 holds V2 faulty at V2's incarnation 2 (V2 fell silent in a partition), and
    now hears V2 say it is REJOINING, still at 2. Stepped down itself, V1 spreads no
    verdicts, so V2 would never hear the claim it must refute: V1 re-admits it on its
    own hearing (random schedule 1451, where views split on V2 and no side ever had a
    majority again). Not stepped down, V1 keeps it out and its view carries the claim."""
    m = Membership(1, [1, 2, 3, 4], P)
    m.start(0)
    _hear(m, 2, 1, inc=2, status=FaultStatus.REJOINING)
    for k in range(1, 2 * P):
        for v in (3, 4):
            _hear(m, v, k)
        m.judge(k)
    assert m.faulty() == {2}
    m.stepped_down = stepped_down
    k = 2 * P
    _hear(m, 2, k, inc=2, status=FaultStatus.REJOINING)
    if stepped_down:
        assert m.faulty() == frozenset()
        assert m.members[2].incarnation == 2
    else:
        assert m.faulty() == {2}
        assert ViewEntry(vehicle=2, state=MemberState.FAULTY, incarnation=2) in m.view(k)


def _silent_two(fleet: int) -> Membership:
    """V1 of ``fleet`` vehicles: V2 fell silent at the start, the others talk."""
    m = Membership(1, list(range(1, fleet + 1)), P)
    m.start(0)
    for k in range(1, 2 * P):
        for v in range(3, fleet + 1):
            _hear(m, v, k)
        m.judge(k)
    assert m.faulty() == {2}
    return m


@pytest.mark.parametrize("fleet", [3, 5, 8])
def test_one_that_stepped_down_still_says_whom_it_does_not_hear(fleet: int) -> None:
    """In its slot V1 spreads its verdict on the silent V2 (FAULTY); stepped down but
    hearing the others it spreads its doubt only (SUSPECT), which no receiver adopts but
    which a mute V2 counts to learn that nobody hears it (random schedule 3782); hearing
    almost nobody, it spreads neither."""
    m = _silent_two(fleet)
    k = 2 * P - 1
    assert ViewEntry(vehicle=2, state=MemberState.FAULTY, incarnation=0) in m.view(k)
    m.stepped_down = True
    assert ViewEntry(vehicle=2, state=MemberState.SUSPECT, incarnation=0) in m.view(k)
    assert all(e.state != MemberState.FAULTY for e in m.view(k))
    later = k + 2 * P  # nobody heard for 2 p samples: bad local health
    m.judge(later)
    assert not m.healthy(later)
    assert all(e.vehicle != 2 for e in m.view(later))


@pytest.mark.parametrize("stepped_down", [True, False])
def test_a_mute_vehicle_counts_a_stepped_down_ones_doubt_and_nobody_adopts_it(
    stepped_down: bool,
) -> None:
    """V2 (mute) hears V1 and V3 doubt it in every broadcast: as verdicts from vehicles
    in their slots, or as doubt from vehicles that stepped down, it is unheard all the
    same. A fourth vehicle, which heard V2 long ago, adopts the verdict but not the
    doubt: that one only asks those who hear V2 to vouch for it."""
    doubter = _silent_two(4)
    doubter.stepped_down = stepped_down
    mute = Membership(2, [1, 2, 3], P)
    mute.start(0)
    for k in range(2 * P, 3 * P):
        for v in (3, 4):
            _hear(doubter, v, k)
        doubter.judge(k)
        view = doubter.view(k)
        assert any(e.vehicle == 2 for e in view)
        for v in (1, 3):
            mute.heard(v, k, 0, FaultStatus.OK, view, k + 1)
        mute.judge(k + 1)
    assert mute.unheard(3 * P)
    other = Membership(4, [1, 2, 3, 4], P)
    other.start(0)
    other.heard(1, 3 * P, 0, FaultStatus.OK, doubter.view(3 * P - 1), 3 * P)
    assert other.faulty() == (frozenset() if stepped_down else {2})


def test_told_waits_for_the_doubt_to_be_out_long_enough_for_a_mute_one_to_learn() -> None:
    """A rejoining vehicle enters only once each vehicle it holds FAULTY unheard has had
    its doubt in every broadcast for the samples a mute one needs to learn that nobody
    hears it, plus one (a frame lost); a vehicle it holds out but hears (it says it is in
    communication fault) and one that left for good need no wait."""
    m = _silent_two(4)
    m.stepped_down = True
    need = max(1, m.timeout() - m.suspect_after - 1) + 2
    start = 2 * P
    told = []
    for k in range(start, start + need + 2):
        for v in (3, 4):
            _hear(m, v, k)
        m.judge(k)
        view = m.view(k)
        m.sent(view, len(view), k)
        told.append(m.told(k))
    assert told == [False] * need + [True, True]
    k = start + need + 2
    m.sent((), 0, k)  # a broadcast without the doubt (listening): the wait restarts
    assert not m.told(k)
    view = m.view(k)
    m.sent(view, 0, k)  # a doubt the frame has no room for cannot be told: no wait
    assert m.told(k)
    m.sent(view, len(view), k + 1)  # told again: the wait restarts
    assert not m.told(k + 1)
    _hear(m, 3, k, status=FaultStatus.COMM_FAULT)  # held out, but heard: no wait for it
    _hear(m, 4, k)
    m.judge(k)
    assert m.faulty() == {2, 3}
    m.fault_notice(2, k)  # and none for one that left for good
    assert m.told(k)


@pytest.mark.parametrize("lag", [1, 2, 3, 4])
def test_a_late_channel_is_not_a_silent_one(lag: int) -> None:
    """Every broadcast heard ``lag`` samples after it was sent: nobody is suspected, the
    agent keeps its quorum and vouches as on a prompt channel; a vehicle that falls
    silent is held FAULTY p samples after its last broadcast was sent, as on a prompt
    channel, plus the lateness (which is when its silence can first be told)."""
    others = [2, 3, 4, 5]
    m = Membership(1, [1, *others], P)
    m.start(0)
    last_sent = 30  # V2's last broadcast
    for k in range(1, 60):
        for v in others:
            sent = k - lag
            if sent >= 0 and (v != 2 or sent <= last_sent):
                m.heard(v, sent, 0, FaultStatus.OK, (), k)
        m.judge(k)
        if lag < k < last_sent + lag:  # (until the first broadcast arrives, it knows no lag)
            assert all(x.state == MemberState.ALIVE for x in m.members.values()), k
            assert m.quorum(k)
            assert m.late == lag - 1
        if k < last_sent + P + lag - 1:
            assert m.members[2].state != MemberState.FAULTY, k
        else:
            assert m.faulty() == {2}, k
    # (before the first broadcast arrives, a channel 3 or more samples late looks silent)
    events = [(e.kind, e.vehicle) for e in m.drain_events() if e.sample > lag]
    assert events == [("suspected", 2), ("faulty", 2)]


def test_one_late_link_does_not_make_the_others_late() -> None:
    """The channel's lateness is the most prompt sender's: V2 heard 3 samples late, the
    others promptly, so the rest are judged as on a prompt channel. V2 is late, not
    silent: its own lateness keeps it from being suspected (before, it was SUSPECT for as
    long as it was late; it learnt from that doubt that nobody heard it and stepped down
    every other sample). Its FAULTY verdict counts from the sample it last sent, as
    everyone's: p samples after that, silent."""
    m = Membership(1, [1, 2, 3, 4], P)
    m.start(0)
    for k in range(3, 20):
        m.heard(2, k - 3, 0, FaultStatus.OK, (), k)
        for v in (3, 4):
            m.heard(v, k - 1, 0, FaultStatus.OK, (), k)
        m.judge(k)
        assert m.late == 0
        assert m.members[2].late == 2
        assert {m.members[v].state for v in (2, 3, 4)} == {MemberState.ALIVE}, k
        assert m.view(k) == ()
    for k in range(20, 30):  # V2's last broadcast was of sample 16
        for v in (3, 4):
            m.heard(v, k - 1, 0, FaultStatus.OK, (), k)
        m.judge(k)
        assert (2 in m.faulty()) == (k >= 16 + P), k


def test_a_vehicle_heard_unevenly_late_is_not_suspected_between_its_late_ones() -> None:
    """V2's broadcasts are reordered: of every four, the first arrives a sample after it
    was sent, the second 3 samples after, the others not at all (overtaken). Its
    lateness for suspicion is the largest over its arrivals within p samples (2), not
    its freshest one's (0): from its first late one on, nobody suspects it in the gap
    after a prompt one (with the freshest's, it was SUSPECT for two samples in every
    four, and a vehicle doubted by a majority that long learns that nobody hears it).
    Silent from sample 40 on, it is FAULTY p samples after the last broadcast heard was
    sent, counted with the channel's lateness (the others, prompt: 0)."""
    m = Membership(1, [1, 2, 3, 4], P)
    m.start(0)
    last = 0
    for k in range(3, 60):
        for v in (3, 4):
            m.heard(v, k - 1, 0, FaultStatus.OK, (), k)
        if k < 40:
            stamp = k - 1 if k % 4 == 1 else k - 3 if k % 4 == 0 else None
            if stamp is not None and stamp > last:
                m.heard(2, stamp, 0, FaultStatus.OK, (), k)
                last = stamp
        m.judge(k)
        assert m.late == 0, k
        if 8 <= k < 40:
            assert m.members[2].state == MemberState.ALIVE, k
        assert (2 in m.faulty()) == (k >= last + P), k


def test_hearing_only_a_late_vehicle_does_not_make_the_channel_late() -> None:
    """A partition's minority: V1 hears only V2, which is 2 samples late, from sample 20;
    V3-V5 were prompt. The channel's lateness stays theirs (0): V1 holds them FAULTY p
    samples after their last broadcasts (of sample 19), as the other side holds V1 and
    V2, not two samples later (with the freshest broadcast's lag for the channel's, it
    took V2's lateness, judged them two samples late and kept a majority for a sample
    after the other side had re-formed without it). It loses its quorum a sample before
    it holds them FAULTY (the quorum's margin)."""
    m = Membership(1, [1, 2, 3, 4, 5], P)
    m.start(0)
    for k in range(3, 40):
        m.heard(2, k - 3, 0, FaultStatus.OK, (), k)
        if k <= 20:
            for v in (3, 4, 5):
                m.heard(v, k - 1, 0, FaultStatus.OK, (), k)
        m.judge(k)
        # theirs while they were heard within p samples (then V2's, when they are out)
        assert m.late == (0 if k <= 20 + P else 2), k
        assert (m.faulty() == {3, 4, 5}) == (k >= 19 + P), k
        assert m.quorum(k) == (k < 19 + P - 1), k


def test_a_modem_that_hears_nothing_keeps_its_lateness_and_finds_the_silence() -> None:
    """Deaf from sample 20 on a channel 2 samples late: the lateness stays 1, and every
    vehicle is held FAULTY p samples after the last broadcast it heard was sent, plus
    that lateness (the last ones, sent at 17, arrived at 19)."""
    m = Membership(1, [1, 2, 3], P)
    m.start(0)
    for k in range(2, 20):
        for v in (2, 3):
            m.heard(v, k - 2, 0, FaultStatus.OK, (), k)
        m.judge(k)
    for k in range(20, 40):
        m.judge(k)
        assert m.late == 1
        if k < 17 + P + 1:
            assert m.faulty() == frozenset(), k
        else:
            assert m.faulty() == {2, 3}, k


# -- a modem slower than a broadcast per sample ------------------------------------------


def _paced_sends(pace: int, phase: int, until: int) -> list[int]:
    """The samples a modem that takes between ``pace - 1`` and ``pace`` sample periods
    per frame puts on the air (it sends the newest broadcast at the first sample it is
    free): gaps of ``pace - 1`` or ``pace``, as a frame of 3.7 periods gives 3, 4, 4, 3."""
    sends, k, i = [], phase, 0
    while k < until:
        sends.append(k)
        k += pace - (1 if pace > 1 and i % 3 == 2 else 0)
        i += 1
    return sends


@pytest.mark.parametrize("pace", [2, 3, 4, 7])
@pytest.mark.parametrize("lag", [1, 2, 4])
def test_a_slow_modem_is_not_a_silent_one(pace: int, lag: int) -> None:
    """Every vehicle heard once every ``pace`` samples (each at its own phase; the lag of
    a frame varies by a sample, as the modem's queue gives), for 40 horizons: nobody is
    suspected, the agent keeps its quorum and its local health, and the timeout stays
    the clean channel's, p broadcasts (a loss tally that expected a broadcast per sample
    would read 1 - 1/pace of them missing); V2 falling silent is held FAULTY p
    broadcasts (p * pace samples) after its last one was sent, plus the channel's
    lateness, as on a prompt channel in samples."""
    others = [2, 3, 4, 5]
    m = Membership(1, [1, *others], P, pace=pace)
    assert m.window(P) == P * pace
    m.start(0)
    end = 40 * P * pace
    last_sent = end // 2  # V2's last broadcast goes out no later
    arrivals: dict[int, list[tuple[int, int]]] = {}
    for v in others:
        for i, sent in enumerate(_paced_sends(pace, v % pace, end)):
            if v == 2 and sent > last_sent:
                break
            arrivals.setdefault(sent + lag + (i % 2), []).append((v, sent))
    v2_last = max(s for at in arrivals.values() for v, s in at if v == 2)
    heard_last = min(a for a, at in arrivals.items() if (2, v2_last) in at)
    assert heard_last > v2_last
    for k in range(1, end):
        for v, sent in arrivals.get(k, []):
            m.heard(v, sent, 0, FaultStatus.OK, (), k)
        m.judge(k)
        if 2 * pace + lag < k < heard_last:
            assert all(x.state == MemberState.ALIVE for x in m.members.values()), k
            assert m.quorum(k), k
            assert m.healthy(k), k
            assert m.timeout() == P * pace, k
        if k < v2_last + lag - 1 + P * pace:  # (the lateness is lag - 1 or lag)
            assert m.members[2].state != MemberState.FAULTY, k
    assert m.faulty() == {2}
    found = next(e.sample for e in m.events if e.kind == "faulty")
    # p broadcasts after its last one was sent, plus the lateness: as on a prompt channel
    assert P * pace + lag - 1 <= found - v2_last <= P * pace + lag, (found, v2_last)


def test_a_slow_modem_on_a_lossy_channel_counts_its_losses_in_broadcasts() -> None:
    """Paced 4 samples a frame and every other frame lost: half the broadcasts missing,
    as on a prompt channel that loses every other one, so the timeout is p (1 + 2)
    broadcasts, in samples 4 times that."""
    pace = 4
    m = Membership(1, [1, 2, 3, 4], P, pace=pace)
    m.start(0)
    for k in range(1, 8 * P * pace + 1):
        if k % pace == 0 and (k // pace) % 2:
            for v in (2, 3, 4):
                m.heard(v, k - 1, 0, FaultStatus.OK, (), k)
        m.judge(k)
    assert m.timeout() == P * pace * (1 + 2)
    assert m.faulty() == frozenset()


@pytest.mark.parametrize("pace", [0, -1, 1.5, True, "2"])
def test_a_pace_that_is_not_a_whole_number_of_samples_is_refused(pace: object) -> None:
    with pytest.raises(ValueError, match=r"pace: expected an integer >= 1 \(samples\), got"):
        Membership(1, [1, 2, 3], P, pace=pace)  # type: ignore[arg-type]


def _five_heard_until(last: int) -> Membership:
    """V1 of a fleet of five that heard the four others at every sample 1..``last``."""
    m = Membership(1, [1, 2, 3, 4, 5], P)
    m.start(0)
    for k in range(1, last + 1):
        for v in (2, 3, 4, 5):
            _hear(m, v, k)
        m.judge(k)
    return m


def test_those_that_said_they_stepped_down_are_known_apart_from_the_silent() -> None:
    """V1 hears V2, V3 and V4 say COMM_FAULT and V5 fall silent: all four are held out,
    and V1 has no quorum; only the three it hears saying so are :meth:`said_down`, and
    counted, they give it one (it is the node's to wait for them). Heard REJOINING, one
    is no longer among them; those unheard for the quorum's window are not either."""
    m = _five_heard_until(3)
    for k in range(4, 4 + P):
        for v in (2, 3, 4):
            _hear(m, v, k, status=FaultStatus.COMM_FAULT)
        m.judge(k)
    k = 3 + P
    assert m.faulty() == {2, 3, 4, 5}
    assert not m.quorum(k)
    down = m.said_down(k)
    assert down == {2, 3, 4}
    assert m.quorum(k, counting=down)
    assert not m.quorum(k, counting=frozenset({2}))  # 1 + 1 of 5: no majority
    k += 1
    _hear(m, 2, k, inc=1, status=FaultStatus.REJOINING)
    _hear(m, 3, k, status=FaultStatus.COMM_FAULT)
    m.judge(k)
    assert m.said_down(k) == {3, 4}  # V2 came back (and is held in again)
    assert m.members[2].state == MemberState.ALIVE
    last = k
    for k in range(last + 1, last + 3 * P):  # V3 and V4 fall silent
        _hear(m, 2, k, inc=1)
        m.judge(k)
        if not m.said_down(k):
            break
    assert m.said_down(k) == set(), k  # what they said is older than the quorum's window
    assert k - last < 3 * P - 1
    assert {3, 4} <= m.faulty()


def test_the_vehicles_held_for_are_in_its_epoch_and_unclaimed_in_its_view() -> None:
    """While the node waits for vehicles that said they stepped down (``held``), its
    epoch and view are those of the formation before they did: a FAULTY claim about
    one that is back, heard late, would tell it that nobody hears it."""
    m = _five_heard_until(3)
    for v in (2, 3):
        _hear(m, v, 4, status=FaultStatus.COMM_FAULT)
    m.judge(4)
    assert m.faulty() == {2, 3}
    claimed = {e.vehicle for e in m.view(4) if e.state == MemberState.FAULTY}
    assert claimed == {2, 3}
    assert m.epoch() == epoch_of({2, 3}, 5)
    m.held = frozenset({2, 3})
    assert m.faulty() == {2, 3}  # still held out by the membership itself
    assert not {e.vehicle for e in m.view(4) if e.state == MemberState.FAULTY}
    assert m.epoch() == epoch_of(set(), 5)


def _electorate(fleet: int, agreed: set[int], gone: Iterable[int] = ()) -> Membership:
    m = Membership(1, list(range(1, fleet + 1)), P)
    m.agreed = frozenset(agreed)
    for v in gone:
        m.fault_notice(v, 0)
    return m


def test_a_group_may_act_with_a_majority_of_the_fleet_and_half_of_its_electorate() -> None:
    """The electorate {2, 3, 4, 5} of a fleet of five lost V2 and V3: V4 and V5 are half
    of it, and with V1 (back, outside it) three of the fleet's five: they may act. Half
    of the electorate alone, or a majority of the fleet with less than half of it, may
    not; a strict majority of the electorate may, as before."""
    m = _electorate(5, {2, 3, 4, 5})
    assert m.majority({1, 4, 5})
    assert not m.majority({4, 5})  # half of the electorate, two of the fleet's five
    assert m.majority({1, 2, 5})  # three of five, two of the four
    assert m.majority({2, 3, 4})  # a strict majority of the electorate
    assert not m.majority({1, 5})
    small = _electorate(7, {1, 2, 3})
    assert not small.majority({4, 5, 6, 7})  # most of the fleet, none of the electorate
    assert small.majority({1, 2})
    gone = _electorate(5, {1, 2, 3, 4, 5}, gone={5})
    assert gone.majority({1, 2, 3})
    assert not gone.majority({1, 2})  # 5 votes nowhere: two of four is no majority


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_two_disjoint_groups_never_both_may_act(data: st.DataObject) -> None:
    """Whatever the fleet, the electorate agreed, the vehicles gone for good and the two
    groups (disjoint: two sides of a partition), at most one of them may act."""
    fleet = data.draw(st.integers(3, 12))
    vehicles = list(range(1, fleet + 1))
    agreed = data.draw(st.sets(st.sampled_from(vehicles), min_size=1))
    gone = data.draw(st.sets(st.sampled_from(vehicles[1:]), max_size=fleet // 2))
    m = _electorate(fleet, agreed | {1}, gone)
    side = data.draw(st.lists(st.sampled_from([0, 1, 2]), min_size=fleet, max_size=fleet))
    a = {v for v, s in zip(vehicles, side, strict=True) if s == 0}
    b = {v for v, s in zip(vehicles, side, strict=True) if s == 1}
    assert not (m.majority(a) and m.majority(b)), (agreed, gone, a, b)
