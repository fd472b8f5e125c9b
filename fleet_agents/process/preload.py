"""What the warm parent of local agents imports before it forks them.

The orchestrator forks its agents from a server that has imported this module once
(multiprocessing's forkserver with preload): every module an agent runs, the solver's
package (``osqp`` and SciPy's sparse matrices) and Zenoh's bindings. Importing opens
nothing: no Zenoh session, no runtime thread (an agent opens its session after the
fork). Last, the heap is frozen (``gc.freeze``), so the collector of a child never
writes to the pages it shares with the parent and its siblings.
"""

from __future__ import annotations

import gc

import zenoh  # noqa: F401 - the bindings only: a session is opened after the fork

import fleet_agents.__main__
import fleet_agents.process.agent  # noqa: F401
from fleet_agents.control import qp

qp.preload()
gc.collect()
gc.freeze()
