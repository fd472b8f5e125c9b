"""One fleet on two hosts: two Linux network namespaces joined by a veth pair, each with
its own Zenoh router, the routers peered (the deployment shape). The orchestrator and
vehicles 1-3 run in the first, vehicles 4 and 5 in the second, started with the command
the orchestrator prints; the lockstep record is byte for byte a one-host run's.

Addresses exist only inside the two namespaces the test creates (and removes); where
namespaces cannot be created (not root, no iproute2, a container without the right),
the test skips and says why.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fleet_agents.config import load_config
from orchestrator.inprocess import run_inprocess
from tests.procs import children

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper.yaml"
FILES = ("telemetry.csv", "telemetry_v0.csv", "channel.csv")
SETS = ["run.samples=40", "faults=[]"]

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


@contextlib.contextmanager
def _two_hosts() -> Iterator[tuple[str, str, str, str]]:
    """Namespaces ``a`` and ``b`` joined by a veth pair; yields (a, b, addr_a, addr_b).
    Everything made here is removed at the end."""
    if shutil.which("ip") is None:
        pytest.skip("iproute2 (the ip command) is not installed: cannot make namespaces")
    tag = secrets.token_hex(3)
    a, b = f"fleet-a-{tag}", f"fleet-b-{tag}"
    made = _ip("netns", "add", a)
    if made.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {made.stderr.strip()}")
    net = 10 + secrets.randbelow(240)
    addr_a, addr_b = f"10.213.{net}.1", f"10.213.{net}.2"
    try:
        steps = [
            ("netns", "add", b),
            ("link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}"),
            ("link", "set", f"va{tag}", "netns", a),
            ("link", "set", f"vb{tag}", "netns", b),
            ("-n", a, "addr", "add", f"{addr_a}/24", "dev", f"va{tag}"),
            ("-n", b, "addr", "add", f"{addr_b}/24", "dev", f"vb{tag}"),
            ("-n", a, "link", "set", f"va{tag}", "up"),
            ("-n", b, "link", "set", f"vb{tag}", "up"),
            ("-n", a, "link", "set", "lo", "up"),
            ("-n", b, "link", "set", "lo", "up"),
        ]
        for step in steps:
            done = _ip(*step)
            if done.returncode != 0:
                pytest.skip(f"cannot set up the namespaces (ip {' '.join(step)}): {done.stderr}")
        yield a, b, addr_a, addr_b
    finally:
        for ns in (a, b):  # removing a namespace removes its end of the veth pair
            _ip("netns", "del", ns)


def _in(ns: str, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(
        ["ip", "netns", "exec", ns, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        cwd=ROOT,
        env=dict(os.environ if env is None else env, RUST_LOG="error", PYTHONUNBUFFERED="1"),
    )


def _line(proc: subprocess.Popen[str], pattern: str, timeout: float) -> str:
    """The first line of ``proc``'s output that matches ``pattern``."""
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        seen.append(line)
        if re.search(pattern, line):
            return line
    raise AssertionError(f"no line matching {pattern!r} in:\n{''.join(seen)[-2000:]}")


def test_a_fleet_split_over_two_hosts_records_what_one_host_records(tmp_path: Path) -> None:
    one_host = tmp_path / "one-host"
    run_inprocess(load_config(PAPER, SETS), one_host, log=lambda _t: None, figures=False)
    run_dir = tmp_path / "two-hosts"
    sets = [a for s in SETS for a in ("--set", s)]
    python = sys.executable
    with _two_hosts() as (a, b, addr_a, addr_b), children() as procs:
        orchestrator = _in(
            a, python, "-m", "orchestrator.cli", "run", str(PAPER), *sets, "--out",
            str(run_dir), "--listen", addr_a, "--port", "7447", "--remote", "4,5",
        )  # fmt: skip
        procs.append(orchestrator)
        router = _in(
            b, python, "-m", "orchestrator.cli", "router", "--listen", addr_b, "--port",
            "7447", "--connect", f"tcp/{addr_a}:7447",
        )  # fmt: skip
        procs.append(router)
        _line(router, r"^ready$", 30)
        for vehicle in (4, 5):
            printed = _line(
                orchestrator, rf"python -m fleet_agents agent .*--vehicle {vehicle}", 60
            )
            key = re.search(r"FLEET_KEY=([0-9a-f]+)", printed)
            assert key is not None, printed
            args = shlex.split(printed.split("python -m fleet_agents ", 1)[1])
            args[args.index("--config") + 1] = str(run_dir / "config.json")
            # the vehicles of host b connect to b's router, not across to a's
            args[args.index("--endpoint") + 1] = f"tcp/{addr_b}:7447"
            env = dict(os.environ, FLEET_KEY=key.group(1))
            procs.append(_in(b, python, "-m", "fleet_agents", *args, env=env))
        assert orchestrator.wait(timeout=180) == 0, (
            orchestrator.stdout.read() if orchestrator.stdout else ""
        )
        for agent in procs[2:]:
            assert agent.wait(timeout=30) == 0
    for name in FILES:
        assert (run_dir / name).read_bytes() == (one_host / name).read_bytes(), name
    assert not (run_dir / "logs" / "agent-4.log").exists()  # it ran on the other host
    assert (run_dir / "logs" / "agent-3.log").exists()
