"""Wire codec: bit-packed acoustic frames and msgpack control messages, both tagged.

The byte layouts are specified in ``docs/PROTOCOL.md``; this module is their reference
implementation. In short:

- **Acoustic frame** (first byte ``0x20-0x3F``): ``version (3 bits) | type (5 bits)``,
  then the fields of the message packed most significant bit first, zero padding to a
  byte, then a 4-byte tag: keyed BLAKE2b over everything before it. A state broadcast
  with p = 5 and an empty fault view is 32 bytes: one Micro-Modem FSK frame.
- **Control message** (first byte ``0xE1``): the marker, a msgpack map with the field
  values and ``"type"``, then a 16-byte keyed BLAKE2b tag.

:meth:`Codec.decode` returns a validated message or raises :class:`ProtocolError` (one
of its subclasses) for anything else, whatever the bytes; it reads at most
:data:`MAX_CONTROL_BYTES` and bounds every msgpack container.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
from dataclasses import dataclass, field
from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from fleet_agents.control.params import InputLimits
from fleet_agents.errors import (
    AuthenticationError,
    EncodeError,
    FormatError,
    OversizedError,
    ProtocolError,
    TruncatedError,
    VersionError,
)
from fleet_agents.wire.messages import (
    ACOUSTIC_TYPES,
    INPUT_BOUND,
    MAX_VIEW,
    MESSAGE_TYPES,
    POSITION_RANGE_M,
    FaultStatus,
    MemberState,
    Message,
    StateBroadcast,
    VehicleFaultNotice,
    view_entry,
)

__all__ = [
    "ACOUSTIC_TAG_BYTES",
    "CONTROL_MARKER",
    "CONTROL_TAG_BYTES",
    "MAX_ACOUSTIC_BYTES",
    "MAX_CONTROL_BYTES",
    "PROTOCOL_VERSION",
    "AuthenticationError",
    "Codec",
    "EncodeError",
    "FormatError",
    "OversizedError",
    "ProtocolError",
    "ReplayGuard",
    "TruncatedError",
    "VersionError",
    "unwrap_position",
    "unwrap_sample",
]

PROTOCOL_VERSION = 1
CONTROL_MARKER = 0xE0 | PROTOCOL_VERSION
ACOUSTIC_TAG_BYTES = 4
CONTROL_TAG_BYTES = 16
MAX_ACOUSTIC_BYTES = 64
MAX_CONTROL_BYTES = 65536
_SAMPLE_BITS = 16
_POS_BITS = 22
_HEADING_BITS = 14
_PROFILE_BITS = (7, 7, 8)  # v, s, w
_INCARNATION_BITS = 8  # a serial number (RFC 1982): it wraps, it never runs out


def unwrap_sample(wire: int, reference: int) -> int:
    """The sample index nearest ``reference`` that is ``wire`` modulo 2^16."""
    period = 1 << _SAMPLE_BITS
    return reference + ((wire - reference + period // 2) % period) - period // 2


def unwrap_position(wire: float, reference: float) -> float:
    """The coordinate nearest ``reference`` (m) equal to ``wire`` modulo 41 943.04 m."""
    period = 2.0 * POSITION_RANGE_M
    # a whole number of periods: exactly ``wire`` when nothing wrapped
    return wire + round((reference - wire) / period) * period


class _Bits:
    """Most-significant-bit-first packing into a Python int."""

    def __init__(self) -> None:
        self.value = 0
        self.length = 0

    def put(self, value: int, bits: int) -> None:
        self.value = (self.value << bits) | (value & ((1 << bits) - 1))
        self.length += bits

    def to_bytes(self) -> bytes:
        pad = (-self.length) % 8
        return (self.value << pad).to_bytes((self.length + pad) // 8, "big")


_RECENT_FRAMES = 256
"""Decoded acoustic frames a codec keeps (a fleet's frames of about one sample)."""


@dataclass(frozen=True)
class _Quantizer:
    low: float
    high: float
    bits: int
    levels: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "levels", (1 << self.bits) - 1)

    def encode(self, name: str, value: float) -> int:
        span = self.high - self.low
        if span <= 0.0:
            return 0
        q = round((value - self.low) / span * self.levels)
        if not 0 <= q <= self.levels:
            raise EncodeError(
                f"{name}: expected a value in [{self.low}, {self.high}] (the fleet's input "
                f"limits), got {value}"
            )
        return q


def _signed(value: int, bits: int) -> int:
    return value - (1 << bits) if value >= 1 << (bits - 1) else value


class Codec:
    """Encode and decode every message of one fleet.

    ``key`` (>= 16 bytes) is the per-fleet secret behind the tags; ``horizon`` and
    ``limits`` fix the profile layout and its quantization (inputs are quantized over
    the fleet's bounds (1a), with 7, 7 and 8 bits for v, s and w).
    """

    def __init__(self, key: bytes, horizon: int, limits: InputLimits | None = None) -> None:
        if not isinstance(key, bytes) or len(key) < 16:
            got = f"{len(key)} bytes" if isinstance(key, bytes) else type(key).__name__
            raise EncodeError(f"key: expected at least 16 bytes, got {got}")
        if not 1 <= horizon <= 15:
            raise EncodeError(f"horizon: expected 1..15 (4 bits of profile rows), got {horizon}")
        self.horizon = horizon
        self._recent: dict[bytes, Message] = {}  # frame: its message, oldest first
        lim = limits or InputLimits()
        bounds = (lim.v_min, lim.v_max, lim.s_min, lim.s_max, -lim.w_max, lim.w_max)
        if not all(-INPUT_BOUND <= b <= INPUT_BOUND for b in bounds):
            raise EncodeError(
                f"limits: expected input bounds within [-{INPUT_BOUND}, {INPUT_BOUND}] (the "
                f"range of a profile entry on the wire), got v in [{lim.v_min}, {lim.v_max}], "
                f"s in [{lim.s_min}, {lim.s_max}], w in [-{lim.w_max}, {lim.w_max}]"
            )
        self.limits = lim
        self._acoustic_key = hashlib.blake2b(key, digest_size=32, person=b"fleet-acoustic").digest()
        self._control_key = hashlib.blake2b(key, digest_size=32, person=b"fleet-control").digest()
        self._quant = (
            _Quantizer(lim.v_min, lim.v_max, _PROFILE_BITS[0]),
            _Quantizer(lim.s_min, lim.s_max, _PROFILE_BITS[1]),
            _Quantizer(-lim.w_max, lim.w_max, _PROFILE_BITS[2]),
        )
        self._layouts: dict[tuple[int, int], tuple[list[tuple[int, int]], int]] = {}
        self._lengths: dict[tuple[int, int], int] = {}
        self._view_count_bit = sum(self._field_widths(StateBroadcast.TYPE, 0)) - 4
        # _Quantizer.decode, inlined: low + (high - low) * q / levels
        self._scales = tuple((q.low, q.high - q.low, q.levels) for q in self._quant)

    # -- tags ------------------------------------------------------------------------

    def _tag(self, body: bytes, acoustic: bool) -> bytes:
        key, size = (
            (self._acoustic_key, ACOUSTIC_TAG_BYTES)
            if acoustic
            else (self._control_key, CONTROL_TAG_BYTES)
        )
        tag: bytes = hashlib.blake2b(body, key=key, digest_size=size).digest()
        return tag

    # -- encode ----------------------------------------------------------------------

    def encode(self, msg: Message) -> bytes:
        """Bytes on the wire for ``msg``; raises :class:`EncodeError` if it cannot be."""
        if not isinstance(msg, Message) or MESSAGE_TYPES.get(type(msg).TYPE) is not type(msg):
            raise EncodeError(f"expected a registered message, got {type(msg).__name__}")
        if isinstance(msg, StateBroadcast):
            if len(msg.view) > MAX_VIEW:  # a model built without validation
                raise EncodeError(f"view: at most {MAX_VIEW} entries, got {len(msg.view)}")
            body = self._encode_state(msg)
        elif isinstance(msg, VehicleFaultNotice):
            body = self._encode_notice(msg)
        else:
            # the field values as they are (msgpack packs IntEnums as ints and tuples
            # as arrays); pydantic flattens the messages that nest models
            fields = {k: v for k, v in msg.__dict__.items() if k != "kind"}
            fields["type"] = msg.TYPE
            try:
                packed: bytes = msgpack.packb(fields, use_bin_type=True)
            except TypeError:
                fields = msg.model_dump(mode="python", exclude={"kind"})
                fields["type"] = msg.TYPE
                packed = msgpack.packb(fields, use_bin_type=True)
            out = bytes([CONTROL_MARKER]) + packed
            if len(out) + CONTROL_TAG_BYTES > MAX_CONTROL_BYTES:
                raise EncodeError(f"{type(msg).__name__}: {len(out)} bytes exceed the limit")
            return out + self._tag(out, acoustic=False)
        return body + self._tag(body, acoustic=True)

    def _header(self, bits: _Bits, type_code: int) -> None:
        bits.put(PROTOCOL_VERSION, 3)
        bits.put(type_code, 5)

    def _put_pose(self, bits: _Bits, pose: tuple[float, float, float]) -> None:
        for coord in pose[:2]:
            bits.put(round(coord * 100.0), _POS_BITS)  # two's complement mod 2^22
        theta = pose[2] % (2.0 * math.pi)
        bits.put(round(theta / (2.0 * math.pi) * (1 << _HEADING_BITS)), _HEADING_BITS)

    def _encode_state(self, msg: StateBroadcast) -> bytes:
        if len(msg.profile) != self.horizon:
            got = len(msg.profile)
            raise EncodeError(
                f"profile: expected {self.horizon} rows (the fleet's horizon), got {got}"
            )
        bits = _Bits()
        self._header(bits, StateBroadcast.TYPE)
        bits.put(msg.sender, 8)
        bits.put(msg.sample, _SAMPLE_BITS)
        self._put_pose(bits, msg.pose)
        for h, row in enumerate(msg.profile):
            for j, (q, nb) in enumerate(zip(self._quant, _PROFILE_BITS, strict=True)):
                bits.put(q.encode(f"profile[{h}][{j}]", row[j]), nb)
        bits.put(int(msg.status), 3)
        bits.put(msg.incarnation, _INCARNATION_BITS)
        bits.put(msg.epoch, 8)
        bits.put(len(msg.view), 4)
        for entry in msg.view:
            bits.put(entry.vehicle, 8)
            bits.put(int(entry.state), 2)
            bits.put(entry.incarnation, _INCARNATION_BITS)
        return bits.to_bytes()

    def _encode_notice(self, msg: VehicleFaultNotice) -> bytes:
        bits = _Bits()
        self._header(bits, VehicleFaultNotice.TYPE)
        bits.put(msg.sender, 8)
        bits.put(msg.sample, _SAMPLE_BITS)
        self._put_pose(bits, msg.pose)
        bits.put(int(msg.fault), 3)
        bits.put(msg.incarnation, _INCARNATION_BITS)
        return bits.to_bytes()

    # -- decode ----------------------------------------------------------------------

    def decode(self, data: bytes) -> Message:
        """A validated message from ``data``, or :class:`ProtocolError`; nothing else."""
        try:
            return self._decode(data)
        except ProtocolError:
            raise
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(x) for x in first["loc"])
            raise FormatError(f"invalid field {where}: {first['msg']}") from None
        except Exception as exc:  # the codec's promise: only ProtocolError escapes
            raise FormatError(f"undecodable: {type(exc).__name__}: {exc}") from None

    def _decode(self, data: bytes) -> Message:
        if not isinstance(data, bytes | bytearray | memoryview):
            raise FormatError(f"expected bytes, got {type(data).__name__}")
        data = bytes(data)
        if len(data) > MAX_CONTROL_BYTES:
            raise OversizedError(f"{len(data)} bytes, more than {MAX_CONTROL_BYTES}")
        if not data:
            raise TruncatedError("empty message")
        first = data[0]
        if first == CONTROL_MARKER:
            return self._decode_control(data)
        if first >> 5 == 0b111:
            got = first & 0x1F
            raise VersionError(f"control message version {got}, expected {PROTOCOL_VERSION}")
        if first >> 5 != PROTOCOL_VERSION:
            raise VersionError(f"frame version {first >> 5}, expected {PROTOCOL_VERSION}")
        # Decoding is a pure function of the bytes and the messages are frozen, so a frame
        # heard by many receivers of one codec (the in-process engine) is decoded once.
        # Only good frames are kept, a bounded number; a bad one is judged every time.
        known = self._recent.get(data)
        if known is not None:
            return known
        msg = self._decode_acoustic(data)
        if len(self._recent) >= _RECENT_FRAMES:
            self._recent.pop(next(iter(self._recent)))
        self._recent[data] = msg
        return msg

    def _check_tag(self, data: bytes, size: int, acoustic: bool) -> bytes:
        body, tag = data[:-size], data[-size:]
        if not hmac.compare_digest(self._tag(body, acoustic), tag):
            raise AuthenticationError("tag mismatch: not from this fleet, or altered")
        return body

    def _decode_control(self, data: bytes) -> Message:
        if len(data) < 1 + 1 + CONTROL_TAG_BYTES:
            raise TruncatedError(f"{len(data)} bytes, shorter than any control message")
        body = self._check_tag(data, CONTROL_TAG_BYTES, acoustic=False)
        try:
            fields = msgpack.unpackb(
                body[1:],
                raw=False,
                use_list=False,
                strict_map_key=True,
                max_str_len=4096,
                max_bin_len=1024,
                max_array_len=1024,
                max_map_len=64,
                max_ext_len=0,
            )
        except msgpack.ExtraData:
            raise FormatError("trailing bytes after the msgpack map") from None
        except Exception as exc:
            raise FormatError(f"bad msgpack: {type(exc).__name__}: {exc}") from None
        if not isinstance(fields, dict):
            raise FormatError(f"expected a msgpack map, got {type(fields).__name__}")
        fields = dict(fields)
        code = fields.pop("type", None)
        if type(code) is not int or code in ACOUSTIC_TYPES or code not in MESSAGE_TYPES:
            raise FormatError(f"unknown control message type {code!r}")
        return MESSAGE_TYPES[code].model_validate(fields)

    def _field_widths(self, type_code: int, n_view: int) -> list[int]:
        """Bit widths of a frame's fields, header first (the layout of docs/PROTOCOL.md)."""
        return field_widths(type_code, self.horizon, n_view)

    def state_bytes(self, view_entries: int) -> int:
        """Bytes of an encoded :class:`StateBroadcast` with ``view_entries`` view entries
        (every field has a fixed width: the length follows from the layout alone)."""
        return self._expected_acoustic_length(StateBroadcast.TYPE, view_entries)

    def _expected_acoustic_length(self, type_code: int, n_view: int) -> int:
        length = self._lengths.get((type_code, n_view))
        if length is None:  # once per layout: this runs for every frame heard
            bits = sum(self._field_widths(type_code, n_view))
            length = self._lengths[(type_code, n_view)] = (bits + 7) // 8 + ACOUSTIC_TAG_BYTES
        return length

    def _decode_acoustic(self, data: bytes) -> Message:
        if len(data) > MAX_ACOUSTIC_BYTES:
            raise OversizedError(f"{len(data)} bytes, more than {MAX_ACOUSTIC_BYTES} for a frame")
        type_code = data[0] & 0x1F
        if type_code not in ACOUSTIC_TYPES:
            raise FormatError(f"unknown acoustic message type {type_code}")
        n_view = 0
        if type_code == StateBroadcast.TYPE:
            minimum = self._expected_acoustic_length(type_code, 0)
            if len(data) < minimum:
                raise TruncatedError(f"{len(data)} bytes, a state broadcast takes >= {minimum}")
            offset = self._view_count_bit  # the view count: 4 bits after the fixed fields
            pair = int.from_bytes(data[offset // 8 : offset // 8 + 2], "big")
            n_view = (pair >> (12 - offset % 8)) & 0xF
            if n_view > MAX_VIEW:  # 4 bits hold 15; the model's limit is 14
                raise FormatError(
                    f"invalid field n_view: expected at most {MAX_VIEW}, got {n_view}"
                )
        expected = self._expected_acoustic_length(type_code, n_view)
        if len(data) < expected:
            raise TruncatedError(f"{len(data)} bytes, this frame takes {expected}")
        if len(data) > expected:
            raise FormatError(f"{len(data) - expected} trailing bytes after the frame")
        body = self._check_tag(data, ACOUSTIC_TAG_BYTES, acoustic=True)
        f = self._unpack(body, type_code, n_view)
        sender = f[1]
        if sender == 0:
            raise FormatError("invalid field sender: vehicle 0 is the virtual leader, not a modem")
        pose = _pose_of(f[3], f[4], f[5])
        if type_code == VehicleFaultNotice.TYPE:
            # every value fits its field by construction (widths = ranges), so the model
            # is built without re-validation; the enum codes are checked here
            fields = {
                "kind": _KIND[VehicleFaultNotice],
                "sender": sender,
                "sample": f[2],
                "pose": pose,
                "fault": _member(_FAULTS, FaultStatus, f[6]),
                "incarnation": f[7],
            }
            return _constructed(VehicleFaultNotice, fields)
        end = 6 + 3 * self.horizon
        (v_lo, v_span, v_n), (s_lo, s_span, s_n), (w_lo, w_span, w_n) = self._scales
        profile = tuple(
            (
                v_lo + v_span * f[i] / v_n,
                s_lo + s_span * f[i + 1] / s_n,
                w_lo + w_span * f[i + 2] / w_n,
            )
            for i in range(6, end, 3)
        )
        view = []
        for i in range(end + 4, end + 4 + 3 * n_view, 3):
            if f[i] == 0:
                raise FormatError("invalid field view.vehicle: expected a vehicle id >= 1, got 0")
            state = _member(_MEMBERS, MemberState, f[i + 1])
            view.append(view_entry(f[i], state, f[i + 2]))
        if len({e.vehicle for e in view}) != len(view):
            ids = [e.vehicle for e in view]
            raise FormatError(f"invalid field view: expected one entry per vehicle, got {ids}")
        fields = {
            "kind": _KIND[StateBroadcast],
            "sender": sender,
            "sample": f[2],
            "pose": pose,
            "profile": profile,
            "status": _member(_FAULTS, FaultStatus, f[end]),
            "incarnation": f[end + 1],
            "epoch": f[end + 2],
            "view": tuple(view),
        }
        return _constructed(StateBroadcast, fields)

    def _unpack(self, body: bytes, type_code: int, n_view: int) -> list[int]:
        """The fields of a frame body as unsigned ints, its padding checked (zero)."""
        layout = self._layouts.get((type_code, n_view))
        if layout is None:
            total = 8 * len(body)
            shifts, used = [], 0
            for width in self._field_widths(type_code, n_view):
                used += width
                shifts.append((total - used, (1 << width) - 1))
            layout = (shifts, (1 << (total - used)) - 1)
            self._layouts[(type_code, n_view)] = layout
        shifts, padding = layout
        value = int.from_bytes(body, "big")
        if value & padding:
            raise FormatError("non-zero padding bits")
        return [(value >> shift) & mask for shift, mask in shifts]


def field_widths(type_code: int, horizon: int, n_view: int = 0) -> list[int]:
    """Bit widths of an acoustic frame's fields, header first (docs/PROTOCOL.md), for a
    profile of ``horizon`` rows and ``n_view`` view entries (state broadcasts)."""
    widths = [8, 8, _SAMPLE_BITS, _POS_BITS, _POS_BITS, _HEADING_BITS]
    if type_code == StateBroadcast.TYPE:
        state = [3, _INCARNATION_BITS, 8, 4]
        entry = [8, 2, _INCARNATION_BITS]
        return widths + list(_PROFILE_BITS) * horizon + state + entry * n_view
    return widths + [3, _INCARNATION_BITS]


def state_broadcast_bytes(horizon: int, view_entries: int = 0) -> int:
    """Bytes of an encoded :class:`StateBroadcast` (every field has a fixed width: the
    length follows from the layout alone), its tag included."""
    return (sum(field_widths(StateBroadcast.TYPE, horizon, view_entries)) + 7) // 8 + (
        ACOUSTIC_TAG_BYTES
    )


_M = TypeVar("_M", bound=Message)
_set = object.__setattr__
_KIND = {cls: cls.model_fields["kind"].default for cls in (StateBroadcast, VehicleFaultNotice)}


def _constructed(cls: type[_M], fields: dict[str, Any]) -> _M:
    """The instance ``cls.model_construct(**fields)`` builds, ``fields`` being every field
    in declaration order, its ``kind`` included (the same ``__dict__``, and the same
    fields set: every one but ``kind``, whose default it is), without the per-call loop
    over the fields with which ``model_construct`` looks up aliases and defaults (a
    frame is decoded once per packet and receiver: 99 times a sample per modem in a
    fleet of 100). A test holds it to ``model_construct``."""
    m = cls.__new__(cls)
    _set(m, "__dict__", fields)
    _set(m, "__pydantic_fields_set__", set(fields) - {"kind"})
    _set(m, "__pydantic_extra__", None)
    _set(m, "__pydantic_private__", None)
    return m


def _pose_of(qx: int, qy: int, qtheta: int) -> tuple[float, float, float]:
    theta = qtheta / (1 << _HEADING_BITS) * 2.0 * math.pi
    if theta > math.pi:
        theta -= 2.0 * math.pi
    return (_signed(qx, _POS_BITS) / 100.0, _signed(qy, _POS_BITS) / 100.0, theta)


_FAULTS = {int(m): m for m in FaultStatus}
_MEMBERS = {int(m): m for m in MemberState}


def _member(table: dict[int, Any], cls: type[enum.IntEnum], code: int) -> Any:
    member = table.get(code)
    if member is None:
        raise FormatError(f"{cls.__name__}: no member with code {code}")
    return member


class ReplayGuard:
    """Rejects acoustic messages that are not newer than the last one accepted from the
    same sender (a replay, or a stale duplicate). Sample indices are compared after
    unwrapping the 16-bit wire value around the last accepted one."""

    def __init__(self) -> None:
        self._last: dict[int, int] = {}

    def accept(self, sender: int, wire_sample: int, reference: int | None = None) -> int | None:
        """The unwrapped sample if the message is fresh (and remember it), else ``None``.

        ``reference`` (the receiver's own sample) unwraps the first message of a sender.
        """
        last = self._last.get(sender)
        base = last if last is not None else (reference if reference is not None else wire_sample)
        sample = unwrap_sample(wire_sample, base)
        if last is not None and sample <= last:
            return None
        self._last[sender] = sample
        return sample

    def forget(self, sender: int) -> None:
        """Forget a sender (e.g. one that rebooted with a new incarnation)."""
        self._last.pop(sender, None)
