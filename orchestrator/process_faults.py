"""The config's process faults as actions at sample boundaries, for both engines.

``kill`` ends a vehicle's computer before sample ``at_sample``; ``stop`` freezes it
there and ``cont`` (``duration`` samples later) lets it go on. The process engine
carries an action out with SIGKILL, SIGSTOP or SIGCONT; the in-process engine removes
or skips the node. Either way the action is logged as ``fault_injected`` (not the
``cont``), and actions on a vehicle already killed are void.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from fleet_agents.config import FaultSpec
from fleet_agents.wire.messages import FleetEvent

__all__ = ["ProcessAction", "process_actions"]


@dataclass(frozen=True)
class ProcessAction:
    vehicle: int
    action: Literal["kill", "stop", "cont"]
    detail: str

    def event(self, k: int) -> FleetEvent | None:
        """The ``fault_injected`` event of this action at sample ``k`` (None for cont)."""
        if self.action == "cont":
            return None
        return FleetEvent(
            vehicle=self.vehicle,
            sample=k,
            event="fault_injected",
            subject=self.vehicle,
            detail=self.detail,
        )


def process_actions(faults: Sequence[FaultSpec], k: int) -> list[ProcessAction]:
    """The actions due before sample ``k``, in the config's order."""
    out = []
    for f in faults:
        if f.kind == "kill" and k == f.at_sample:
            out.append(ProcessAction(f.vehicle, "kill", "kill"))
        elif f.kind == "stop" and f.duration is not None:
            if k == f.at_sample:
                out.append(ProcessAction(f.vehicle, "stop", f"stop {f.duration} samples"))
            elif k == f.at_sample + f.duration:
                out.append(ProcessAction(f.vehicle, "cont", ""))
    return out
