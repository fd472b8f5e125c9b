"""Channel models: determinism, loss statistics, timing, link budget, CDMA, errors."""

from __future__ import annotations

import importlib
import itertools
import math
import random
import re
from collections.abc import Callable
from typing import Any

import pytest

import channel_models
from channel_models import (
    BURST_LOSS,
    DELIVERED,
    LOSS,
    OUT_OF_RANGE,
    REASONS,
    SINR,
    BernoulliLoss,
    CdmaModel,
    Channel,
    ChannelParams,
    Decision,
    GilbertElliott,
    LinkBudget,
    PerfectLink,
    Transmission,
    ber_bpsk,
    interference_power,
    noise_components_db,
    noise_psd_db,
    overlap_fraction,
    packet_error,
    propagation_delay,
    thorp_absorption_db_per_km,
    transmission_time,
    uniform,
)
from fleet_agents.errors import ArgumentError

MODULES = ["acoustics", "cdma", "channel", "loss", "reasons", "rng", "timing"]


def _ring(n: int, radius: float, first: int = 1, seq: int = 0) -> list[Transmission]:
    """``n`` senders on a circle of ``radius`` (m) around the origin, all at t = 0."""
    return [
        Transmission(first + k, seq, 0.0, (radius * math.cos(k), radius * math.sin(k)), 256)
        for k in range(n)
    ]


def _bursts(lost: list[bool]) -> list[int]:
    out: list[int] = []
    run = 0
    for x in lost:
        if x:
            run += 1
        elif run:
            out.append(run)
            run = 0
    if run:
        out.append(run)
    return out


# -- public surface -----------------------------------------------------------------


@pytest.mark.parametrize("module", ["", *MODULES])
def test_every_module_has_an_explicit_all_whose_members_exist(module: str) -> None:
    mod = importlib.import_module(f"channel_models.{module}" if module else "channel_models")
    assert isinstance(mod.__all__, list)
    for name in mod.__all__:
        assert hasattr(mod, name), f"{mod.__name__}.__all__ lists missing {name}"


def test_reasons_are_the_documented_strings() -> None:
    assert (DELIVERED, OUT_OF_RANGE, LOSS, BURST_LOSS, SINR) == (
        "delivered",
        "out_of_range",
        "loss",
        "burst_loss",
        "sinr",
    )
    assert set(REASONS) == {DELIVERED, OUT_OF_RANGE, LOSS, BURST_LOSS, SINR}
    assert PerfectLink.reason == LOSS
    assert BernoulliLoss.reason == LOSS
    assert GilbertElliott.reason == BURST_LOSS


# -- counter-based uniforms ---------------------------------------------------------


def test_uniform_is_a_pure_function_in_the_unit_interval() -> None:
    values = [uniform(42, 3, 7, n, 1) for n in range(20000)]
    assert values == [uniform(42, 3, 7, n, 1) for n in range(20000)]
    assert all(0.0 <= u < 1.0 for u in values)
    assert all((u * 2**53).is_integer() for u in values[:100])
    assert abs(sum(values) / len(values) - 0.5) < 0.01
    assert len(set(values)) == len(values)
    # every key matters, including its position and the number of keys
    base = uniform(1, 2, 3, 4)
    assert (
        len(
            {
                base,
                uniform(2, 2, 3, 4),
                uniform(1, 3, 2, 4),
                uniform(1, 2, 3, 5),
                uniform(1, 2, 3),
                uniform(1, 2, 3, 4, 0),
            }
        )
        == 6
    )


def test_uniform_deciles_are_flat() -> None:
    counts = [0] * 10
    for n in range(50000):
        counts[int(uniform(9, n) * 10)] += 1
    assert all(abs(c - 5000) < 300 for c in counts)


# -- loss processes -----------------------------------------------------------------


@pytest.mark.parametrize(("loss_rate", "mean_burst"), [(0.1, 2.0), (0.3, 3.0), (0.5, 4.0)])
def test_gilbert_elliott_loss_rate_and_mean_burst(loss_rate: float, mean_burst: float) -> None:
    ge = GilbertElliott(loss_rate, mean_burst)
    lost = [ge.lost(11, 3, 5, n) for n in range(100_000)]
    assert abs(sum(lost) / len(lost) - loss_rate) < 0.01
    bursts = _bursts(lost)
    assert abs(sum(bursts) / len(bursts) / mean_burst - 1.0) < 0.05


def test_gilbert_elliott_transition_probabilities() -> None:
    ge = GilbertElliott(0.2, 4.0)
    p_gb, p_bg = ge.transition_probabilities
    assert p_bg == ge.p_bad_to_good == pytest.approx(0.25)
    assert p_gb == ge.p_good_to_bad == pytest.approx(0.2 * 0.25 / 0.8)
    assert p_gb / (p_gb + p_bg) == pytest.approx(0.2)  # stationary P(Bad) = loss rate


def test_gilbert_elliott_answers_do_not_depend_on_query_order() -> None:
    n = 3000
    sequential = GilbertElliott(0.3, 3.0)
    reference = [sequential.lost(5, 1, 2, s) for s in range(n)]
    # a fresh instance per seq computes each one from seq 0
    for s in range(0, n, 97):
        assert GilbertElliott(0.3, 3.0).lost(5, 1, 2, s) == reference[s]
    seqs = list(range(n))
    random.Random(1).shuffle(seqs)
    shuffled = GilbertElliott(0.3, 3.0)
    got = {s: shuffled.lost(5, 1, 2, s) for s in seqs}
    assert [got[s] for s in range(n)] == reference
    # far ahead first, then backwards (checkpoints), then the window again
    backwards = GilbertElliott(0.3, 3.0)
    assert [backwards.lost(5, 1, 2, s) for s in reversed(range(n))] == reference[::-1]
    backwards.clear_cache()
    assert [backwards.lost(5, 1, 2, s) for s in range(n - 5, n)] == reference[n - 5 :]


def test_gilbert_elliott_links_are_distinct_and_roughly_independent() -> None:
    ge = GilbertElliott(0.3, 3.0)
    n = 20000
    links = [(1, 2), (2, 1), (1, 3), (4, 2)]
    seqs = {link: [ge.lost(8, *link, s) for s in range(n)] for link in links}
    for a in links:
        for b in links:
            if a < b:
                assert seqs[a] != seqs[b]
                both = sum(x and y for x, y in zip(seqs[a], seqs[b], strict=True)) / n
                assert abs(both - 0.3 * 0.3) < 0.02
    other_seed = [ge.lost(9, 1, 2, s) for s in range(n)]
    assert other_seed != seqs[(1, 2)]


def test_gilbert_elliott_edge_cases() -> None:
    assert not any(GilbertElliott(0.0, 5.0).lost(1, 1, 2, s) for s in range(500))
    # mean_burst 1 and loss_rate 1/2: p_GB = p_BG = 1, a deterministic alternation
    alt = [GilbertElliott(0.5, 1.0).lost(1, 1, 2, s) for s in range(10)]
    assert all(alt[s] != alt[s + 1] for s in range(9))
    assert GilbertElliott(0.3, 3.0) == GilbertElliott(0.3, 3)
    assert hash(GilbertElliott(0.3, 3.0)) == hash(GilbertElliott(0.3, 3))


def test_bernoulli_loss_rate() -> None:
    loss = BernoulliLoss(0.2)
    lost = [loss.lost(3, 4, 5, n) for n in range(100_000)]
    assert abs(sum(lost) / len(lost) - 0.2) < 0.006
    assert lost == [loss.lost(3, 4, 5, n) for n in range(100_000)]
    assert lost[:1000] != [loss.lost(3, 5, 4, n) for n in range(1000)]
    assert not any(BernoulliLoss(0.0).lost(3, 4, 5, n) for n in range(1000))


def test_perfect_link_never_loses() -> None:
    assert not any(PerfectLink().lost(s, 1, 2, n) for s in range(3) for n in range(100))


# -- timing -------------------------------------------------------------------------


def test_timing_functions() -> None:
    assert propagation_delay(1500.0) == 1.0
    assert propagation_delay(1000.0, 1450.0) == 1000.0 / 1450.0
    assert transmission_time(256, 80.0) == 3.2
    assert transmission_time(0, 80.0) == 0.0


def test_decision_delay_is_exactly_transmission_plus_propagation() -> None:
    params = ChannelParams(bitrate_bps=80.0, sound_speed=1490.0, max_range_m=None)
    channel = Channel(params, seed=1)
    rng = random.Random(4)
    batch = [
        Transmission(
            k,
            k,
            rng.uniform(0, 100),
            (rng.uniform(-3e3, 3e3), rng.uniform(-3e3, 3e3)),
            rng.randint(8, 512),
        )
        for k in range(1, 40)
    ]
    rx = (12.5, -40.0)
    by_sender = {t.sender: t for t in batch}
    for d in channel.decide(batch, 0, rx):
        t = by_sender[d.sender]
        dist = math.hypot(t.position[0] - rx[0], t.position[1] - rx[1])
        assert d.distance_m == dist
        assert d.delay_s == t.bits / 80.0 + dist / 1490.0
        assert d.delay_s == transmission_time(t.bits, 80.0) + propagation_delay(dist, 1490.0)
        assert d.arrival_s == t.t_send + d.delay_s


# -- link budget, bit and packet errors ---------------------------------------------


@pytest.mark.parametrize(("f", "approx"), [(1.0, 0.0690), (10.0, 1.187), (30.0, 8.280)])
def test_thorp_matches_the_formula(f: float, approx: float) -> None:
    expected = 0.11 * f**2 / (1 + f**2) + 44 * f**2 / (4100 + f**2) + 2.75e-4 * f**2 + 0.003
    assert thorp_absorption_db_per_km(f) == pytest.approx(expected, rel=1e-14)
    assert thorp_absorption_db_per_km(f) == pytest.approx(approx, abs=1e-3)
    assert LinkBudget(frequency_khz=f).absorption_db_per_km == pytest.approx(expected, rel=1e-14)


def test_noise_is_the_linear_sum_of_the_four_components() -> None:
    f, s, w = 10.0, 0.5, 5.0
    parts = noise_components_db(f, s, w)
    assert parts[0] == pytest.approx(17 - 30 * math.log10(f))
    assert parts[1] == pytest.approx(
        40 + 20 * (s - 0.5) + 26 * math.log10(f) - 60 * math.log10(f + 0.03)
    )
    assert parts[2] == pytest.approx(
        50 + 7.5 * math.sqrt(w) + 20 * math.log10(f) - 40 * math.log10(f + 0.4)
    )
    assert parts[3] == pytest.approx(-15 + 20 * math.log10(f))
    total = noise_psd_db(f, s, w)
    assert total == pytest.approx(10 * math.log10(sum(10 ** (p / 10) for p in parts)))
    assert max(parts) < total < max(parts) + 10 * math.log10(4)
    lb = LinkBudget(frequency_khz=f, shipping=s, wind_mps=w, bandwidth_hz=4000.0)
    assert lb.noise_level_db == pytest.approx(total + 10 * math.log10(4000.0))
    assert noise_psd_db(f, 1.0, 10.0) > noise_psd_db(f, 0.0, 0.0)


def test_link_budget_levels_and_snr() -> None:
    lb = LinkBudget()
    distances = [0.0, 0.5, 1.0, 10.0, 100.0, 500.0, 1000.0, 2000.0, 5000.0, 20000.0]
    tl = [lb.transmission_loss_db(d) for d in distances]
    assert all(x > 0 for x in tl)
    assert tl[0] == tl[1] == tl[2]  # clamped to 1 m
    snr = [lb.snr_db(d) for d in distances[2:]]
    assert all(a > b for a, b in itertools.pairwise(snr))
    d = 2000.0
    expected_tl = 1.5 * 10 * math.log10(d) + 2.0 * lb.absorption_db_per_km
    assert lb.transmission_loss_db(d) == pytest.approx(expected_tl)
    assert lb.received_level_db(d) == pytest.approx(185.0 - expected_tl)
    assert lb.snr_db(d) == pytest.approx(185.0 - expected_tl - lb.noise_level_db)
    assert lb.ebn0_linear(d, 80.0) == pytest.approx(10 ** (lb.snr_db(d) / 10) * 4000.0 / 80.0)


def test_ber_and_packet_error() -> None:
    assert ber_bpsk(0.0) == 0.5
    for x in (0.1, 1.0, 4.0, 10.0):
        assert ber_bpsk(x) == pytest.approx(0.5 * math.erfc(math.sqrt(x)), rel=1e-15)
    assert ber_bpsk(1e6) == 0.0
    assert packet_error(0.0, 256) == 0.0
    assert packet_error(0.1, 0) == 0.0
    assert packet_error(1.0, 8) == 1.0
    assert packet_error(0.01, 100) == pytest.approx(1 - 0.99**100, rel=1e-12)
    # tiny ber: the naive formula would round to 0
    assert 1 - (1 - 1e-18) ** 256 == 0.0
    assert packet_error(1e-18, 256) == pytest.approx(2.56e-16, rel=1e-9)


def test_snr_stage_without_cdma_drops_far_packets() -> None:
    weak = LinkBudget(source_level_db=120.0)
    channel = Channel(ChannelParams(max_range_m=None, link_budget=weak), seed=3)
    near = Transmission(1, 0, 0.0, (100.0, 0.0), 256)
    far = Transmission(2, 0, 0.0, (2000.0, 0.0), 256)
    d_near, d_far = channel.decide([far, near], 0, (0.0, 0.0))
    assert (d_near.sender, d_far.sender) == (1, 2)
    assert d_near.delivered
    assert d_near.per < 1e-9
    assert d_near.snr_db == pytest.approx(weak.snr_db(100.0))
    assert d_near.sinr_db is None
    assert d_far.reason == SINR
    assert d_far.per > 0.99
    assert not d_far.delivered


# -- CDMA -----------------------------------------------------------------------------


def test_overlap_and_interference_helpers() -> None:
    assert overlap_fraction(0.0, 2.0, 1.0, 3.0) == 0.5
    assert overlap_fraction(0.0, 2.0, -1.0, 5.0) == 1.0
    assert overlap_fraction(0.0, 2.0, 2.0, 3.0) == 0.0
    assert overlap_fraction(0.0, 2.0, 0.5, 1.0) == 0.25
    assert interference_power((0.0, 2.0), [(1.0, 3.0, 4.0), (5.0, 6.0, 9.0)]) == 2.0
    assert CdmaModel().effective_ebn0(2.0, 1.0, 1.0) == 31.0


def _cdma_channel(seed: int = 1) -> Channel:
    params = ChannelParams(max_range_m=None, link_budget=LinkBudget(), cdma=CdmaModel())
    return Channel(params, seed)


def test_cdma_loss_grows_with_the_number_of_simultaneous_transmitters() -> None:
    channel = _cdma_channel()
    per: list[float] = []
    loss_rate: list[float] = []
    for n in (1, 2, 4, 8, 16):
        decisions = [
            d for seq in range(40) for d in channel.decide(_ring(n, 1500.0, seq=seq), 0, (0.0, 0.0))
        ]
        per.append(sum(d.per for d in decisions) / len(decisions))
        loss_rate.append(sum(d.reason == SINR for d in decisions) / len(decisions))
    assert per[0] == 0.0
    assert all(a < b for a, b in itertools.pairwise(per))
    assert all(a <= b for a, b in itertools.pairwise(loss_rate))
    assert loss_rate[0] == 0.0
    assert loss_rate[-1] > 0.9


def test_cdma_near_far_loss_grows_as_the_interferer_approaches() -> None:
    channel = _cdma_channel()
    target = Transmission(1, 0, 0.0, (1500.0, 0.0), 256)
    per = []
    sinr = []
    for r in (2000.0, 1000.0, 500.0, 100.0):
        interferer = Transmission(2, 0, 0.0, (0.0, r), 256)
        d = channel.decide([target, interferer], 0, (0.0, 0.0))[0]
        assert d.sender == 1
        assert d.sinr_db is not None
        per.append(d.per)
        sinr.append(d.sinr_db)
    assert all(a < b for a, b in itertools.pairwise(per))
    assert all(a > b for a, b in itertools.pairwise(sinr))
    assert per[-1] > 0.99


def test_cdma_interference_counts_only_overlap() -> None:
    channel = _cdma_channel()
    target = Transmission(1, 0, 0.0, (1000.0, 0.0), 256)  # on air 3.2 s

    def per_with(t_other: float) -> float:
        other = Transmission(2, 0, t_other, (-800.0, 0.0), 256)
        decisions = channel.decide([target, other], 0, (0.0, 0.0))
        return next(d.per for d in decisions if d.sender == 1)

    full, half, none = per_with(0.0 + (1000.0 - 800.0) / 1500.0), per_with(1.6), per_with(10.0)
    assert none == 0.0
    assert 0.0 < half < full
    alone = channel.decide([target], 0, (0.0, 0.0))[0]
    assert alone.per == 0.0
    assert alone.sinr_db == pytest.approx(alone.snr_db)


# -- the channel pipeline -------------------------------------------------------------


def test_out_of_range_is_dropped_and_perfect_link_delivers_the_rest() -> None:
    channel = Channel(ChannelParams(max_range_m=2000.0), seed=5)
    batch = [
        Transmission(1, 0, 0.0, (1999.0, 0.0), 256),
        Transmission(2, 0, 0.0, (0.0, 2000.0), 256),  # exactly at range: in range
        Transmission(3, 0, 0.0, (2000.5, 0.0), 256),
        Transmission(4, 0, 0.0, (-3000.0, 100.0), 256),
    ]
    decisions = {d.sender: d for d in channel.decide(batch, 9, (0.0, 0.0))}
    for s in (1, 2):
        assert decisions[s].delivered
        assert decisions[s].reason == DELIVERED
        assert decisions[s].per == 0.0
        assert decisions[s].snr_db is None
    for s in (3, 4):
        d = decisions[s]
        assert not d.delivered
        assert d.reason == OUT_OF_RANGE
        assert d.arrival_s == d.delay_s == 256 / 80.0 + d.distance_m / 1500.0
    unlimited = Channel(ChannelParams(max_range_m=None), seed=5)
    assert all(d.delivered for d in unlimited.decide(batch, 9, (0.0, 0.0)))


def test_receiver_gets_no_decision_for_its_own_packets_and_output_is_sorted() -> None:
    channel = Channel(ChannelParams(), seed=5)
    batch = [
        Transmission(3, 1, 2.0, (10.0, 0.0), 64),
        Transmission(2, 7, 1.0, (10.0, 0.0), 64),
        Transmission(4, 0, 1.0, (10.0, 0.0), 64),
        Transmission(2, 6, 1.0, (10.0, 0.0), 64),
        Transmission(5, 3, 0.5, (0.0, 0.0), 64),
    ]
    decisions = channel.decide(batch, 5, (0.0, 0.0))
    assert [(d.sender, d.seq) for d in decisions] == [(2, 6), (2, 7), (4, 0), (3, 1)]
    assert all(d.receiver == 5 and isinstance(d, Decision) for d in decisions)
    assert channel.decide([], 5, (0.0, 0.0)) == []


def _fleet_rounds(n_rounds: int, seed: int) -> list[list[Transmission]]:
    rng = random.Random(seed)
    pos = {v: (rng.uniform(-1500, 1500), rng.uniform(-1500, 1500)) for v in range(12)}
    return [
        [Transmission(v, k, 10.0 * k + rng.uniform(0, 3.0), pos[v], 256) for v in range(12)]
        for k in range(n_rounds)
    ]


def _full_params(loss: Any) -> ChannelParams:
    return ChannelParams(loss=loss, link_budget=LinkBudget(), cdma=CdmaModel(processing_gain=7.0))


@pytest.mark.parametrize(
    "make_loss",
    [lambda: BernoulliLoss(0.2), lambda: GilbertElliott(0.3, 3.0)],
    ids=["bernoulli", "gilbert_elliott"],
)
def test_same_seed_same_decisions_other_seed_differs(make_loss: Callable[[], Any]) -> None:
    rounds = _fleet_rounds(30, seed=2)
    loss = make_loss()
    params = _full_params(loss)

    def run(seed: int, order: list[int]) -> dict[int, list[Decision]]:
        channel = Channel(params, seed)
        return {k: channel.decide(rounds[k], 3, (0.0, 0.0)) for k in order}

    forward = run(7, list(range(30)))
    assert forward == run(7, list(range(30)))
    # a fresh channel (and a fresh copy of the loss process) evaluating backwards
    channel = Channel(_full_params(make_loss()), 7)
    assert {k: channel.decide(rounds[k], 3, (0.0, 0.0)) for k in reversed(range(30))} == forward
    other = run(8, list(range(30)))
    assert other != forward
    reasons = {d.reason for ds in forward.values() for d in ds}
    assert {DELIVERED, loss.reason} <= reasons


def test_batch_order_does_not_matter() -> None:
    channel = Channel(_full_params(GilbertElliott(0.2, 2.0)), seed=11)
    batch = _fleet_rounds(1, seed=3)[0] + _ring(8, 700.0, first=20)
    reference = channel.decide(batch, 0, (5.0, 5.0))
    rng = random.Random(0)
    for _ in range(5):
        shuffled = batch[:]
        rng.shuffle(shuffled)
        assert channel.decide(shuffled, 0, (5.0, 5.0)) == reference
        assert channel.decide(tuple(shuffled), 0, (5.0, 5.0)) == reference


def test_loss_stage_reason_and_ordering_of_stages() -> None:
    # every packet out of range is reported out of range, never as a loss
    channel = Channel(ChannelParams(max_range_m=10.0, loss=BernoulliLoss(0.9)), seed=1)
    decisions = channel.decide(_ring(20, 500.0), 0, (0.0, 0.0))
    assert {d.reason for d in decisions} == {OUT_OF_RANGE}
    channel = Channel(ChannelParams(loss=GilbertElliott(0.5, 4.0)), seed=1)
    reasons = [
        channel.decide([Transmission(1, s, 0.0, (10.0, 0.0), 8)], 0, (0.0, 0.0))[0].reason
        for s in range(400)
    ]
    assert set(reasons) == {DELIVERED, BURST_LOSS}
    loss = GilbertElliott(0.5, 4.0)
    assert reasons == [BURST_LOSS if loss.lost(1, 1, 0, s) else DELIVERED for s in range(400)]


# -- argument errors ------------------------------------------------------------------

_PARAMS = ChannelParams()
_T = Transmission(1, 0, 0.0, (0.0, 0.0), 8)

BAD: list[tuple[str, Callable[[], object], str]] = [
    ("bernoulli_p", lambda: BernoulliLoss(1.2), "p: expected a number in [0, 1), got 1.2"),
    ("bernoulli_neg", lambda: BernoulliLoss(-0.1), "p: expected a number in [0, 1), got -0.1"),
    (
        "ge_loss_rate",
        lambda: GilbertElliott(1.2, 3.0),
        "loss_rate: expected a number in [0, 1), got 1.2",
    ),
    (
        "ge_loss_rate_one",
        lambda: GilbertElliott(1.0, 3.0),
        "loss_rate: expected a number in [0, 1), got 1.0",
    ),
    ("ge_mean_burst", lambda: GilbertElliott(0.1, 0.5), "mean_burst: expected a finite number in"),
    (
        "ge_pgb",
        lambda: GilbertElliott(0.9, 2.0),
        "loss_rate: expected a number <= mean_burst / (1 + mean_burst) = 0.666667",
    ),
    (
        "ge_type",
        lambda: GilbertElliott("0.1", 2.0),  # type: ignore[arg-type]
        "loss_rate: expected a number in [0, 1), got '0.1'",
    ),
    (
        "lost_sender",
        lambda: GilbertElliott(0.1, 2.0).lost(1, 256, 2, 0),
        "sender: expected an integer in [0, 255], got 256",
    ),
    (
        "lost_seq",
        lambda: BernoulliLoss(0.1).lost(1, 1, 2, -1),
        "seq: expected an integer in [0, inf], got -1",
    ),
    ("lost_seed", lambda: PerfectLink().lost(-1, 1, 2, 0), "seed: expected an integer in [0, "),
    (
        "frequency",
        lambda: LinkBudget(frequency_khz=0.0),
        "frequency_khz: expected a finite number > 0, got 0.0",
    ),
    (
        "spreading",
        lambda: LinkBudget(spreading_k=3.0),
        "spreading_k: expected a finite number in [1.0, 2.0], got 3.0",
    ),
    ("shipping", lambda: LinkBudget(shipping=1.5), "shipping: expected a finite number in"),
    ("wind", lambda: LinkBudget(wind_mps=-1.0), "wind_mps: expected a finite number in"),
    ("bandwidth", lambda: LinkBudget(bandwidth_hz=math.nan), "bandwidth_hz: expected a finite"),
    (
        "source_level",
        lambda: LinkBudget(source_level_db="x"),  # type: ignore[arg-type]
        "source_level_db: expected a number, got str",
    ),
    ("distance", lambda: LinkBudget().snr_db(-1.0), "distance_m: expected a finite number in"),
    ("thorp", lambda: thorp_absorption_db_per_km(-1.0), "frequency_khz: expected a finite"),
    ("gain", lambda: CdmaModel(0.5), "processing_gain: expected a finite number in [1.0, inf]"),
    (
        "noise",
        lambda: CdmaModel().effective_ebn0(1.0, 0.0, 0.0),
        "noise: expected a finite number > 0, got 0.0",
    ),
    (
        "bitrate",
        lambda: ChannelParams(bitrate_bps=0.0),
        "bitrate_bps: expected a finite number > 0, got 0.0",
    ),
    ("sound_speed", lambda: ChannelParams(sound_speed=-1.0), "sound_speed: expected a finite"),
    ("max_range", lambda: ChannelParams(max_range_m=0.0), "max_range_m: expected a finite"),
    (
        "loss",
        lambda: ChannelParams(loss="x"),  # type: ignore[arg-type]
        "loss: expected PerfectLink, BernoulliLoss or GilbertElliott, got str",
    ),
    (
        "link_budget",
        lambda: ChannelParams(link_budget=3),  # type: ignore[arg-type]
        "link_budget: expected a LinkBudget or None, got int",
    ),
    (
        "cdma_type",
        lambda: ChannelParams(link_budget=LinkBudget(), cdma=31),  # type: ignore[arg-type]
        "cdma: expected a CdmaModel or None, got int",
    ),
    (
        "cdma_alone",
        lambda: ChannelParams(cdma=CdmaModel()),
        "cdma: expected None when link_budget is None, got a CdmaModel",
    ),
    ("seed", lambda: Channel(_PARAMS, -1), "seed: expected an integer in [0, "),
    (
        "seed_type",
        lambda: Channel(_PARAMS, 1.5),  # type: ignore[arg-type]
        "seed: expected an integer, got float",
    ),
    (
        "params",
        lambda: Channel("x", 1),  # type: ignore[arg-type]
        "params: expected a ChannelParams, got str",
    ),
    (
        "sender",
        lambda: Transmission(256, 0, 0.0, (0.0, 0.0), 8),
        "sender: expected an integer in [0, 255], got 256",
    ),
    (
        "sender_bool",
        lambda: Transmission(True, 0, 0.0, (0.0, 0.0), 8),
        "sender: expected an integer, got bool",
    ),
    ("seq", lambda: Transmission(1, -1, 0.0, (0.0, 0.0), 8), "seq: expected an integer in [0, "),
    ("t_send", lambda: Transmission(1, 0, math.inf, (0.0, 0.0), 8), "t_send: expected a finite"),
    (
        "position_len",
        lambda: Transmission(1, 0, 0.0, (0.0,), 8),  # type: ignore[arg-type]
        "position: expected a pair (x, y) of finite numbers (m), got length 1",
    ),
    (
        "position_nan",
        lambda: Transmission(1, 0, 0.0, (math.nan, 0.0), 8),
        "position[0]: expected a finite number",
    ),
    (
        "bits",
        lambda: Transmission(1, 0, 0.0, (0.0, 0.0), 0),
        "bits: expected an integer in [1, inf], got 0",
    ),
    (
        "receiver",
        lambda: Channel(_PARAMS, 1).decide([_T], 300, (0.0, 0.0)),
        "receiver: expected an integer in [0, 255], got 300",
    ),
    (
        "receiver_position",
        lambda: Channel(_PARAMS, 1).decide([_T], 2, "ab"),  # type: ignore[arg-type]
        "receiver_position: expected a pair (x, y) of finite numbers (m), got str",
    ),
    (
        "batch_item",
        lambda: Channel(_PARAMS, 1).decide([_T, "x"], 2, (0.0, 0.0)),  # type: ignore[list-item]
        "batch[1]: expected a Transmission, got str",
    ),
    ("prop_distance", lambda: propagation_delay(-1.0), "distance_m: expected a finite number in"),
    (
        "prop_speed",
        lambda: propagation_delay(1.0, 0.0),
        "sound_speed: expected a finite number > 0",
    ),
    (
        "tx_bits",
        lambda: transmission_time(-1, 80.0),
        "bits: expected an integer in [0, inf], got -1",
    ),
    (
        "tx_bits_float",
        lambda: transmission_time(1.5, 80.0),  # type: ignore[arg-type]
        "bits: expected an integer, got float",
    ),
    ("tx_rate", lambda: transmission_time(8, 0.0), "bitrate_bps: expected a finite number > 0"),
    ("ber", lambda: ber_bpsk(-1.0), "ebn0_linear: expected a finite number in [0.0, inf]"),
    (
        "per_ber",
        lambda: packet_error(1.5, 8),
        "ber: expected a finite number in [0.0, 1.0], got 1.5",
    ),
    ("per_bits", lambda: packet_error(0.1, -1), "bits: expected an integer in [0, inf], got -1"),
    (
        "overlap",
        lambda: overlap_fraction(1.0, 1.0, 0.0, 1.0),
        "target_end: expected a number > target_start = 1.0, got 1.0",
    ),
    (
        "interference",
        lambda: interference_power((0.0, 1.0), [(0.0, 1.0, -1.0)]),
        "others[0]: expected a finite power >= 0, got -1.0",
    ),
]


@pytest.mark.parametrize(
    ("call", "message"), [(c, m) for _, c, m in BAD], ids=[name for name, _, _ in BAD]
)
def test_bad_arguments_raise_argument_error_naming_the_argument(
    call: Callable[[], object], message: str
) -> None:
    with pytest.raises(ArgumentError, match=re.escape(message)):
        call()


def test_argument_error_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="p: expected"):
        BernoulliLoss(2.0)


def test_package_exports_the_whole_api() -> None:
    assert "Channel" in channel_models.__all__
    assert sorted(channel_models.__all__) == sorted(set(channel_models.__all__))


def test_trusted_transmission_equals_the_checked_one() -> None:
    checked = Transmission(3, 17, 12.5, (10.0, -4.0), 256)
    trusted = Transmission.trusted(3, 17, 12.5, (10.0, -4.0), 256)
    assert trusted == checked
    assert hash(trusted) == hash(checked)
    channel = Channel(ChannelParams(loss=BernoulliLoss(0.3)), 5)
    assert channel.decide([trusted], 1, (0.0, 0.0)) == channel.decide([checked], 1, (0.0, 0.0))
