"""What a run says about itself at the end: its key figures with their units and the
story of every fault (``fleet run``, ``fleet summarize`` and the Python API print it).
"""

from __future__ import annotations

from typing import Any

__all__ = ["HEADLINE", "fault_timeline", "figure_rows"]

HEADLINE: tuple[tuple[str, str, str], ...] = (
    ("n_vehicles", "vehicles", ""),
    ("samples_completed", "samples completed", ""),
    ("clock", "clock", ""),
    ("engine", "engine", ""),
    ("seed", "seed", ""),
    ("wall_s", "wall time", "s"),
    ("sim_s", "first sample to last", "s"),
    ("formation_rms_before_fault", "formation error, RMS, before the first fault", "m"),
    ("formation_rms_reforming", "formation error, RMS, fault to re-formed", "m"),
    ("formation_rms_after_reform", "formation error, RMS, after re-forming", "m"),
    ("formation_rms_error", "formation error, RMS, whole run after the transient", "m"),
    ("formation_max_error_after_transient", "formation error, max after the transient", "m"),
    ("min_separation", "closest two gliders in the plane", "m"),
    ("constraint_violations", "input-constraint violations (1a)-(1b)", ""),
    ("msgs_sent", "acoustic messages sent", ""),
    ("msgs_delivered", "acoustic messages accepted (summed over receivers)", ""),
    ("bytes_per_msg_max", "largest frame", "B"),
    ("solver_ms_median", "D-MPC step, median", "ms"),
    ("solver_ms_p99", "D-MPC step, p99", "ms"),
    ("deadline_misses", "deadline misses", ""),
    ("barrier_missing", "lockstep barrier shortfall (messages)", ""),
    ("telemetry_rows", "telemetry rows", ""),
)
"""``(summary key, label, unit)`` of the figures printed at the end of a run."""


def _text(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def figure_rows(summary: dict[str, Any]) -> list[tuple[str, str, str]]:
    """``(label, value, unit)`` for every headline figure the summary has."""
    return [(label, _text(summary[key]), unit) for key, label, unit in HEADLINE if key in summary]


def fault_timeline(summary: dict[str, Any], sample_period_s: float | None = None) -> list[str]:
    """One paragraph per vehicle that left the formation: the fault (kind, sample), who
    detected it and when, who took which slot, when every survivor agreed, when the fleet
    re-formed. Empty when nobody left."""
    period = f" ({sample_period_s:g} s per sample)" if sample_period_s else ""
    lines: list[str] = []
    for s in summary.get("substitutions", []):
        v = f"V{s['faulty']}"
        what = s.get("kind") or "no injected fault (silence or a false verdict)"
        fault = f"{v}: {what}"
        if s.get("k_fault") is not None:
            fault += f", from sample {s['k_fault']}"
        lines.append(fault)
        by = ", ".join(f"V{w}" for w in s.get("detected_by", []))
        delay = s.get("detection_delay")
        lines.append(
            f"  detected at {s['k_detected']}"
            + (f" by {by}" if by else "")
            + (f", {delay} samples after the fault" if delay is not None else "")
            + (
                f"; agreed by every survivor at {s['k_agreed']}"
                if s.get("k_agreed") is not None
                else ""
            )
        )
        moves = s.get("moves") or []
        if moves:
            chain = "; ".join(f"V{m} moves from slot {a} to slot {b}" for m, a, b in moves)
            lines.append(f"  slot {s['slot']}: {chain}")
        elif s.get("slot") is not None:
            lines.append(f"  slot {s['slot']} was a leaf: nobody moves up")
        if s.get("k_reformed") is not None:
            since = s["k_reformed"] - s["k_detected"]
            lines.append(f"  re-formed at {s['k_reformed']}, {since} samples after detection")
        else:
            lines.append("  not re-formed by the end of the run")
        if s.get("recovered") is not None:
            lines.append(f"  re-admitted at {s['recovered']}")
    if lines and period:
        lines.insert(0, f"fault timeline{period}:")
    elif lines:
        lines.insert(0, "fault timeline:")
    return lines
