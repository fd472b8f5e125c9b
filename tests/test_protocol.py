"""Messages and the wire codec: round trips, sizes, quantization, rejection, fuzzing."""

from __future__ import annotations

import json
import math
from typing import Any

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from fleet_agents.control.params import InputLimits
from fleet_agents.wire import messages as m
from fleet_agents.wire.codec import (
    CONTROL_MARKER,
    AuthenticationError,
    Codec,
    EncodeError,
    FormatError,
    OversizedError,
    ProtocolError,
    ReplayGuard,
    TruncatedError,
    VersionError,
    unwrap_position,
    unwrap_sample,
)

KEY = b"fleet-test-key-0123456789"
CODEC = Codec(KEY, horizon=5)
PROFILE = (
    (0.31, 0.02, -0.03),
    (0.32, 0.01, -0.02),
    (0.33, 0.0, 0.0),
    (0.34, -0.01, 0.02),
    (0.35, -0.02, 0.05),
)
STATE = m.StateBroadcast(
    sender=3,
    sample=1234,
    pose=(1234.567, -89.01, 2.5),
    profile=PROFILE,
    status=m.FaultStatus.OK,
    incarnation=2,
    epoch=7,
)

EXAMPLES: dict[type[m.Message], m.Message] = {
    m.StateBroadcast: STATE.model_copy(
        update={
            "view": (
                m.ViewEntry(vehicle=2, state=m.MemberState.FAULTY, incarnation=1),
                m.ViewEntry(vehicle=5, state=m.MemberState.SUSPECT, incarnation=0),
            )
        }
    ),
    m.VehicleFaultNotice: m.VehicleFaultNotice(
        sender=2, sample=75, pose=(1.0, 2.0, 0.3), fault=m.FaultStatus.ESCAPING, incarnation=3
    ),
    m.Hello: m.Hello(role="agent", vehicle=4, pid=1234, protocol=1),
    m.Tick: m.Tick(sample=3, time_s=3.0, expected=((1, 2), (2, 2))),
    m.Ack: m.Ack(vehicle=1, sample=3, sent_seq=7, missing=1),
    m.Shutdown: m.Shutdown(reason="done"),
    m.AcousticEnvelope: m.AcousticEnvelope(
        sender=1, seq=3, time_s=1.5, position=(1.0, -2.0), frame=b"\x21" * 32
    ),
    m.Telemetry: m.Telemetry(
        vehicle=1,
        sample=5,
        time_s=5.0,
        true_pose=(1.0, 2.0, 0.3),
        measured_pose=(1.01, 2.0, 0.31),
        u=(0.3, 0.0, 0.01),
        cost=1.5,
        solver_status="converged",
        iterations=2,
        solve_ms=0.2,
        leader=0,
        followed=0,
        slot=1,
        target=(2.0, 0.0, 0.0),
        fault=m.FaultStatus.OK,
    ),
    m.V0State: m.V0State(sample=4, time_s=4.0, pose=(1.2, 0.0, 0.01), profile=PROFILE),
    m.ChannelRecords: m.ChannelRecords(
        receiver=2,
        sample=5,
        rows=(
            (
                5.0,
                1,
                4,
                "state",
                32,
                True,
                "delivered",
                0.386,
                4.386,
                3.1,
                97.0,
                -2.8,
                1e-6,
                "",
                "accepted",
            ),
            (
                5.0,
                3,
                4,
                "state",
                32,
                False,
                "burst_loss",
                0.386,
                4.386,
                2.9,
                None,
                None,
                0.0,
                "partition",
                "dropped",
            ),
        ),
    ),
    m.FleetEvent: m.FleetEvent(
        vehicle=4, sample=80, event="faulty", subject=2, detail="silent 5 samples"
    ),
    m.DropLink: m.DropLink(start_s=1.0, end_s=2.0, src=1, dst=2),
    m.Partition: m.Partition(start_s=0.0, end_s=9.0, groups=((1, 2), (3, 4, 5))),
    m.Blackout: m.Blackout(start_s=0.0, end_s=1.0, vehicle=3),
    m.OverrideLoss: m.OverrideLoss(start_s=0.0, end_s=1.0, loss=0.5, src=1),
    m.OverrideDelay: m.OverrideDelay(start_s=0.0, end_s=1.0, delay_s=2.0),
    m.Duplicate: m.Duplicate(start_s=0.0, end_s=1.0, probability=0.1),
    m.Reorder: m.Reorder(start_s=0.0, end_s=1.0, max_delay_s=3.0),
    m.Corrupt: m.Corrupt(start_s=0.0, end_s=1.0, probability=0.2, mode="flip"),
}


def _all_subclasses(cls: type) -> set[type]:
    out = set()
    for sub in cls.__subclasses__():
        out.add(sub)
        out |= _all_subclasses(sub)
    return out


def test_every_message_type_is_registered_and_has_an_example() -> None:
    concrete = {c for c in _all_subclasses(m.Message) if "TYPE" in c.__dict__}
    assert concrete == set(m.MESSAGE_TYPES.values()), "a message class is not in MESSAGE_TYPES"
    assert concrete == set(EXAMPLES), "every registered type needs a round-trip example"
    codes = [c.TYPE for c in concrete]
    assert len(codes) == len(set(codes))


@pytest.mark.parametrize("cls", sorted(EXAMPLES, key=lambda c: c.TYPE), ids=lambda c: c.__name__)
def test_round_trip(cls: type[m.Message]) -> None:
    msg = EXAMPLES[cls]
    back = CODEC.decode(CODEC.encode(msg))
    assert type(back) is cls
    if cls.TYPE in m.ACOUSTIC_TYPES:
        _assert_close_acoustic(msg, back)
    else:
        assert back == msg


def _assert_close_acoustic(sent: Any, got: Any) -> None:
    assert got.sender == sent.sender
    assert got.sample == sent.sample % 65536
    assert got.pose[0] == pytest.approx(sent.pose[0], abs=0.005)
    assert got.pose[1] == pytest.approx(sent.pose[1], abs=0.005)
    dtheta = math.remainder(got.pose[2] - sent.pose[2], 2 * math.pi)
    assert abs(dtheta) <= math.pi / 2**14 + 1e-12
    assert got.incarnation == sent.incarnation
    if isinstance(sent, m.StateBroadcast):
        lim = InputLimits()
        steps = ((lim.v_max - lim.v_min) / 127, (lim.s_max - lim.s_min) / 127, 2 * lim.w_max / 255)
        for row_s, row_g in zip(sent.profile, got.profile, strict=True):
            for j in range(3):
                assert abs(row_s[j] - row_g[j]) <= steps[j] / 2 + 1e-12
        assert (got.status, got.epoch, got.view) == (sent.status, sent.epoch, sent.view)


def test_state_broadcast_fits_one_micromodem_frame() -> None:
    assert len(CODEC.encode(STATE)) == 32
    one = STATE.model_copy(
        update={"view": (m.ViewEntry(vehicle=2, state=m.MemberState.FAULTY, incarnation=0),)}
    )
    assert len(CODEC.encode(one)) == 35  # 223 + 18 bits: each view entry costs 18 bits
    full = STATE.model_copy(
        update={
            "incarnation": 255,  # the widest values fit the same bytes
            "view": tuple(
                m.ViewEntry(vehicle=v, state=m.MemberState.GONE, incarnation=255)
                for v in range(1, m.MAX_VIEW + 1)
            ),
        }
    )
    assert len(CODEC.encode(full)) == (223 + 18 * m.MAX_VIEW + 7) // 8 + 4 <= 64
    back = CODEC.decode(CODEC.encode(full))
    assert isinstance(back, m.StateBroadcast)
    assert (back.incarnation, back.view) == (full.incarnation, full.view)
    # what the same content costs in the obvious encodings, for the record
    assert len(json.dumps(STATE.model_dump(mode="json"))) > 200
    assert len(msgpack.packb(STATE.model_dump(mode="python"))) > 200


def test_positions_and_samples_wrap_and_unwrap() -> None:
    far = STATE.model_copy(update={"pose": (30000.0, -25000.0, 0.0), "sample": 70000})
    got = CODEC.decode(CODEC.encode(far))
    assert isinstance(got, m.StateBroadcast)
    assert unwrap_position(got.pose[0], 29990.0) == pytest.approx(30000.0, abs=0.005)
    assert unwrap_position(got.pose[1], -25010.0) == pytest.approx(-25000.0, abs=0.005)
    assert unwrap_sample(got.sample, 69990) == 70000


def test_replay_guard_accepts_only_fresh_samples() -> None:
    guard = ReplayGuard()
    assert guard.accept(1, 10) == 10
    assert guard.accept(1, 10) is None  # replay
    assert guard.accept(1, 9) is None  # stale
    assert guard.accept(1, 11) == 11
    assert guard.accept(2, 3) == 3  # other sender
    assert guard.accept(1, 65535) is None  # wraps to 11 - 65536 + 65535 < 11
    guard.forget(1)
    assert guard.accept(1, 5) == 5


def _tamper(data: bytes, index: int) -> bytes:
    out = bytearray(data)
    out[index] ^= 0x01
    return bytes(out)


def _control(fields: dict[str, Any], codec: Codec = CODEC) -> bytes:
    """A control frame with a valid tag around arbitrary msgpack content."""
    body = bytes([CONTROL_MARKER]) + msgpack.packb(fields, use_bin_type=True)
    return body + codec._tag(body, acoustic=False)


STATE_BYTES = CODEC.encode(STATE)
TICK_BYTES = CODEC.encode(EXAMPLES[m.Tick])
OTHER_FLEET = Codec(b"another-fleet-key-000000", horizon=5)

BAD: list[tuple[str, bytes, type[ProtocolError], str]] = [
    ("empty", b"", TruncatedError, "empty"),
    ("truncated frame", STATE_BYTES[:20], TruncatedError, "state broadcast takes"),
    ("truncated control", TICK_BYTES[:10], TruncatedError, "shorter than any control"),
    ("cut control", TICK_BYTES[:-3], AuthenticationError, "tag mismatch"),
    ("oversized", b"\xe1" + b"\x00" * 70000, OversizedError, "more than 65536"),
    ("oversized frame", b"\x21" + b"\x00" * 80, OversizedError, "for a frame"),
    ("frame version 2", bytes([0x41]) + STATE_BYTES[1:], VersionError, "frame version 2"),
    ("control version 2", b"\xe2" + TICK_BYTES[1:], VersionError, "control message version 2"),
    ("bad tag (other fleet)", OTHER_FLEET.encode(STATE), AuthenticationError, "tag mismatch"),
    ("tampered frame", _tamper(STATE_BYTES, 10), AuthenticationError, "tag mismatch"),
    ("tampered control", _tamper(TICK_BYTES, 5), AuthenticationError, "tag mismatch"),
    ("trailing bytes frame", STATE_BYTES + b"\x00", FormatError, "trailing bytes"),
    ("unknown acoustic type", bytes([0x20 | 9]) + STATE_BYTES[1:], FormatError, "unknown acoustic"),
    ("unknown control type", _control({"type": 99}), FormatError, "unknown control message type"),
    ("acoustic type as control", _control({"type": 1}), FormatError, "unknown control message"),
    ("not a map", _control([1, 2]), FormatError, "expected a msgpack map"),  # type: ignore[arg-type]
    ("wrong type", _control({"type": 33, "sample": "3", "time_s": 0.0}), FormatError, "sample"),
    ("bool for int", _control({"type": 33, "sample": True, "time_s": 0.0}), FormatError, "sample"),
    ("out of range", _control({"type": 34, "vehicle": 300, "sample": 1}), FormatError, "vehicle"),
    ("NaN", _control({"type": 33, "sample": 1, "time_s": float("nan")}), FormatError, "time_s"),
    ("unknown field", _control({"type": 35, "reason": "x", "extra": 1}), FormatError, "extra"),
    (
        "enum as string",
        _control(
            {
                "type": 37,
                **{
                    **EXAMPLES[m.Telemetry].model_dump(mode="python", exclude={"kind"}),
                    "fault": "0",
                    "true_pose": [1.0, 2.0, 0.3],
                    "measured_pose": [1.0, 2.0, 0.3],
                    "u": [0.3, 0.0, 0.0],
                },
            }
        ),
        FormatError,
        "fault",
    ),
    ("deep nesting", b"", FormatError, "bad msgpack"),  # filled in below
    ("trailing msgpack", b"", FormatError, "trailing bytes"),  # filled in below
]
# {"type": 35, "reason": [[[...1...]]]} nested 2000 deep, written by hand (msgpack's
# packer refuses to build it)
_deep = bytes([CONTROL_MARKER]) + b"\x82" + msgpack.packb("type") + msgpack.packb(35)
_deep += msgpack.packb("reason") + b"\x91" * 2000 + b"\x01"
BAD[-2] = ("deep nesting", _deep + CODEC._tag(_deep, acoustic=False), FormatError, "bad msgpack")
_body = bytes([CONTROL_MARKER]) + msgpack.packb({"type": 35, "reason": "x"}) + b"\x00"
BAD[-1] = ("trailing msgpack", _body + CODEC._tag(_body, acoustic=False), FormatError, "trailing")


@pytest.mark.parametrize(("name", "data", "error", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_bytes_raise_the_right_protocol_error(
    name: str, data: bytes, error: type[ProtocolError], message: str
) -> None:
    with pytest.raises(error, match=message):
        CODEC.decode(data)


def test_nonzero_padding_is_rejected() -> None:
    notice = CODEC.encode(EXAMPLES[m.VehicleFaultNotice])
    body = bytearray(notice[:-4])
    body[-1] |= 0x01  # the last bits are padding
    forged = bytes(body) + CODEC._tag(bytes(body), acoustic=True)
    with pytest.raises(FormatError, match="padding"):
        CODEC.decode(forged)


@pytest.mark.parametrize(
    ("msg", "message"),
    [
        (STATE.model_copy(update={"profile": PROFILE[:4]}), "expected 5 rows"),
        (STATE.model_copy(update={"profile": ((0.9, 0.0, 0.0),) * 5}), r"profile\[0\]\[0\]"),
    ],
)
def test_encode_refuses_what_the_layout_cannot_carry(msg: m.Message, message: str) -> None:
    with pytest.raises(EncodeError, match=message):
        CODEC.encode(msg)


def test_codec_needs_a_real_key() -> None:
    with pytest.raises(EncodeError, match="at least 16 bytes, got 3 bytes"):
        Codec(b"abc", horizon=5)


def _check_decode(data: bytes) -> None:
    try:
        msg = CODEC.decode(data)
    except ProtocolError:
        return
    assert isinstance(msg, m.Message)


@settings(max_examples=6000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=300))
def test_fuzz_random_bytes_only_raise_protocol_error(data: bytes) -> None:
    _check_decode(data)
    _check_decode(bytes([CONTROL_MARKER]) + data)
    _check_decode(bytes([0x21]) + data)


VALID = [CODEC.encode(msg) for msg in EXAMPLES.values()]


@settings(max_examples=6000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(VALID),
    st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1, max_size=4),
    st.integers(0, 3),
)
def test_fuzz_mutated_frames_are_rejected_or_unchanged(
    frame: bytes, edits: list[tuple[int, int]], cut: int
) -> None:
    data = bytearray(frame)
    for pos, value in edits:
        data[pos % len(data)] = value
    if cut:
        data = data[: len(data) - cut] if cut < 3 else data + b"\x00" * cut
    try:
        msg = CODEC.decode(bytes(data))
    except ProtocolError:
        return
    # a tag that still verifies means the bytes are unchanged (2^-32 chance otherwise)
    assert bytes(data) == frame
    assert isinstance(msg, m.Message)


def _field_bits(type_code: int, n_view: int) -> int:
    if type_code == m.StateBroadcast.TYPE:
        return 106 + 22 * CODEC.horizon + 4 + 15 * n_view
    return 98


def _signed_frame(type_code: int, n_view: int, bits: int, clear_padding: bool) -> bytes:
    """A frame of the right length for (type, view entries) whose fields hold the given
    random bits, under a valid tag: what a buggy or hostile member of the fleet (one
    that holds the key) could send. Only the header byte and the view count are set."""
    length = CODEC._expected_acoustic_length(type_code, n_view) - 4
    total = 8 * length
    value = bits & ((1 << (total - 8)) - 1)
    value |= ((1 << 5) | type_code) << (total - 8)
    if type_code == m.StateBroadcast.TYPE:
        shift = total - (106 + 22 * CODEC.horizon) - 4  # the view count
        value = (value & ~(0xF << shift)) | (n_view << shift)
    if clear_padding:  # random padding is rejected first: clear it to reach the fields
        value &= ~((1 << (total - _field_bits(type_code, n_view))) - 1)
    body = value.to_bytes(length, "big")
    return body + CODEC._tag(body, acoustic=True)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from([m.StateBroadcast.TYPE, m.VehicleFaultNotice.TYPE]),
    st.integers(0, 15),
    st.integers(0, 2**512),
    st.booleans(),
)
def test_any_signed_bit_pattern_decodes_to_a_valid_message_or_a_protocol_error(
    type_code: int, n_view: int, bits: int, clear_padding: bool
) -> None:
    # The acoustic decoder builds its models without pydantic validation (it checks
    # what the field widths do not bound). Whatever a keyed sender puts in the fields,
    # the result must be exactly what validation accepts, or a ProtocolError.
    n_view = n_view if type_code == m.StateBroadcast.TYPE else 0
    frame = _signed_frame(type_code, n_view, bits, clear_padding)
    try:
        msg = CODEC.decode(frame)
    except ProtocolError:
        return
    assert type(msg).model_validate(msg.model_dump()) == msg
    assert CODEC.decode(CODEC.encode(msg)) == msg  # and it survives its own round trip
    # the decoder builds the instance pydantic's model_construct would, field for field
    given = {k: v for k, v in msg.__dict__.items() if k != "kind"}
    built = type(msg).model_construct(**given)
    assert list(msg.__dict__.items()) == list(built.__dict__.items())
    assert msg.model_fields_set == built.model_fields_set
    assert (msg.__pydantic_extra__, msg.__pydantic_private__) == (None, None)
    assert (built.__pydantic_extra__, built.__pydantic_private__) == (None, None)


def test_signed_frames_with_bad_fields_are_rejected() -> None:
    def state_frame(sender: int, view: list[tuple[int, int, int]], status: int = 0) -> bytes:
        fields = [(1 << 5) | 1, sender, 7, 0, 0, 0] + [0] * (3 * CODEC.horizon)
        fields += [status, 0, 0, len(view)] + [x for entry in view for x in entry]
        widths = [8, 8, 16, 22, 22, 14] + [7, 7, 8] * CODEC.horizon + [3, 8, 8, 4]
        widths += [8, 2, 8] * len(view)
        value = 0
        for f, w in zip(fields, widths, strict=True):
            value = (value << w) | f
        pad = (-sum(widths)) % 8
        body = (value << pad).to_bytes((sum(widths) + pad) // 8, "big")
        return body + CODEC._tag(body, acoustic=True)

    assert CODEC.decode(state_frame(3, [(2, 2, 0)])).sender == 3  # the builder is right
    with pytest.raises(FormatError, match="sender"):
        CODEC.decode(state_frame(0, []))
    with pytest.raises(FormatError, match=r"view\.vehicle"):
        CODEC.decode(state_frame(3, [(0, 2, 0)]))
    with pytest.raises(FormatError, match="one entry per vehicle"):
        CODEC.decode(state_frame(3, [(2, 2, 0), (2, 1, 0)]))
    assert CODEC.decode(state_frame(3, [(2, 3, 0)])).view[0].state == m.MemberState.GONE
    with pytest.raises(FormatError, match="FaultStatus"):
        CODEC.decode(state_frame(3, [], status=7))


def test_a_view_of_fifteen_entries_is_refused_both_ways() -> None:
    """4 bits can count 15 view entries, the model allows 14: at p = 3 a 15-entry frame
    fits 64 bytes, and must still be refused (decode) and never made (encode)."""
    codec = Codec(KEY, horizon=3)
    entries = [(v, 2, 0) for v in range(2, 17)]
    fields = [(1 << 5) | 1, 1, 7, 0, 0, 0] + [0] * 9 + [0, 0, 0, len(entries)]
    fields += [x for entry in entries for x in entry]
    widths = [8, 8, 16, 22, 22, 14] + [7, 7, 8] * 3 + [3, 8, 8, 4] + [8, 2, 8] * len(entries)
    value = 0
    for f, w in zip(fields, widths, strict=True):
        value = (value << w) | f
    pad = (-sum(widths)) % 8
    body = (value << pad).to_bytes((sum(widths) + pad) // 8, "big")
    frame = body + codec._tag(body, acoustic=True)
    assert len(frame) <= 64
    with pytest.raises(FormatError, match="n_view: expected at most 14, got 15"):
        codec.decode(frame)
    view = tuple(
        m.ViewEntry(vehicle=v, state=m.MemberState.FAULTY, incarnation=0) for v in range(2, 17)
    )
    state = m.StateBroadcast.model_construct(
        sender=1, sample=7, pose=(0.0, 0.0, 0.0), profile=((0.3, 0.0, 0.0),) * 3, view=view
    )
    with pytest.raises(EncodeError, match="at most 14 entries, got 15"):
        codec.encode(state)


def test_codec_refuses_limits_a_broadcast_cannot_carry() -> None:
    with pytest.raises(EncodeError, match=r"within \[-10.0, 10.0\].*v in \[0.0, 12.0\]"):
        Codec(KEY, horizon=5, limits=InputLimits(v_min=0.0, v_max=12.0))


@pytest.mark.parametrize("horizon", [3, 5, 8])
def test_state_bytes_is_the_encoded_length(horizon: int) -> None:
    """The node sizes its broadcasts from the layout; it must equal the real encoding."""
    codec = Codec(b"k" * 32, horizon)
    for n in range(m.MAX_VIEW + 1):
        msg = m.StateBroadcast(
            sender=3,
            sample=7,
            pose=(1.0, -2.0, 0.5),
            profile=((0.3, 0.0, 0.0),) * horizon,
            view=tuple(
                m.ViewEntry(vehicle=i + 1, state=m.MemberState.SUSPECT, incarnation=i % 32)
                for i in range(n)
            ),
        )
        assert codec.state_bytes(n) == len(codec.encode(msg))


def test_view_entries_are_validated_once_and_shared() -> None:
    """Decoded frames and built views share one frozen entry per (vehicle, state,
    incarnation); an entry the model refuses is refused on every call, never cached."""
    first = m.view_entry(3, m.MemberState.SUSPECT, 7)
    assert first is m.view_entry(3, m.MemberState.SUSPECT, 7)
    assert first == m.ViewEntry(vehicle=3, state=m.MemberState.SUSPECT, incarnation=7)
    for _ in range(2):
        with pytest.raises(ValidationError):
            m.view_entry(0, m.MemberState.SUSPECT, 7)
    view = (first, m.ViewEntry(vehicle=4, state=m.MemberState.FAULTY, incarnation=255))
    msg = m.StateBroadcast(
        sender=1, sample=9, pose=(1.0, 2.0, 0.5), profile=((0.3, 0.0, 0.0),) * 5, view=view
    )
    decoded = CODEC.decode(CODEC.encode(msg))
    assert isinstance(decoded, m.StateBroadcast)
    assert decoded.view == view
    assert decoded.view[0] is first
    with pytest.raises(ValidationError):
        first.incarnation = 8  # frozen: safe to share
