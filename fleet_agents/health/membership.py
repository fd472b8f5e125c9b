"""Who is in the fleet, as one agent sees it: heartbeats, suspicion, faults, incarnations.

Every state broadcast is a heartbeat, and every vehicle hears every other one in range,
so each agent judges each vehicle X on its own evidence, with incarnation numbers to
settle disagreements (in the manner of SWIM, with Lifeguard's local health):

- *Evidence* that X is alive: a broadcast from X, or a vouch for X (an ALIVE entry of
  X's current incarnation in another vehicle's view: that vehicle heard X in its last
  sample). ``silence = k - last evidence``.
- ``silence >= suspect_after`` (2): X is SUSPECT; the agent says so in its view, and
  vehicles that still hear X vouch for it. ``silence >=`` :meth:`Membership.timeout`: X
  is FAULTY (the paper's communication fault: a follower predicts its leader by (8) for
  up to p-1 samples).
- **The timeout follows the channel.** On a clean channel it is p. An agent that has
  been missing a fraction m of the broadcasts of the vehicles it holds alive (over the
  last 8 horizons, except the newest one) waits ``p (1 + floor(5 m))``: with 40% bursty
  loss, silences of 5 samples from live vehicles are routine (a Gilbert-Elliott burst
  of mean 3 lasts 5 or more one time in five), and a fixed p made hundreds of false
  verdicts per 10,000 samples. Leaving out the newest horizon means a new fault (a
  kill, a partition, this agent's own deaf modem) is judged with the timeout of the
  channel before it, so on a clean channel it is still found within p samples.
- **Late is not silent.** A broadcast is heard a sample after it was sent on a channel
  that delivers within the sample period; a slow one (propagation over kilometres, a
  slow modem, a delaying relay) delivers every broadcast later still, and each vehicle
  would be as silent as that delay for ever. Each vehicle's own *lateness* is the lag
  (``now - sample``) less one of its freshest broadcast in the last sample that heard
  it; the *channel's* is the median (the upper one) of those of the vehicles heard
  within the last p samples. The agent takes the channel's lateness off every silence
  and every "heard within" window it judges by: a fleet whose every broadcast arrives
  two samples late judges as one on a prompt channel. A modem that hears nothing keeps
  the lateness it had. A dead vehicle is then found ``lateness`` samples later than on
  a prompt channel, which is when its silence can first be told from the delay.
  (Without it, every broadcast of a fleet arriving 1.4 s late made every vehicle
  SUSPECT to everyone, each learnt from that doubt that nobody heard it, and the whole
  fleet left the plane and came back every other sample; a random schedule of delays
  found it.) It is a median over p samples, so one slow link does not slow anyone's
  verdicts, nor does hearing only a slow one: a partition's minority that hears only a
  late vehicle judges the silent side with that side's lateness (with the lateness of
  the freshest broadcast of the last sample, it took the late one's, judged them two
  samples late, and sat in a slot the other side had given away). With the smallest
  instead of the median, a channel that turned late was judged prompt for p samples
  after, and on reordered and corrupted channels vehicles lost their quorum (random
  network schedules 149 and 291).
- **One late vehicle is not a silent one either.** SUSPECT and vouches count from the
  vehicle's own lateness where it is the larger (:meth:`Membership.known_of`), the
  largest over its arrivals within p samples (a reordered vehicle is as late as its
  latest lately): a vehicle every broadcast of which arrives some samples after the
  others' is neither suspected nor, through that doubt, told that nobody hears it (it
  was, and stepped down every other sample for as long as it was late). FAULTY verdicts
  and the quorum keep the channel's: silences then count from the sample each vehicle
  last sent, the same for everyone, so the vehicles across a partition go FAULTY
  together however late their links (counted from each one's own lateness, a minority
  could hold a late vehicle of the majority a sample longer, and keep a majority after
  the other side had re-formed). A vehicle 2 samples later than the rest has 2 samples
  less of its silence budget before a FAULTY verdict; one later than p is silent.
- **A slow modem is not a silent one.** A modem sends one frame at a time; where a
  broadcast is longer on the air than the sample period, a vehicle is heard once every
  ``pace`` samples at best (``RunConfig.broadcast_pace``). Every window here counts
  broadcasts of ``pace`` samples (:meth:`Membership.window`): SUSPECT after
  ``suspect_after`` of them, FAULTY after the timeout's p, and the loss tally expects a
  broadcast per ``pace`` samples. In samples, one lost frame would be ``pace`` samples of
  silence, and a broadcast every ``pace`` samples a miss rate of ``1 - 1/pace``.
- **Own evidence beats rumour.** A FAULTY claim about X heard from another vehicle, with
  an incarnation not older than the one this agent holds, is adopted (so views agree)
  *unless this agent has itself heard X within the last p - 1 samples*: then the claim
  is not its own conclusion yet, and it vouches for X instead. (A dead vehicle falls
  silent for everyone at once, so adopting a claim earlier would only make views agree
  a few samples sooner; on a lossy channel it spread one agent's false verdict to the
  fleet.)
- **A vehicle that hears almost nobody spreads no verdicts.** An agent that has heard
  fewer than half of the others (those not gone) directly in the last p samples is in
  bad local health: its silence is more likely its own modem's than theirs, so its view
  carries no FAULTY claims (SUSPECT entries, which only ask those who hear a vehicle to
  vouch for it, and departures still go out). It still judges for itself.
- **One that stepped down trusts its own ears.** An agent in communication fault
  spreads no verdicts, so it holds in every vehicle it hears reporting OK or REJOINING,
  whatever the incarnation: a rejoining vehicle it held out at that vehicle's own
  incarnation would never hear a claim to refute (random schedule 1451). Hearing the
  others, it still says whom it does not hear: a vehicle it holds FAULTY goes in its
  view as SUSPECT, which nobody adopts but which a mute vehicle counts
  (:meth:`Membership.unheard`), and a rejoining vehicle enters the plane only once that
  doubt has been out long enough (:meth:`Membership.told`; random schedule 3782).
- **A step-down heard late is not a new one.** A vehicle that stepped down comes back
  as soon as it hears a majority; on a channel some samples late, its COMM_FAULT
  broadcasts reach the others after it is back. :meth:`said_down` tells the voters held
  out only for saying so, and the node waits for them, in its slot, before it steps down
  for want of them (``VehicleNode._waits``); meanwhile :attr:`held` keeps them in its
  epoch and out of its claims.
- **After a gap, listen first.** An agent that was stopped or starved restarts its
  view (everyone presumed alive) and carries no claim at all for p samples.
- X refutes a FAULTY claim about itself by taking the next incarnation; a broadcast or a
  vouch with a newer incarnation re-admits X (and a re-admitted vehicle is vouched for,
  with its new incarnation, for p samples so that everyone learns it). A SUSPECT claim
  needs no refutation: it clears at the next heartbeat.
- **Incarnations never run out.** They are 8-bit serial numbers compared by RFC 1982
  arithmetic (:func:`newer`): after 255 comes 0, which is newer. Comparisons are right
  while two agents' numbers for one vehicle are less than 128 refutations apart.
- A vehicle that leaves for good (unrecoverable vehicle fault: it broadcasts a fault
  notice or an ESCAPING status, then switches its modem off) is GONE, a state that
  nothing overrides and that is spread as such.

The hierarchy is a function of the set of vehicles held FAULTY or GONE
(:func:`fleet_agents.formation.hierarchy.formation_for`).
Bound, for a loss-free channel: after a partition heals at sample h, every agent holds the
same FAULTY set by sample h + 3 (h+1: each side hears the other's FAULTY claims; h+2: the
claimed vehicles refute with the next incarnation; h+3: the refutations have been heard,
directly or through vouches). Chaos tests check it.
"""

from __future__ import annotations

import zlib
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from fleet_agents.errors import ArgumentError
from fleet_agents.wire.messages import MAX_VIEW, FaultStatus, MemberState, ViewEntry, view_entry

__all__ = [
    "SERIAL_BITS",
    "Member",
    "Membership",
    "MembershipEvent",
    "epoch_of",
    "newer",
    "next_incarnation",
]

SERIAL_BITS = 8
"""Incarnations are serial numbers modulo 2^SERIAL_BITS (RFC 1982)."""
_MOD = 1 << SERIAL_BITS
_HALF = 1 << (SERIAL_BITS - 1)
_OUT = (MemberState.FAULTY, MemberState.GONE)
_NEVER = -(10**9)  # "heard" of a vehicle never heard
_TALLY_HORIZONS = 8  # the window of the miss rate, in horizons
_LOSS_GAIN = 5  # FAULTY after p (1 + floor(5 · miss rate)) silent samples


def epoch_of(removed: Iterable[int], largest: int) -> int:
    """The epoch of the hierarchy without ``removed`` in a fleet whose largest vehicle
    number is ``largest`` (:meth:`Membership.epoch`)."""
    if largest <= 8:
        return sum(1 << (v - 1) for v in set(removed))
    return zlib.crc32(",".join(map(str, sorted(set(removed)))).encode()) & 0xFF


def newer(a: int, b: int) -> bool:
    """Whether incarnation ``a`` is newer than ``b`` (RFC 1982 serial arithmetic)."""
    return 0 < (a - b) % _MOD < _HALF


def next_incarnation(a: int) -> int:
    """The incarnation after ``a`` (255 is followed by 0)."""
    return (a + 1) % _MOD


@dataclass
class Member:
    state: MemberState = MemberState.ALIVE
    incarnation: int = 0
    evidence: int = -1  # last sample with evidence that it is alive (direct or vouched)
    direct: int = -1  # last sample it was heard directly or presumed so (vouched for)
    heard: int = _NEVER  # last sample it was really heard directly (own evidence)
    vouch_until: int = -1  # vouch for it (ALIVE entry) up to this sample
    suspected_by_others: int = -(10**9)  # last sample someone said SUSPECT or FAULTY of it
    doubts_me_since: int | None = None  # its broadcasts have held this agent silent since
    doubted_since: int | None = None  # this agent's broadcasts have held it silent since
    said_down: bool = False  # its newest broadcast heard said it stepped down (COMM_FAULT)
    late: int = 0  # its own lateness: the lag less one of its freshest broadcast lately
    slack: int = 0  # the largest of its lateness over its arrivals within the last p samples
    arrived_lag: int | None = None  # the smallest lag heard of it since the last judgement
    # (sample, lateness) of the judgements that heard it within the last p samples
    recent: deque[tuple[int, int]] = field(default_factory=deque)


@dataclass(frozen=True)
class MembershipEvent:
    """``kind``: "suspected", "faulty" (detected), "gone" (left for good), "readmitted",
    "refuted" (this agent took the next incarnation), "ignored" (a FAULTY claim about a
    vehicle this agent heard itself)."""

    kind: str
    vehicle: int
    sample: int
    incarnation: int
    cause: str


_MIN_VOTERS = 3
"""The formation agreed on does not shrink below this many voters (:meth:`Membership.commit`)."""

_UNTOLD = -(10**9)
"""``Member.doubted_since`` of a doubt the frame had no room for: nothing to wait for."""


class Membership:
    """One agent's view (see the module docstring). Pure; fed by the agent process."""

    def __init__(
        self,
        me: int,
        vehicles: list[int],
        horizon: int,
        suspect_after: int = 2,
        pace: int = 1,
    ) -> None:
        if isinstance(pace, bool) or not isinstance(pace, int) or pace < 1:
            raise ArgumentError(f"pace: expected an integer >= 1 (samples), got {pace!r}")
        self.me = me
        self.horizon = horizon
        self.pace = pace  # samples per broadcast a modem can send (module docstring)
        self.suspect_after = min(suspect_after, horizon)
        self.members = {v: Member() for v in vehicles if v != me}
        self._largest = max(me, *self.members, 0)  # the epoch's form depends on it
        self._timeout = horizon * pace  # the FAULTY timeout of the last judgement
        self.incarnation = 0
        self.gone = False  # this vehicle left the formation
        self.listen_until = 0  # no claims in this agent's view before this sample
        self.stepped_down = False  # in communication fault: it spreads no verdicts
        # vehicles the node waits for (they said they stepped down, and it has no quorum
        # without them): its formation, epoch and view are as before they did
        self.held: frozenset[int] = frozenset()
        self.agreed = frozenset([me, *self.members])  # the formation it last agreed on
        self.events: list[MembershipEvent] = []
        # (heard in its last sample, expected) per sample: the channel as this agent sees it
        self._tally: deque[tuple[int, int]] = deque(maxlen=_TALLY_HORIZONS * horizon * pace)
        self._arrived: set[int] = set()  # senders heard since the last judgement
        self.late = 0  # the channel's lateness (module docstring), samples
        self.late_last = 0  # the lateness of the freshest broadcast of the last sample heard

    # -- evidence ---------------------------------------------------------------------

    def start(self, sample: int, *, listen: bool = False) -> None:
        """Everyone is presumed alive at the start, or after this agent was stopped or
        starved (evidence at ``sample``). After a gap (``listen``) it listens for a full
        window (p samples) before its view carries any claim about anyone: it is the
        one that missed everything."""
        if listen:
            self.listen_until = sample + self.window(self.horizon)
            self._tally.clear()  # what it missed while away says nothing of the channel
        for m in self.members.values():
            m.evidence = max(m.evidence, sample)
            m.direct = max(m.direct, sample)
            m.doubts_me_since = None

    def heard(
        self,
        sender: int,
        sample: int,
        incarnation: int,
        status: FaultStatus,
        view: tuple[ViewEntry, ...],
        now: int,
    ) -> None:
        """A state broadcast from ``sender`` (its ``sample``), received at ``now``."""
        m = self.members.get(sender)
        if m is None:
            return
        self._arrived.add(sender)
        lag = now - sample
        if m.arrived_lag is None or lag < m.arrived_lag:
            m.arrived_lag = lag
        doubt = any(
            e.vehicle == self.me and e.state in (MemberState.SUSPECT, MemberState.FAULTY)
            for e in view
        )
        if not doubt:
            m.doubts_me_since = None
        elif m.doubts_me_since is None:
            m.doubts_me_since = now
        m.said_down = status == FaultStatus.COMM_FAULT
        if status == FaultStatus.ESCAPING:
            self._gone(sender, now, "escaping status")
        elif status == FaultStatus.COMM_FAULT and m.state != MemberState.GONE:
            # it stepped down itself: alive, heard, but out of the formation until it
            # comes back (REJOINING) with a newer incarnation
            m.heard = max(m.heard, sample)
            m.direct = max(m.direct, sample)
            if m.state != MemberState.FAULTY or newer(incarnation, m.incarnation):
                m.state, m.incarnation = MemberState.FAULTY, incarnation
                self.events.append(
                    MembershipEvent("faulty", sender, now, incarnation, "its communication fault")
                )
        elif status == FaultStatus.REJOINING and m.state != MemberState.GONE:
            m.heard = max(m.heard, sample)
            m.direct = max(m.direct, sample)
            # one that stepped down trusts its own ears (module docstring)
            self._alive(sender, incarnation, sample, now, "rejoining", force=self.stepped_down)
        elif m.state != MemberState.GONE:
            m.heard = max(m.heard, sample)
            # a vehicle that stepped down rebuilds its view from what it hears itself
            if (
                newer(incarnation, m.incarnation)
                or m.state != MemberState.FAULTY
                or self.stepped_down
            ):
                self._alive(sender, incarnation, sample, now, "heard", force=self.stepped_down)
                m.direct = max(m.direct, sample)
        for entry in view:
            self._merge(entry, sample, now, sender)

    def fault_notice(self, sender: int, now: int) -> None:
        """``sender`` announced an unrecoverable fault."""
        if sender in self.members:
            self._gone(sender, now, "fault notice")

    def _alive(
        self, v: int, incarnation: int, sample: int, now: int, cause: str, force: bool = False
    ) -> None:
        m = self.members[v]
        if m.state == MemberState.GONE:
            return
        fresh = newer(incarnation, m.incarnation)
        if (fresh or force) and m.state != MemberState.ALIVE:
            self.events.append(MembershipEvent("readmitted", v, now, incarnation, cause))
            m.vouch_until = now + self.window(self.horizon)
        if fresh or force or m.state != MemberState.FAULTY:
            m.state = MemberState.ALIVE
            if fresh:
                m.incarnation = incarnation
            m.evidence = max(m.evidence, sample)

    def _gone(self, v: int, now: int, cause: str) -> None:
        m = self.members[v]
        if m.state != MemberState.GONE:
            m.state = MemberState.GONE
            self.events.append(MembershipEvent("gone", v, now, m.incarnation, cause))

    def _merge(self, e: ViewEntry, sample: int, now: int, source: int) -> None:
        if e.vehicle == self.me:
            # only a FAULTY claim needs a new incarnation: a SUSPECT one clears by itself
            # at the next heartbeat (a GONE claim about a vehicle that still talks is
            # nobody's to make, and is ignored)
            if (
                e.state == MemberState.FAULTY
                and not newer(self.incarnation, e.incarnation)
                and not self.gone
            ):
                self.incarnation = next_incarnation(e.incarnation)
                self.events.append(
                    MembershipEvent("refuted", self.me, now, self.incarnation, f"claim by {source}")
                )
            return
        m = self.members.get(e.vehicle)
        if m is None:
            return
        if e.state == MemberState.ALIVE:
            if not newer(m.incarnation, e.incarnation):  # a vouch: the source heard it
                self._alive(e.vehicle, e.incarnation, sample, now, f"vouched by {source}")
            return
        m.suspected_by_others = now
        if e.state == MemberState.GONE:
            self._gone(e.vehicle, now, f"reported by {source}")
        elif (
            e.state == MemberState.FAULTY
            and m.state not in _OUT
            and not newer(m.incarnation, e.incarnation)
        ):
            # own evidence beats rumour
            if self.known(now) - m.heard < self.window(self.horizon - 1):
                self.events.append(
                    MembershipEvent(
                        "ignored", e.vehicle, now, e.incarnation, f"claim by {source}; heard it"
                    )
                )
                return
            m.state, m.incarnation = MemberState.FAULTY, e.incarnation
            self.events.append(
                MembershipEvent("faulty", e.vehicle, now, e.incarnation, f"reported by {source}")
            )

    # -- judgement ------------------------------------------------------------------

    def timeout(self) -> int:
        """Samples of silence after which a vehicle is FAULTY: p on a clean channel, and
        longer the more this agent has been missing the broadcasts of vehicles it holds
        alive (a lossy channel makes long silences of live vehicles common). The miss
        rate is taken over the last 8 horizons *except the last one*, so a new fault (a
        kill, a partition, its own deaf modem) is judged with the timeout of the channel
        before it: p samples on a clean channel."""
        span = self.window(self.horizon)
        old = list(self._tally)[:-span]
        expected = sum(e for _, e in old)
        if len(old) < span or expected == 0:  # too little history: a clean channel
            return span
        # a modem's pace: a live vehicle is heard once every `pace` samples at best
        miss = max(0.0, 1.0 - sum(g for g, _ in old) * self.pace / expected)
        return span * (1 + int(miss * _LOSS_GAIN))

    def window(self, broadcasts: int) -> int:
        """``broadcasts`` broadcast intervals, in samples: every silence window of this
        module counts broadcasts, and a modem slower than a frame per sample sends one
        every :attr:`pace` samples (module docstring)."""
        return broadcasts * self.pace

    def known(self, now: int) -> int:
        """The newest sample this agent can have heard of at ``now``: ``now`` less the
        channel's lateness. Silences and "heard within" windows count from it, here and
        in the node (its leader's, the epochs')."""
        return now - self.late

    def known_of(self, now: int, m: Member) -> int:
        """:meth:`known` for one vehicle: ``now`` less the largest of the channel's
        lateness, the lateness of the freshest broadcast of the last sample that heard
        any, and that vehicle's own, the largest over its arrivals within p samples
        (module docstring). What SUSPECT and vouches count from: a vehicle heard steadily
        later than the rest is late, not silent; one whose broadcasts arrive unevenly
        late (reordered), as late as the latest of them lately; and none is suspected
        sooner than with the last sample's lateness alone (without it, random network
        schedule 220, reordered and corrupted, had one vehicle step down)."""
        return now - max(self.late, self.late_last, m.slack)

    def judge(self, now: int) -> None:
        """Apply the silence rules at sample ``now`` (call once per sample)."""
        lates = []  # the lateness of the channel (module docstring)
        freshest = None
        span = self.window(self.horizon)
        for m in self.members.values():
            recent = m.recent
            if m.arrived_lag is not None:
                m.late, m.arrived_lag = max(0, m.arrived_lag - 1), None
                freshest = m.late if freshest is None else min(freshest, m.late)
                recent.append((now, m.late))
                while now - recent[0][0] > span:
                    recent.popleft()
                m.slack = max(late for _, late in recent)
            if recent and now - recent[-1][0] <= span:  # heard within p samples
                lates.append(m.late)
        if lates:
            lates.sort()
            self.late = lates[len(lates) // 2]
        if freshest is not None:
            self.late_last = freshest
        live = [v for v, m in self.members.items() if m.state not in _OUT and m.heard > _NEVER]
        self._tally.append((sum(1 for v in live if v in self._arrived), len(live)))
        self._arrived.clear()
        timeout = self._timeout = self.timeout()
        known = self.known(now)
        for v, m in self.members.items():
            if m.state in _OUT:
                continue
            silence = known - m.evidence
            if silence >= timeout:
                m.state = MemberState.FAULTY
                self.events.append(
                    MembershipEvent("faulty", v, now, m.incarnation, f"silent {silence} samples")
                )
            elif m.state == MemberState.ALIVE and (
                quiet := self.known_of(now, m) - m.evidence
            ) >= self.window(self.suspect_after):
                m.state = MemberState.SUSPECT
                self.events.append(
                    MembershipEvent("suspected", v, now, m.incarnation, f"silent {quiet} samples")
                )

    def faulty(self) -> frozenset[int]:
        """The vehicles this agent holds out of the formation."""
        return frozenset(v for v, m in self.members.items() if m.state in _OUT)

    def voters(self) -> frozenset[int]:
        """The formation it last agreed on, less the vehicles that left for good (their
        own fault notice said so): the electorate of a quorum. A vehicle that announced
        it left votes in no group, so dropping it keeps any two groups that each hold a
        strict majority of their electorate overlapping, as with a graceful leave in
        Raft; and the survivors of a fleet that lost some vehicles for good can still
        form a majority."""
        gone = self.gone_set()
        return self.agreed - gone

    def said_down(self, now: int) -> frozenset[int]:
        """The voters it holds FAULTY for saying they stepped down: the newest broadcast
        heard from each said COMM_FAULT, and it is as fresh as the quorum needs. They
        are on this agent's side of any partition (it hears them) and out of the plane,
        and one that stepped down comes back (REJOINING) as soon as it hears a majority
        again."""
        fresh = self._timeout - self.window(1)
        known = self.known(now)
        return frozenset(
            v
            for v in self.voters()
            if v != self.me
            and (m := self.members[v]).state == MemberState.FAULTY
            and m.said_down
            and known - m.heard < fresh
        )

    def quorum(self, now: int, counting: frozenset[int] = frozenset()) -> bool:
        """Whether this agent holds in (not FAULTY, not GONE) a strict majority of the
        formation it last agreed on (of its :meth:`voters`), itself included, or the
        other form of :meth:`majority` (of the fleet, with half of those). Raft's
        minority steps down: without a quorum a vehicle must not re-form or substitute.
        The formation agreed on changes only by :meth:`commit`, once a majority of it
        follows the same hierarchy: an agent that shrank it on its own view alone (say,
        after a loss burst made it hold two live vehicles faulty) would need fewer
        vehicles for a majority than the others, and in a later partition its minority
        could re-form beside the true majority. (Call
        after :meth:`judge`: a partition's minority loses its quorum at the very sample
        it would otherwise hold the majority faulty and re-form.) An agent that stepped
        down has its quorum back when it *hears* such a majority again, directly, within
        p samples, whatever they say of themselves (after a split with no majority, all
        stepped down). ``counting``: voters counted as held in whatever their state (the
        node asks whether its majority is lost only to vehicles that said they stepped
        down, :meth:`said_down`)."""
        # one sample of margin: the broadcasts of one sample reach a receiver up to a
        # sample apart (queue, propagation), so the vehicles across a partition go FAULTY
        # up to a sample apart; one still counted for that sample gave a minority a
        # majority, and it re-formed beside the true one for a sample. A vehicle that
        # stepped down counts only those it heard itself, in a window no longer than
        # that one, so it does not step straight back up at the sample it stepped down.
        fresh = self._timeout - self.window(1)
        known = self.known(now)
        fleet = self.members.items()
        if self.stepped_down:
            window = min(self.window(self.horizon + 1), fresh)
            held = {v for v, m in fleet if m.state != MemberState.GONE and known - m.heard < window}
        else:
            out = self.faulty()
            held = {
                v
                for v, m in fleet
                if v in counting or (v not in out and known - m.evidence < fresh)
            }
        return self.majority(held | {self.me})

    def majority(self, group: frozenset[int] | set[int]) -> bool:
        """Whether ``group`` (this agent included, if it is in it) may act for the fleet:
        it holds a strict majority of the electorate (:meth:`voters`), or a strict
        majority of the fleet (every vehicle but those gone for good) and at least half of
        the electorate. Two disjoint groups judged by one electorate never both may: two
        strict majorities of one set meet, and a group holding more than half of the
        electorate leaves less than half to any other (agents that hold different
        electorates, while one changes, are as exposed as with the strict form alone).
        The second form is for an electorate that lost its majority to deaths after it
        shrank: the electorate agreed without a vehicle that was silent a
        moment loses two of its four to deaths, and the two left, with the vehicle that is
        back, are three of the fleet's five (random schedule STRANDED: before, all three
        stayed out of the plane for good)."""
        voters = self.voters()
        fleet = frozenset([self.me, *self.members]) - self.gone_set()
        in_voters = len(voters & group)
        if 2 * in_voters > len(voters):
            return True
        return 2 * len(fleet & group) > len(fleet) and 2 * in_voters >= len(voters)

    def commit(self) -> None:
        """The formation it holds in (itself and every vehicle not FAULTY or GONE) is the
        one agreed on. The caller's to decide when: when a strict majority of the
        formation agreed on so far follows the same hierarchy (the node compares their
        broadcast epochs with its own), so that two agents' electorates differ only by
        changes that a majority of the old one made together, as with Raft's
        configuration changes.

        It never shrinks below three voters: a change that would leave two is not made
        (three can only become two, as a strict majority of the old formation follows
        the new hierarchy). Two voters have no majority once either is lost, and only a
        majority of them could change them again: a fleet of three that agreed on two
        after one stepped down (a deaf modem), then lost one of the two, stayed out of
        the plane for good, although the one that stepped down came back (random
        schedule 1226). Kept at three, the two that are left hold a majority of it."""
        new = frozenset([self.me]) | (frozenset(self.members) - self.faulty())
        if len(new) >= _MIN_VOTERS or len(new) >= len(self.voters()):
            self.agreed = new

    def _doubt_needed(self) -> int:
        """Samples of doubt in every broadcast of a voter before a vehicle counts it:
        from its first SUSPECT entry (``suspect_after`` silent samples) to the sample it
        holds the vehicle FAULTY."""
        return max(1, self._timeout - self.window(self.suspect_after + 1))

    def unheard(self, now: int) -> bool:
        """Whether nobody hears this agent (call after this sample's :meth:`judge`, whose
        timeout it uses): the vehicles of its electorate that have held it SUSPECT or
        FAULTY in every broadcast of theirs for at least ``timeout - suspect_after - 1``
        samples (the newest heard within p samples) leave the others, itself included,
        without a strict majority. Its transmitter is dead (a mute
        modem) or every link out of it is: a vehicle nobody hears is the formation's
        communication fault, as much as one that hears nobody. The others' doubt (SUSPECT
        after ``suspect_after`` silent samples) reaches it one sample later, so it knows
        at the sample they hold it FAULTY (p samples after it fell silent, on a clean
        channel) and leaves its slot as they give it away. A live vehicle that some
        others hear is vouched for, and their doubt clears."""
        voters = self.voters()
        need = self._doubt_needed()
        known = self.known(now)
        doubters = sum(
            1
            for v in voters
            if v != self.me
            and (m := self.members.get(v)) is not None
            and m.doubts_me_since is not None
            and now - m.doubts_me_since >= need
            and known - m.heard <= self.window(self.horizon)
        )
        return 2 * (len(voters) - doubters) <= len(voters)

    def sent(self, view: tuple[ViewEntry, ...], kept: int, now: int) -> None:
        """The view this agent made at ``now``, of which the first ``kept`` entries fit
        the frame and went out: whom it has held silent in every broadcast, and since
        when, for :meth:`told`. A doubt trimmed off the frame cannot be told, and
        :meth:`told` does not wait for it (with a 32-byte frame no view fits at all)."""
        doubt = (MemberState.SUSPECT, MemberState.FAULTY)
        out = {e.vehicle for e in view[:kept] if e.state in doubt}
        trimmed = {e.vehicle for e in view[kept:] if e.state in doubt}
        for v, m in self.members.items():
            if v in trimmed:
                m.doubted_since = _UNTOLD
            elif v not in out:
                m.doubted_since = None
            elif m.doubted_since is None or m.doubted_since == _UNTOLD:
                m.doubted_since = now

    def told(self, now: int) -> bool:
        """Whether every vehicle it holds FAULTY without hearing it (within p samples) has
        had this agent's doubt in every broadcast for long enough to learn from it that
        nobody hears it (:meth:`unheard`, one sample more for a frame lost). A rejoining
        vehicle enters the plane only then: a vehicle held out for its silence may be a
        mute one still in the plane, which leaves it only when it knows (random schedule
        3782: V2 entered its slot onto V3, mute, the sample before V3 knew). A dead one
        changes nothing but that short wait."""
        need = self._doubt_needed() + self.window(2)
        known = self.known(now)
        span = self.window(self.horizon)
        return all(
            m.doubted_since is not None and now - m.doubted_since >= need
            for m in self.members.values()
            if m.state == MemberState.FAULTY and known - m.heard > span
        )

    def gone_set(self) -> frozenset[int]:
        """The vehicles that left for good."""
        return frozenset(v for v, m in self.members.items() if m.state == MemberState.GONE)

    def healthy(self, now: int) -> bool:
        """Local health: this agent heard at least half of the others (not gone) directly
        in the last p samples (see the module docstring)."""
        others = [m for m in self.members.values() if m.state != MemberState.GONE]
        if not others:
            return True
        known = self.known(now)
        span = self.window(self.horizon)
        heard = sum(1 for m in others if known - m.heard <= span)
        return 2 * heard >= len(others)

    def epoch(self) -> int:
        """The 8-bit epoch of the hierarchy it follows, from the set it holds out (sent
        in broadcasts, compared for agreement and in records): in a fleet of at most 8
        the set itself, bit v - 1 for vehicle v (exact); in a larger one the low byte of
        the CRC-32 of the sorted numbers, comma-separated (a digest: two sets collide
        one time in 256, and ``{1, 2}`` and ``{3}`` do). The vehicles :attr:`held` are
        not held out here, nor claimed FAULTY in :meth:`view`."""
        return epoch_of(self.faulty() - self.held, self._largest)

    def view(self, now: int, limit: int = MAX_VIEW) -> tuple[ViewEntry, ...]:
        """The entries this agent broadcasts, most useful first, at most ``limit``:
        claims (FAULTY, SUSPECT), then vouches for vehicles others suspect that this
        agent heard in its last sample, then recent re-admissions."""
        # (vehicle, state, incarnation): the entries are built only for what goes out (a
        # fleet of hundreds holds many vehicles out, and the view keeps the first 14)
        claims: list[tuple[int, MemberState, int]] = []
        vouches: list[tuple[int, MemberState, int]] = []
        # still listening after a gap: departures and vouches only; in bad local health:
        # no FAULTY verdicts (a SUSPECT entry only asks those who hear it to vouch)
        listening = now < self.listen_until
        healthy = self.healthy(now)
        verdict = healthy and not self.stepped_down
        # one that stepped down but hears the others still says whom it does not hear:
        # a FAULTY vehicle goes out as SUSPECT, doubt without a verdict, which is what a
        # mute vehicle counts to learn that nobody hears it (random schedule 3782)
        doubt = healthy and self.stepped_down
        for v, m in sorted(self.members.items()):
            state = m.state
            if state == MemberState.FAULTY and doubt:
                state = MemberState.SUSPECT
            claim = v not in self.held and (
                state == MemberState.SUSPECT or (state == MemberState.FAULTY and verdict)
            )
            if state == MemberState.GONE or (claim and not listening):
                claims.append((v, state, m.incarnation))
            elif (
                m.state == MemberState.ALIVE
                and self.known_of(now, m) - m.direct <= self.window(1)
                and (m.suspected_by_others >= now - self.window(2) or m.vouch_until >= now)
            ):
                vouches.append((v, MemberState.ALIVE, m.incarnation))
        # permanent departures first (they never change), then live claims
        claims.sort(key=lambda e: (e[1] != MemberState.GONE, e[0]))
        return tuple(view_entry(v, state, inc) for v, state, inc in (claims + vouches)[:limit])

    def drain_events(self) -> list[MembershipEvent]:
        out, self.events = self.events, []
        return out
