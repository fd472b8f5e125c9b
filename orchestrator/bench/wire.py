"""``fleet bench wire``: bytes per message, codec speed, quantization and its effect.

For each message type: encoded size, and encode and decode time (median over repeated
calls). For the state broadcast (p = 5, the paper's horizon) also the same content as
JSON and as plain msgpack with float64 numbers. Quantization: the largest error seen on
poses and profiles over the paper scenario, and the paper scenario's formation error
run twice on the same seed: once with followers seeing their leader's pose and profile
exactly, once through the codec (encode, decode) as they would over the modem.
"""

from __future__ import annotations

import json
import math
import time
from typing import Any

import msgpack
import numpy as np

from fleet_agents.control.params import MpcSettings
from fleet_agents.formation.shapes import wedge
from fleet_agents.mission.paths import random_path
from fleet_agents.simulation import simulate_formation
from fleet_agents.wire import messages as m
from fleet_agents.wire.codec import Codec

__all__ = ["example_messages", "run_wire_benchmark"]

_KEY = b"bench-wire-key-0123456789abcdef"


def example_messages(horizon: int = 5) -> list[m.Message]:
    """One typical instance of every message type, the state broadcast first."""
    profile = tuple((0.31 + 0.01 * h, 0.02, -0.03) for h in range(horizon))
    return [
        m.StateBroadcast(
            sender=3,
            sample=1234,
            pose=(1234.56, -89.01, 2.5),
            profile=profile,
            incarnation=2,
            epoch=7,
        ),
        m.VehicleFaultNotice(
            sender=2, sample=75, pose=(1.0, 2.0, 0.3), fault=m.FaultStatus.ESCAPING
        ),
        m.Hello(role="agent", vehicle=4, pid=12345, protocol=1),
        m.Tick(sample=75, time_s=75.0, expected=tuple((v, 75) for v in range(1, 6))),
        m.Ack(vehicle=3, sample=75, sent_seq=75),
        m.Shutdown(reason="run complete"),
        m.AcousticEnvelope(
            sender=3, seq=75, time_s=75.0, position=(1234.56, -89.01), frame=b"\x21" * 32
        ),
        m.Telemetry(
            vehicle=3,
            sample=75,
            time_s=75.0,
            true_pose=(1.0, 2.0, 0.3),
            measured_pose=(1.01, 2.02, 0.31),
            u=(0.3, 0.0, 0.01),
            cost=1.25,
            solver_status="converged",
            iterations=3,
            solve_ms=0.25,
            leader=1,
            followed=1,
            slot=3,
            target=(2.0, -2.0, 0.0),
            fault=m.FaultStatus.OK,
        ),
        m.DropLink(start_s=10.0, end_s=20.0, src=1, dst=2),
        m.Partition(start_s=10.0, end_s=20.0, groups=((1, 2), (3, 4, 5))),
        m.Blackout(start_s=10.0, end_s=20.0, vehicle=3),
        m.OverrideLoss(start_s=10.0, end_s=20.0, loss=0.3),
        m.OverrideDelay(start_s=10.0, end_s=20.0, delay_s=1.5),
        m.Duplicate(start_s=10.0, end_s=20.0, probability=0.1),
        m.Reorder(start_s=10.0, end_s=20.0, max_delay_s=2.0),
        m.Corrupt(start_s=10.0, end_s=20.0, probability=0.1),
    ]


def _median_us(fn: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def _quantization(codec: Codec, seed: int) -> dict[str, Any]:
    settings = MpcSettings()
    ref = random_path(150, np.random.default_rng(seed))
    worst = {"position_m": 0.0, "heading_rad": 0.0, "v": 0.0, "s": 0.0, "w": 0.0}

    def through_codec(leader: int, pose: np.ndarray, profile: np.ndarray) -> tuple[Any, Any]:
        msg = m.StateBroadcast(
            sender=leader,
            sample=0,
            pose=tuple(pose.tolist()),
            profile=tuple(tuple(r) for r in profile.tolist()),
        )
        got = codec.decode(codec.encode(msg))
        assert isinstance(got, m.StateBroadcast)
        q_pose, q_prof = np.array(got.pose), np.array(got.profile)
        worst["position_m"] = max(worst["position_m"], float(np.abs(q_pose[:2] - pose[:2]).max()))
        dth = abs(math.remainder(q_pose[2] - pose[2], 2 * math.pi))
        worst["heading_rad"] = max(worst["heading_rad"], dth)
        for j, name in enumerate(("v", "s", "w")):
            worst[name] = max(worst[name], float(np.abs(q_prof[:, j] - profile[:, j]).max()))
        return q_pose, q_prof

    exact = simulate_formation(wedge(5), ref, settings=settings, seed=seed)
    quant = simulate_formation(wedge(5), ref, settings=settings, seed=seed, link=through_codec)
    e_exact, e_quant = exact.position_error()[20:], quant.position_error()[20:]
    return {
        "max_error": worst,
        "formation_rms_exact_m": float(np.sqrt((e_exact**2).mean())),
        "formation_rms_quantized_m": float(np.sqrt((e_quant**2).mean())),
        "formation_max_exact_m": float(e_exact.max()),
        "formation_max_quantized_m": float(e_quant.max()),
        "constraint_violation_quantized": quant.constraint_violation(settings),
    }


def run_wire_benchmark(*, repeats: int = 2000, seed: int = 1) -> dict[str, Any]:
    """Measure every message type (see the module docstring); returns the report."""
    codec = Codec(_KEY, horizon=5)
    rows = []
    for msg in example_messages():
        data = codec.encode(msg)
        rows.append(
            {
                "type": type(msg).__name__,
                "acoustic": msg.TYPE in m.ACOUSTIC_TYPES,
                "bytes": len(data),
                "encode_us": _median_us(lambda msg=msg: codec.encode(msg), repeats),
                "decode_us": _median_us(lambda data=data: codec.decode(data), repeats),
            }
        )
    state = example_messages()[0]
    content = state.model_dump(mode="json")
    json_bytes = len(json.dumps(content).encode())
    msgpack_bytes = len(msgpack.packb(state.model_dump(mode="python"), use_bin_type=True))
    return {
        "state_broadcast_bytes": rows[0]["bytes"],
        "encode_us": rows[0]["encode_us"],
        "decode_us": rows[0]["decode_us"],
        "json_bytes": json_bytes,
        "msgpack_f64_bytes": msgpack_bytes,
        "micromodem_frame_bytes": 32,
        "types": rows,
        "quantization": _quantization(codec, seed),
    }
