"""Who is in the fleet, as one agent sees it: heartbeats, suspicion, faults, incarnations.

Every state broadcast is a heartbeat, and every vehicle hears every other one in range,
so each agent judges each vehicle X on its own evidence, with incarnation numbers to
settle disagreements (in the manner of SWIM):

- *Evidence* that X is alive: a broadcast from X, or a vouch for X (an ALIVE entry of
  X's current incarnation in another vehicle's view: that vehicle heard X in its last
  sample). ``silence = k - last evidence``.
- ``silence >= suspect_after`` (2): X is SUSPECT; the agent says so in its view, and
  vehicles that still hear X vouch for it. ``silence >= p``: X is FAULTY (the paper's
  communication fault: a follower predicts its leader by (8) for up to p-1 samples).
  A FAULTY entry heard from another vehicle with an incarnation at least X's is adopted,
  so views agree.
- X refutes a SUSPECT or FAULTY claim about itself by bumping its incarnation; a
  broadcast or a vouch with a higher incarnation re-admits X (and a re-admitted vehicle
  is vouched for, with its new incarnation, for p samples so that everyone learns it).
- A vehicle that leaves for good (unrecoverable vehicle fault: it broadcasts a fault
  notice or an ESCAPING status, then switches its modem off) is FAULTY with incarnation
  31, which nothing overrides.

The hierarchy is a function of the FAULTY set
(:func:`fleet_agents.formation.hierarchy.formation_for`).
Bound, for a loss-free channel: after a partition heals at sample h, every agent holds the
same FAULTY set by sample h + 3 (h+1: each side hears the other's FAULTY claims; h+2: the
claimed vehicles refute with incarnation + 1; h+3: the refutations have been heard, directly
or through vouches). Chaos tests check it.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

from fleet_agents.wire.messages import FaultStatus, MemberState, ViewEntry

__all__ = ["GONE_INCARNATION", "Member", "Membership", "MembershipEvent"]

GONE_INCARNATION = 31
"""Incarnation that marks a vehicle that left the formation for good."""


@dataclass
class Member:
    state: MemberState = MemberState.ALIVE
    incarnation: int = 0
    evidence: int = -1  # last sample with evidence that it is alive (direct or vouched)
    direct: int = -1  # last sample it was heard directly (only this is vouched for)
    vouch_until: int = -1  # vouch for it (ALIVE entry) up to this sample
    suspected_by_others: int = -(10**9)  # last sample someone said SUSPECT or FAULTY of it


@dataclass(frozen=True)
class MembershipEvent:
    """``kind``: "suspected", "faulty" (detected), "gone" (left for good), "readmitted",
    "refuted" (this agent bumped its incarnation)."""

    kind: str
    vehicle: int
    sample: int
    incarnation: int
    cause: str


class Membership:
    """One agent's view (see the module docstring). Pure; fed by the agent process."""

    def __init__(self, me: int, vehicles: list[int], horizon: int, suspect_after: int = 2) -> None:
        self.me = me
        self.horizon = horizon
        self.suspect_after = min(suspect_after, horizon)
        self.members = {v: Member() for v in vehicles if v != me}
        self.incarnation = 0
        self.gone = False  # this vehicle left the formation
        self.events: list[MembershipEvent] = []

    # -- evidence ---------------------------------------------------------------------

    def start(self, sample: int) -> None:
        """Everyone is presumed alive at the start (evidence at ``sample``)."""
        for m in self.members.values():
            m.evidence = max(m.evidence, sample)
            m.direct = max(m.direct, sample)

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
        if status == FaultStatus.ESCAPING:
            self._gone(sender, now, "escaping status")
        elif incarnation > m.incarnation or m.state != MemberState.FAULTY:
            self._alive(sender, incarnation, sample, now, "heard")
            m.direct = max(m.direct, sample)
        for entry in view:
            self._merge(entry, sample, now, sender)

    def fault_notice(self, sender: int, now: int) -> None:
        """``sender`` announced an unrecoverable fault."""
        if sender in self.members:
            self._gone(sender, now, "fault notice")

    def _alive(self, v: int, incarnation: int, sample: int, now: int, cause: str) -> None:
        m = self.members[v]
        if m.incarnation == GONE_INCARNATION:
            return
        if incarnation > m.incarnation and m.state != MemberState.ALIVE:
            self.events.append(MembershipEvent("readmitted", v, now, incarnation, cause))
            m.vouch_until = now + self.horizon
        if incarnation > m.incarnation or m.state != MemberState.FAULTY:
            m.state = MemberState.ALIVE
            m.incarnation = max(m.incarnation, incarnation)
            m.evidence = max(m.evidence, sample)

    def _gone(self, v: int, now: int, cause: str) -> None:
        m = self.members[v]
        if m.incarnation != GONE_INCARNATION:
            m.state, m.incarnation = MemberState.FAULTY, GONE_INCARNATION
            self.events.append(MembershipEvent("gone", v, now, GONE_INCARNATION, cause))

    def _merge(self, e: ViewEntry, sample: int, now: int, source: int) -> None:
        if e.vehicle == self.me:
            # only a FAULTY claim needs a new incarnation: a SUSPECT one clears by itself
            # at the next heartbeat (refuting every suspicion would exhaust the 31
            # incarnations on a lossy channel and make a later fault permanent)
            if (
                e.state == MemberState.FAULTY
                and e.incarnation >= self.incarnation
                and not self.gone
            ):
                self.incarnation = min(e.incarnation + 1, GONE_INCARNATION - 1)
                self.events.append(
                    MembershipEvent("refuted", self.me, now, self.incarnation, f"claim by {source}")
                )
            return
        m = self.members.get(e.vehicle)
        if m is None:
            return
        if e.state == MemberState.ALIVE:
            if e.incarnation >= m.incarnation:  # a vouch: the source heard it last sample
                self._alive(e.vehicle, e.incarnation, sample, now, f"vouched by {source}")
            return
        m.suspected_by_others = now
        if e.state == MemberState.FAULTY and e.incarnation >= m.incarnation:
            if e.incarnation == GONE_INCARNATION:
                self._gone(e.vehicle, now, f"reported by {source}")
            elif m.state != MemberState.FAULTY:
                m.state, m.incarnation = MemberState.FAULTY, e.incarnation
                self.events.append(
                    MembershipEvent(
                        "faulty", e.vehicle, now, e.incarnation, f"reported by {source}"
                    )
                )

    # -- judgement ------------------------------------------------------------------

    def judge(self, now: int) -> None:
        """Apply the silence rules at sample ``now`` (call once per sample)."""
        for v, m in self.members.items():
            if m.state == MemberState.FAULTY:
                continue
            silence = now - m.evidence
            if silence >= self.horizon:
                m.state = MemberState.FAULTY
                self.events.append(
                    MembershipEvent("faulty", v, now, m.incarnation, f"silent {silence} samples")
                )
            elif silence >= self.suspect_after and m.state == MemberState.ALIVE:
                m.state = MemberState.SUSPECT
                self.events.append(
                    MembershipEvent("suspected", v, now, m.incarnation, f"silent {silence} samples")
                )

    def faulty(self) -> frozenset[int]:
        """The vehicles this agent holds out of the formation."""
        return frozenset(v for v, m in self.members.items() if m.state == MemberState.FAULTY)

    def epoch(self) -> int:
        """An 8-bit digest of the FAULTY set (sent in broadcasts; compared in records)."""
        return zlib.crc32(",".join(map(str, sorted(self.faulty()))).encode()) & 0xFF

    def view(self, now: int, limit: int = 15) -> tuple[ViewEntry, ...]:
        """The entries this agent broadcasts, most useful first, at most ``limit``:
        claims (FAULTY, SUSPECT), then vouches for vehicles others suspect that this
        agent heard in its last sample, then recent re-admissions."""
        claims, vouches = [], []
        for v, m in sorted(self.members.items()):
            if m.state != MemberState.ALIVE:
                claims.append(ViewEntry(vehicle=v, state=m.state, incarnation=m.incarnation))
            elif m.direct >= now - 1 and (m.suspected_by_others >= now - 2 or m.vouch_until >= now):
                vouches.append(
                    ViewEntry(vehicle=v, state=MemberState.ALIVE, incarnation=m.incarnation)
                )
        # permanent departures first (they never change), then live claims
        claims.sort(key=lambda e: (e.incarnation != GONE_INCARNATION, e.vehicle))
        return tuple((claims + vouches)[:limit])

    def drain_events(self) -> list[MembershipEvent]:
        out, self.events = self.events, []
        return out
