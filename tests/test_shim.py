"""The acoustic shim on the in-memory bus: budget, channel decisions, chaos, records."""

from __future__ import annotations

import itertools
import random
from collections import Counter

import pytest

from channel_models import BernoulliLoss, Channel, ChannelParams, GilbertElliott
from fleet_agents.comm.bus import FleetKeys, InMemoryHub
from fleet_agents.comm.shim import AcousticShim, ShimError, ShimRecord
from fleet_agents.wire import messages as m
from fleet_agents.wire.codec import Codec

KEYS = FleetKeys("test-run")
CODEC = Codec(b"shim-test-key-0123456789", horizon=5)
PROFILE = tuple((0.3, 0.0, 0.0) for _ in range(5))


def _state(sender: int, sample: int, **kw: object) -> m.StateBroadcast:
    return m.StateBroadcast(
        sender=sender, sample=sample, pose=(float(sample), 0.0, 0.0), profile=PROFILE, **kw
    )  # type: ignore[arg-type]


def _fleet(
    params: ChannelParams, ids: tuple[int, ...] = (1, 2), seed: int = 7, **kw: object
) -> tuple[dict[int, AcousticShim], list[ShimRecord]]:
    hub = InMemoryHub()
    records: list[ShimRecord] = []
    channel = Channel(params, seed)
    shims = {}
    for v in ids:
        shim = AcousticShim(hub.bus(), KEYS, CODEC, channel, v, on_record=records.append, **kw)  # type: ignore[arg-type]
        for key in shim.subscriptions:
            shim.bus.subscribe(key, shim.on_payload)
        shims[v] = shim
    return shims, records


FAST = ChannelParams(bitrate_bps=2000.0)


def _run(
    shims: dict[int, AcousticShim], samples: int, sender: int = 1, receiver: int = 2
) -> list[m.Message]:
    got: list[m.Message] = []
    for k in range(samples):
        shims[sender].send(_state(sender, k), float(k), (0.0, 0.0))
        got += shims[receiver].collect(k + 0.99, (3.0, 0.0))
    return got


def test_perfect_channel_delivers_everything_in_order() -> None:
    shims, records = _fleet(FAST)
    got = _run(shims, 50)
    assert [g.sample for g in got] == list(range(50))  # type: ignore[attr-defined]
    assert shims[2].stats["delivered"] == 50
    assert len(records) == 50
    assert {r.outcome for r in records} == {"accepted"}
    assert records[0].bytes == 32
    assert records[0].delay_s == pytest.approx(256 / 2000 + 3.0 / 1500, abs=1e-12)


def test_message_over_the_frame_budget_is_refused() -> None:
    shims, _ = _fleet(FAST, max_message_bytes=32)
    big = _state(1, 0, view=(m.ViewEntry(vehicle=2, state=m.MemberState.SUSPECT, incarnation=0),))
    with pytest.raises(ShimError, match="StateBroadcast is 35 bytes; the frame budget is 32"):
        shims[1].send(big, 0.0, (0.0, 0.0))
    assert shims[1].stats["refused_oversize"] == 1


def test_slow_modem_sends_the_newest_state_and_counts_the_superseded() -> None:
    """At 80 bit/s a 32-byte frame takes 3.2 s: with a state every second, 3 of 4 wait and
    are replaced by a newer one before the modem is free."""
    shims, _ = _fleet(ChannelParams(bitrate_bps=80.0))
    got = []
    for k in range(40):
        shims[1].send(_state(1, k), float(k), (0.0, 0.0))
        got += shims[2].collect(k + 0.99, (3.0, 0.0))
    stats = shims[1].stats
    assert stats["sent"] + stats["superseded"] + shims[1].queued == 40
    assert 9 <= stats["sent"] <= 11
    samples = [g.sample for g in got]  # type: ignore[attr-defined]
    assert samples == sorted(samples)
    assert all(b - a >= 3 for a, b in itertools.pairwise(samples))


def test_a_fault_notice_goes_before_a_queued_state_and_out_on_a_busy_modem() -> None:
    """A vehicle that escapes while its slow modem is busy: its fault notice replaces
    the stale state broadcast waiting in the queue (counted as superseded) and goes out
    as soon as the modem is free; ``pending`` says it still waits. (An escaping vehicle
    keeps its transmitter on while anything is pending, :class:`Vehicle`.)"""
    shims, _ = _fleet(ChannelParams(bitrate_bps=80.0))
    tx = shims[1]
    assert tx.send(_state(1, 0), 0.0, (0.0, 0.0)) is not None  # on the air until 3.2 s
    assert tx.send(_state(1, 1), 1.0, (0.0, 0.0)) is None
    notice = m.VehicleFaultNotice(
        sender=1, sample=2, pose=(0.0, 0.0, 0.0), fault=m.FaultStatus.ESCAPING, incarnation=0
    )
    assert tx.send(notice, 2.0, (0.0, 0.0)) is None
    assert tx.pending
    assert tx.stats["superseded"] == 1
    assert tx.flush(3.0, (0.0, 0.0)) == []
    assert tx.pending
    (seq,) = tx.flush(4.0, (0.0, 0.0))
    assert not tx.pending
    got = shims[2].collect(20.0, (3.0, 0.0))
    assert [type(g).__name__ for g in got] == ["StateBroadcast", "VehicleFaultNotice"]
    assert got[0].sample == 0  # type: ignore[union-attr]
    assert seq == 1


def test_loss_decisions_are_deterministic_whatever_the_arrival_order() -> None:
    params = ChannelParams(bitrate_bps=2000.0, loss=GilbertElliott(0.3, 3.0))

    def delivered(order_seed: int | None) -> list[int]:
        hub = InMemoryHub()
        channel = Channel(params, 11)
        tx = AcousticShim(hub.bus(), KEYS, CODEC, channel, 1)
        rx = AcousticShim(hub.bus(), KEYS, CODEC, channel, 2)
        captured: list[bytes] = []
        hub.bus().subscribe(KEYS.acoustic_all, lambda _k, p: captured.append(p))
        for k in range(300):
            tx.send(_state(1, k), float(k), (0.0, 0.0))
        if order_seed is not None:
            random.Random(order_seed).shuffle(captured)
        for payload in captured:
            rx.on_envelope(payload)
        return [g.sample for g in rx.collect(1e6, (3.0, 0.0))]  # type: ignore[attr-defined]

    first = delivered(None)
    assert 150 < len(first) < 250
    assert delivered(1) == first
    assert delivered(2) == first


@pytest.mark.parametrize(
    ("rule", "expect"),
    [
        (m.Blackout(start_s=10.0, end_s=20.0, vehicle=2), {"dropped:chaos_blackout": 10}),
        (m.DropLink(start_s=0.0, end_s=30.0, src=1, dst=2), {"dropped:chaos_drop_link": 30}),
        (m.DropLink(start_s=0.0, end_s=30.0, src=2, dst=1), {"delivered": 30}),  # asymmetric
        (
            m.Partition(start_s=5.0, end_s=15.0, groups=((1,), (2, 3))),
            {"dropped:chaos_partition": 10},
        ),
        (m.OverrideLoss(start_s=0.0, end_s=30.0, loss=1.0), {"dropped:chaos_loss": 30}),
        (m.Corrupt(start_s=0.0, end_s=30.0, probability=1.0, mode="flip"), {"delivered": 0}),
        (
            m.Duplicate(start_s=0.0, end_s=30.0, probability=1.0),
            {"delivered": 30, "rejected:replay": 30},
        ),
    ],
    ids=lambda x: type(x).__name__ if isinstance(x, m.Message) else "",
)
def test_chaos_commands(rule: m.ChaosCommand, expect: dict[str, int]) -> None:
    shims, records = _fleet(FAST)
    shims[1].bus.publish(KEYS.chaos, CODEC.encode(rule))
    _run(shims, 30)
    stats = shims[2].stats
    for key, count in expect.items():
        assert stats[key] == count, (key, dict(stats))
    assert stats["chaos_commands"] == 1
    assert len(records) == 30 + stats["rejected:replay"]  # every decision recorded
    rejected = sum(v for k, v in stats.items() if k.startswith("rejected:"))
    dropped = sum(v for k, v in stats.items() if k.startswith("dropped:"))
    assert stats["delivered"] + rejected + dropped == 30 + stats["rejected:replay"]
    if isinstance(rule, m.Corrupt):
        assert rejected == 30  # every flipped frame reached decode and was rejected there


def test_corrupted_bytes_of_every_kind_are_rejected_by_decode_and_counted() -> None:
    shims, records = _fleet(FAST)
    shims[1].bus.publish(
        KEYS.chaos, CODEC.encode(m.Corrupt(start_s=0.0, end_s=1e6, probability=1.0, mode="any"))
    )
    got = _run(shims, 200)
    assert got == []
    rejected = Counter(r.outcome for r in records)
    assert sum(rejected.values()) == 200
    assert all(k.startswith("rejected:") for k in rejected)
    assert len(rejected) >= 3  # tag, truncated, trailing/oversize: several distinct reasons


def test_override_delay_and_reorder_shift_arrivals() -> None:
    shims, records = _fleet(FAST)
    shims[1].bus.publish(
        KEYS.chaos, CODEC.encode(m.OverrideDelay(start_s=0.0, end_s=10.0, delay_s=2.5))
    )
    got = _run(shims, 20)
    late = [r for r in records if r.seq < 10]
    assert all(r.delay_s == pytest.approx(2.5 + 256 / 2000 + 0.002, abs=1e-9) for r in late)
    assert [g.sample for g in got][:3] == [0, 1, 2]  # type: ignore[attr-defined]

    shims, records = _fleet(FAST)
    shims[1].bus.publish(
        KEYS.chaos, CODEC.encode(m.Reorder(start_s=0.0, end_s=1e6, max_delay_s=4.0))
    )
    got = _run(shims, 100)
    assert shims[2].stats["rejected:replay"] > 0  # overtaken states are stale
    samples = [g.sample for g in got]  # type: ignore[attr-defined]
    assert samples == sorted(samples)


def test_bad_chaos_and_envelopes_are_counted_not_raised() -> None:
    shims, _ = _fleet(FAST)
    shims[1].bus.publish(KEYS.chaos, b"\x00garbage")
    shims[1].bus.publish(KEYS.chaos, CODEC.encode(m.Shutdown(reason="not chaos")))
    shims[1].bus.publish(KEYS.acoustic(1), b"\xe1nope")
    stats = shims[2].stats
    assert stats["chaos_rejected:version"] == 1
    assert stats["chaos_rejected:type"] == 1
    assert stats["envelope_rejected:truncated"] == 1


def test_envelopes_on_another_senders_key_and_stale_replays_are_dropped_and_counted() -> None:
    """An envelope is heard on its own sender's key only; one that comes back after the
    modem decided it (within its memory, or older than it) is a replay."""
    shims, records = _fleet(FAST, ids=(1, 2, 3))
    captured: list[tuple[str, bytes]] = []
    shims[3].bus.subscribe(KEYS.acoustic(1), lambda key, payload: captured.append((key, payload)))
    for k in range(200):
        shims[1].send(_state(1, k), float(k), (0.0, 0.0))
        shims[2].collect(k + 0.99, (3.0, 0.0))
    rows = len(records)
    first, last = captured[0][1], captured[-2][1]
    shims[3].bus.publish(KEYS.acoustic(3), last)  # vehicle 1's envelope on 3's key
    shims[1].bus.publish(KEYS.acoustic(1), last)  # decided a sample ago
    shims[1].bus.publish(KEYS.acoustic(1), first)  # decided 199 samples ago
    shims[2].collect(200.99, (3.0, 0.0))
    stats = shims[2].stats
    assert stats["envelope_rejected:key"] == 1
    assert stats["envelope_duplicate"] == 1
    assert stats["envelope_stale"] == 1
    assert [r for r in records[rows:] if r.receiver == 2] == []  # nothing decided again


def test_bernoulli_loss_rate_through_the_shim() -> None:
    shims, _ = _fleet(ChannelParams(bitrate_bps=2000.0, loss=BernoulliLoss(0.3)))
    got = _run(shims, 2000)
    assert abs(1 - len(got) / 2000 - 0.3) < 0.03


def test_records_are_channel_rows_plus_the_receiver() -> None:
    shims, records = _fleet(FAST)
    _run(shims, 3)
    assert records
    assert all(r.receiver == 2 for r in records)
    rows = tuple(r.row() for r in records)
    msg = m.ChannelRecords(receiver=2, sample=2, rows=rows)  # validates every row
    assert CODEC.decode(CODEC.encode(msg)) == msg
    assert rows[0][0] == records[0].time_s
    assert rows[0][-1] == records[0].outcome


def test_in_memory_hub_routes_by_the_current_subscriptions() -> None:
    hub = InMemoryHub()
    a, b = hub.bus(), hub.bus()
    got: list[tuple[str, str]] = []
    sub = a.subscribe("fleet/r/acoustic/*", lambda k, p: got.append(("a", k)))
    b.publish("fleet/r/acoustic/1", b"x")  # matched once, then from the cache
    b.publish("fleet/r/acoustic/1", b"x")
    b.subscribe("fleet/r/**", lambda k, p: got.append(("b", k)))  # a new subscriber
    b.publish("fleet/r/acoustic/1", b"x")
    sub.undeclare()  # and one that leaves
    b.publish("fleet/r/acoustic/1", b"x")
    b.publish("fleet/r/other", b"x")
    assert got == [
        ("a", "fleet/r/acoustic/1"),
        ("a", "fleet/r/acoustic/1"),
        ("a", "fleet/r/acoustic/1"),
        ("b", "fleet/r/acoustic/1"),
        ("b", "fleet/r/acoustic/1"),
        ("b", "fleet/r/other"),
    ]
    a.subscribe("fleet/r/**", lambda k, p: got.append(("a", k)))
    a.close()
    b.publish("fleet/r/acoustic/1", b"x")  # a closed bus hears nothing
    assert got[-1] == ("b", "fleet/r/acoustic/1")
    assert len(got) == 7
