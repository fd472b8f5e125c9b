"""An embedded Zenoh router on loopback: no separate daemon to install.

``with EmbeddedRouter() as router:`` opens a Zenoh session in router mode listening on
``tcp/127.0.0.1:<port>`` (a free port unless one is given) with multicast scouting off;
``router.endpoint`` is what agents connect to. Agents on other hosts can connect to a
router started with ``host="0.0.0.0"`` (or any address of this machine), or to a router
of their own host that ``connect`` peers with this one (``fleet router``: one router per
host, the deployment shape).
"""

from __future__ import annotations

import socket
from types import TracebackType
from typing import Any

from fleet_agents.comm.zenoh_bus import ZenohBus, zenoh_config
from fleet_agents.errors import RouterError

__all__ = ["EmbeddedRouter", "RouterError", "free_port"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port: int = sock.getsockname()[1]
        return port


def _port_in_use(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return True
    return False


class EmbeddedRouter:
    """A Zenoh router hosted in this process (see the module docstring)."""

    def __init__(
        self, host: str = "127.0.0.1", port: int | None = None, connect: list[str] | None = None
    ) -> None:
        self.host = host
        self.connect = list(connect or [])
        self.requested_port = port
        self.port: int | None = None
        self._session: Any = None

    @property
    def endpoint(self) -> str:
        """Where processes on this machine connect (loopback when listening everywhere)."""
        if self.port is None:
            raise RouterError("the router is not running")
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"tcp/{host}:{self.port}"

    @property
    def public_endpoint(self) -> str:
        """Where processes on other hosts connect."""
        if self.port is None:
            raise RouterError("the router is not running")
        host = "<this host's address>" if self.host in ("0.0.0.0", "") else self.host
        return f"tcp/{host}:{self.port}"

    def start(self) -> EmbeddedRouter:
        import zenoh

        attempts = 1 if self.requested_port is not None else 3
        last: Exception | None = None
        for _ in range(attempts):
            port = self.requested_port or free_port(self.host)
            if _port_in_use(self.host, port):
                last = RouterError(
                    f"port {port} on {self.host} is in use: choose another port, or omit it "
                    "to take a free one"
                )
                continue
            try:
                self._session = zenoh.open(
                    zenoh_config("router", listen=[f"tcp/{self.host}:{port}"], connect=self.connect)
                )
            except Exception as exc:  # zenoh reports bind failures as ZError
                last = RouterError(f"cannot listen on tcp/{self.host}:{port}: {exc}")
                continue
            self.port = port
            return self
        assert last is not None
        raise last

    def bus(self) -> ZenohBus:
        """A bus on the router's own session (for the orchestrator's traffic)."""
        if self._session is None:
            raise RouterError("the router is not running")
        return ZenohBus([], session=self._session)

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None
            self.port = None

    def __enter__(self) -> EmbeddedRouter:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
