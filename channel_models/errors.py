"""The exception tree of the whole framework, declared in this one module.

It lives in the bottom package (the medium imports nothing of ours, and every other
package may import it); users import it as :mod:`fleet_agents.errors`, which re-exports
every name. ::

    FleetError                    root: catch this to catch anything we raise on purpose
    ├── ArgumentError             (also ValueError) a call got an argument of the wrong
    │                             shape, type or value: a bug in the caller; the message
    │                             names the argument, what was expected and what was got
    ├── ConfigError               (also ValueError) a configuration is invalid
    ├── SolverError               the QP solver refused or could not take the data it was
    │                             given (non-finite values, a factorization that failed);
    │                             the controller turns this, and only this, into a
    │                             ``qp_failed`` step with a safe input
    │   └── SolverLibraryError    (also RuntimeError) the OSQP library is missing or is not
    │                             the build the binding was written for
    ├── ProtocolError             bytes that are not a valid message of this fleet
    │   ├── TruncatedError        shorter than its layout
    │   ├── OversizedError        longer than any message may be
    │   ├── VersionError          unknown protocol version or marker
    │   ├── AuthenticationError   bad tag: not from this fleet, or tampered
    │   ├── FormatError           well framed but wrong: unknown type, bad types or
    │   │                         values, trailing bytes, too deep or too large containers
    │   └── EncodeError           a message this codec cannot put on the wire
    ├── BusClosedError            a bus or inbox used after it was closed
    ├── ShimError                 a message the modem cannot send (over the frame budget,
    │                             or a modem used after close)
    ├── RouterError               the embedded Zenoh router could not start
    ├── RunError                  a run could not start or could not go on (nothing is
    │                             left running)
    └── RecordError               a run folder or its journal cannot be read (not a run
                                  folder, a damaged file)

Numerical trouble inside a control step (an infeasible or failed QP) is *not* an
exception to the caller: the controller returns a status and a safe input instead. An
:class:`ArgumentError` raised inside a step is a bug and propagates.
"""

from __future__ import annotations

__all__ = [
    "ArgumentError",
    "AuthenticationError",
    "BusClosedError",
    "ConfigError",
    "EncodeError",
    "FleetError",
    "FormatError",
    "OversizedError",
    "ProtocolError",
    "RecordError",
    "RouterError",
    "RunError",
    "ShimError",
    "SolverError",
    "SolverLibraryError",
    "TruncatedError",
    "VersionError",
]


class FleetError(Exception):
    """Root of every exception this framework raises on purpose."""


class ArgumentError(FleetError, ValueError):
    """An argument has the wrong shape, type or value."""


class ConfigError(FleetError, ValueError):
    """A configuration (file or object) is invalid."""


class SolverError(FleetError):
    """The QP solver refused the data of a step (see the module docstring)."""


class SolverLibraryError(SolverError, RuntimeError):
    """The OSQP library is missing or is not the build the binding was written for."""


class ProtocolError(FleetError):
    """Bytes that are not a valid message of this fleet (``reason``: a short code)."""

    reason: str = "protocol"


class TruncatedError(ProtocolError):
    reason = "truncated"


class OversizedError(ProtocolError):
    reason = "oversized"


class VersionError(ProtocolError):
    reason = "version"


class AuthenticationError(ProtocolError):
    reason = "tag"


class FormatError(ProtocolError):
    reason = "format"


class EncodeError(ProtocolError):
    reason = "encode"


class BusClosedError(FleetError):
    """A bus (or inbox) was used after it was closed."""


class ShimError(FleetError):
    """A message cannot be sent (over the frame budget, or a shim used after close)."""


class RouterError(FleetError):
    """The embedded router could not start."""


class RunError(FleetError):
    """The run could not start or could not go on (nothing is left running)."""


class RecordError(FleetError):
    """A run folder, or a file in it, cannot be read as a record."""
