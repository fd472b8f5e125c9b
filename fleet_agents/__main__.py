"""``python -m fleet_agents agent ...``: one glider's process of a fleet.

The fleet key (hex) comes from the environment variable ``FLEET_KEY`` (never on the
command line, where other users could read it). Exit codes: 0 after a shutdown, 2 for
bad arguments or config.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys

from fleet_agents.errors import FleetError


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fleet_agents")
    parser.add_argument("role", choices=["agent"], help="the process to run (a glider)")
    parser.add_argument(
        "--config",
        required=True,
        help="the run's resolved config (YAML, or JSON if it ends in .json)",
    )
    parser.add_argument("--run", required=True, help="run id (key-expression prefix)")
    parser.add_argument("--endpoint", required=True, help="Zenoh router, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--vehicle", type=int, required=True, help="vehicle id, 1..N")
    args = parser.parse_args(argv)
    from fleet_agents.config import load_config
    from fleet_agents.process.agent import AgentProcess, serve

    try:
        key = bytes.fromhex(os.environ.get("FLEET_KEY", ""))
        if len(key) < 16:
            raise FleetError("FLEET_KEY: expected at least 16 bytes as hex in the environment")
        config = load_config(args.config)
        if not 1 <= args.vehicle <= config.fleet.vehicles:
            raise FleetError(f"--vehicle: expected 1..{config.fleet.vehicles}, got {args.vehicle}")
    except (FleetError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    def make(bus):  # type: ignore[no-untyped-def]
        return AgentProcess(config, args.run, args.vehicle, key, bus)

    return asyncio.run(serve(make, args.endpoint))


if __name__ == "__main__":
    sys.exit(main())
