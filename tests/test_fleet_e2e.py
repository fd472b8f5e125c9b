"""The multiprocess fleet over real Zenoh on loopback: end to end, deterministic,
clean on SIGINT and on a crashing agent, and clear on bad input."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import psutil
import pytest

from fleet_agents.config import RunConfig, load_config
from fleet_agents.simulation import simulate_formation
from fleet_agents.wire import messages as m
from fleet_agents.wire.codec import Codec
from orchestrator.launch import run_fleet
from tests.procs import alive

pytestmark = pytest.mark.zenoh
ROOT = Path(__file__).parent.parent


def _config(name: str, *overrides: str) -> RunConfig:
    return load_config(ROOT / "configs" / name, list(overrides))


def _quiet(_text: str) -> None:
    pass


def test_paper_run_end_to_end(tmp_path: Path) -> None:
    config = _config("paper.yaml", "run.samples=60")
    outcome = run_fleet(config, tmp_path / "run", log=_quiet)
    s = outcome.summary
    assert s["samples_completed"] == 60
    assert s["telemetry_rows"] == 5 * 60
    assert s["constraint_violations"] == 0
    assert s["crashed"] == []
    assert s["barrier_missing"] == 0
    tel = pd.read_csv(tmp_path / "run" / "telemetry.csv")
    assert set(zip(tel["sample"], tel["vehicle"], strict=True)) == {
        (k, v) for k in range(60) for v in range(1, 6)
    }
    assert tel.loc[tel["sample"] >= 30, "err_xy"].max() < 0.5  # converged and bounded
    assert tel.loc[tel["sample"] == 0, "err_xy"].max() > 0.5  # it did start displaced
    for name in ("channel.csv", "timing.csv", "telemetry_v0.csv"):
        assert len(pd.read_csv(tmp_path / "run" / name)) > 0
    for name in (
        "summary.json",
        "events.jsonl",
        "config.yaml",
        "trajectories.png",
        "formation_error.png",
    ):
        assert (tmp_path / "run" / name).stat().st_size > 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    for key in (
        "n_vehicles",
        "samples",
        "clock",
        "seed",
        "config_hash",
        "wall_s",
        "formation_rms_error",
        "formation_max_error_after_transient",
        "constraint_violations",
        "min_separation",
        "msgs_sent",
        "msgs_delivered",
        "bytes_per_msg_max",
        "solver_ms_median",
        "solver_ms_p99",
        "deadline_misses",
        "telemetry_rows",
        "substitutions",
    ):
        assert key in summary, key
    assert summary["bytes_per_msg_max"] == 32


def test_the_fleet_reproduces_the_in_process_loop_exactly(tmp_path: Path) -> None:
    """Over a perfect channel the processes compute exactly what the in-process loop does
    with the codec's quantization in its links: one vehicle model, one controller."""
    config = _config("paper.yaml", "run.samples=40")
    run_fleet(config, tmp_path / "run", log=_quiet)
    settings = config.controller.settings()
    codec = Codec(b"any-key-will-do-here", settings.horizon, settings.limits)

    def through_codec(slot: int, pose: np.ndarray, profile: np.ndarray) -> tuple:
        got = codec.decode(
            codec.encode(
                m.StateBroadcast(
                    sender=slot,
                    sample=0,
                    pose=tuple(float(x) for x in pose),  # type: ignore[arg-type]
                    profile=tuple(tuple(float(x) for x in r) for r in profile),
                )
            )
        )  # type: ignore[arg-type]
        assert isinstance(got, m.StateBroadcast)
        return np.array(got.pose), np.array(got.profile)

    sim = simulate_formation(
        config.fleet.shape_for(),
        config.reference_inputs(),
        settings=settings,
        seed=config.run.seed,
        noise_std=tuple(config.sensors.noise_std),  # type: ignore[arg-type]
        initial_error_std=tuple(config.fleet.initial_error_std),  # type: ignore[arg-type]
        v0_start=np.array(config.fleet.v0_start),
        link=through_codec,
        samples=40,
    )
    with (tmp_path / "run" / "telemetry.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 200
    for r in rows:
        k, i = int(r["sample"]), int(r["vehicle"]) - 1
        got = [float(r["x"]), float(r["y"]), float(r["theta"])]
        assert got == sim.true_poses[k, i].tolist(), (k, i)
        assert [float(r["v"]), float(r["s"]), float(r["w"])] == sim.inputs[k, i].tolist()


def _deterministic_files(folder: Path) -> dict[str, bytes]:
    return {
        p.name: p.read_bytes()
        for p in sorted(folder.iterdir())
        if p.name.startswith(("telemetry", "channel"))
    }


def test_lockstep_runs_are_byte_identical(tmp_path: Path) -> None:
    """Lossy Gilbert-Elliott channel with a link budget and CDMA: same seed, same bytes,
    whether the agents fork from the warm server (the default) or each exec anew."""
    config = _config("lossy.yaml", "run.samples=30")
    a = run_fleet(config, tmp_path / "a", log=_quiet)
    b = run_fleet(
        _config("lossy.yaml", "run.samples=30", "run.agent_start=exec"), tmp_path / "b", log=_quiet
    )
    fa, fb = _deterministic_files(a.run_dir), _deterministic_files(b.run_dir)
    assert set(fa) == {"telemetry.csv", "telemetry_v0.csv", "channel.csv"}
    for name in fa:
        assert fa[name] == fb[name], f"{name} differs between two runs of one config"
    channel = pd.read_csv(a.run_dir / "channel.csv")
    assert (~channel["delivered"]).sum() > 0  # the channel really dropped packets
    other = run_fleet(
        _config("lossy.yaml", "run.samples=30", "run.seed=99"), tmp_path / "c", log=_quiet
    )
    fc = _deterministic_files(other.run_dir)
    assert fc["telemetry.csv"] != fa["telemetry.csv"]
    assert fc["channel.csv"] != fa["channel.csv"]


def _fleet_cli(tmp_path: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "orchestrator.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )


def _wait_running(
    run_dir: Path, sample: int, proc: subprocess.Popen[str], timeout: float = 60.0
) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[0][-2000:]
        try:
            status = json.loads((run_dir / "status.json").read_text())
        except (OSError, ValueError):
            status = {}
        if status.get("state") == "running" and status.get("sample", 0) >= sample:
            return status
        time.sleep(0.05)  # polling a status file the orchestrator writes, not a fixed wait
    raise AssertionError(f"the run did not reach sample {sample} within {timeout} s")


def test_sigint_stops_every_process_and_keeps_a_partial_record(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = _fleet_cli(
        tmp_path, "run", "configs/paper.yaml", "--out", str(run_dir), "--set", "run.samples=100000"
    )
    try:
        status = _wait_running(run_dir, 20, proc)
        children = list(status["children"].values())
        # one per glider (V0 is computed, not run) and the warm server they fork from
        assert sorted(status["children"]) == [*(f"agent-{i}" for i in range(1, 6)), "forkserver"]
        assert len(alive(children)) == 6
        server = psutil.Process(status["children"]["forkserver"])
        for i in range(1, 6):  # forked from the warm server, each in its own session
            agent = status["children"][f"agent-{i}"]
            assert (psutil.Process(agent).ppid(), os.getpgid(agent)) == (server.pid, agent)
            # and ps says what it runs (a forked child would show the server's command)
            title = " ".join(psutil.Process(agent).cmdline()).strip()
            assert title.startswith("fleet-agent agent --config"), title
            assert title.endswith(f"--vehicle {i}"), title
        # the server never opened Zenoh: one thread (no runtime, no BLAS pool), no socket
        assert server.num_threads() == 1
        assert server.net_connections(kind="inet") == []
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, out[-2000:]
    assert "interrupted" in out
    assert alive(children) == []
    tel = pd.read_csv(run_dir / "telemetry.csv")
    assert len(tel) >= 5 * 20
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["interrupted"] is True
    assert summary["samples_completed"] >= 20
    assert json.loads((run_dir / "status.json").read_text())["state"] == "interrupted"


def test_a_crashed_agent_is_reported_and_the_run_goes_on(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc = _fleet_cli(
        tmp_path, "run", "configs/paper.yaml", "--out", str(run_dir), "--set", "run.samples=80"
    )
    try:
        status = _wait_running(run_dir, 20, proc)
        os.kill(status["children"]["agent-5"], signal.SIGKILL)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, out[-3000:]
    assert "agent-5 exited with code -9" in out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["samples_completed"] == 80
    assert [c["vehicle"] for c in summary["crashed"]] == [5]
    assert summary["crashed"][0]["exit_code"] == -9
    events = [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]
    assert any(e["event"] == "process_exited" and e["vehicle"] == 5 for e in events)
    tel = pd.read_csv(run_dir / "telemetry.csv")
    survivors = tel[tel["vehicle"] < 5]
    assert len(survivors) == 4 * 80  # every live vehicle at every sample
    assert alive(list(status["children"].values())) == []


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("fleet:\n  vehicels: 3\n", "fleet.vehicels: unknown key"),
        ("run: {samples: -1}\n", "run.samples"),
    ],
)
def test_bad_config_is_a_clear_error_and_nothing_starts(
    tmp_path: Path, content: str, message: str
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(content)
    out = tmp_path / "never"
    for command in (["validate", str(bad)], ["run", str(bad), "--out", str(out)]):
        res = _cli(*command)
        assert res.returncode == 2
        assert message in res.stdout + res.stderr
        assert str(bad) in res.stdout + res.stderr
    assert not out.exists()


def test_missing_config_file(tmp_path: Path) -> None:
    res = _cli("run", str(tmp_path / "missing.yaml"))
    assert res.returncode == 2
    assert "config file not found" in res.stdout


def test_port_in_use_is_a_clear_error_and_nothing_starts(tmp_path: Path) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        res = _cli("run", "configs/paper.yaml", "--out", str(tmp_path / "r"), "--port", str(port))
    assert res.returncode == 2
    assert f"port {port} on 127.0.0.1 is in use" in res.stdout
    assert not (tmp_path / "r").exists()


def test_an_agent_started_elsewhere_joins_with_the_printed_command(tmp_path: Path) -> None:
    """``--remote 5``: the orchestrator does not start vehicle 5, prints the command for
    another host, and waits for it; here that command runs on loopback."""
    import re
    import shlex
    import threading

    lines: list[str] = []
    printed = threading.Event()

    def log(text: str) -> None:
        lines.append(text)
        if "python -m fleet_agents agent" in text:
            printed.set()

    config = _config("paper.yaml", "run.samples=20")
    result: dict[str, object] = {}

    def orchestrate() -> None:
        result["outcome"] = run_fleet(config, tmp_path / "run", log=log, remote=frozenset({5}))

    thread = threading.Thread(target=orchestrate)
    thread.start()
    remote: subprocess.Popen[str] | None = None
    try:
        assert printed.wait(60)
        text = next(t for t in lines if "python -m fleet_agents agent" in t)
        command = text.strip().splitlines()[-1]
        key = re.search(r"FLEET_KEY=([0-9a-f]+)", command)
        assert key is not None
        args = shlex.split(command.split("python -m fleet_agents ", 1)[1])
        args[args.index("--config") + 1] = str(tmp_path / "run" / "config.yaml")
        remote = subprocess.Popen(
            [sys.executable, "-m", "fleet_agents", *args],
            cwd=tmp_path,
            text=True,
            env=dict(os.environ, FLEET_KEY=key.group(1)),
            start_new_session=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        thread.join(timeout=120)
        assert not thread.is_alive()
        remote.wait(timeout=30)
        assert remote.returncode == 0
    finally:
        if remote is not None and remote.poll() is None:
            os.killpg(remote.pid, signal.SIGKILL)
    tel = pd.read_csv(tmp_path / "run" / "telemetry.csv")
    assert set(zip(tel["sample"], tel["vehicle"], strict=True)) == {
        (k, v) for k in range(20) for v in range(1, 6)
    }
    assert not (tmp_path / "run" / "logs" / "agent-5.log").exists()


def test_no_orphans_even_if_the_orchestrator_is_killed(tmp_path: Path) -> None:
    """SIGKILL leaves the orchestrator no chance to clean up: its children notice that
    their parent is gone and stop by themselves."""
    run_dir = tmp_path / "run"
    proc = _fleet_cli(
        tmp_path, "run", "configs/paper.yaml", "--out", str(run_dir), "--set", "run.samples=100000"
    )
    try:
        status = _wait_running(run_dir, 10, proc)
        children = list(status["children"].values())
        os.kill(status["orchestrator_pid"], signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 15
        while alive(children) and time.monotonic() < deadline:
            time.sleep(0.1)  # waits for the children to notice, bounded
        assert alive(children) == []
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for pid in alive(children if "children" in locals() else []):
            os.kill(pid, signal.SIGKILL)


def test_a_follower_takes_the_first_broadcast_of_a_sender_whatever_its_sample() -> None:
    # A sender's first broadcast is taken even if its sample unwraps below 0 (its clock
    # is far ahead); later ones only if newer. Only the leader's becomes arrays (and
    # those of vehicles near enough to need separation constraints; V3 here is far).
    from fleet_agents.comm.bus import InMemoryHub
    from fleet_agents.process.agent import AgentProcess

    config = load_config(Path("configs/paper.yaml"))
    agent = AgentProcess(config, "r", 2, b"k" * 32, InMemoryHub().bus())
    profile = tuple((0.3, 0.0, 0.0) for _ in range(5))
    heard = [
        m.StateBroadcast(sender=1, sample=65535, pose=(1.0, 0.0, 0.0), profile=profile),
        m.StateBroadcast(sender=1, sample=65535, pose=(9.0, 0.0, 0.0), profile=profile),
        m.StateBroadcast(sender=3, sample=4, pose=(40.0, 0.0, 0.0), profile=profile),
    ]
    agent.shim.collect = lambda now, position: heard  # type: ignore[method-assign]
    agent.sample(0)
    first = agent.station.node.broadcast_of(1)
    assert first is not None
    assert first.sample == -1
    assert first.pose[0] == 1.0  # the repeat of the same sample was ignored
    assert 3 not in agent.station.node._heard  # not its leader: kept as the message, not as arrays
    assert agent.station.node.broadcast_of(3) is not None


def test_a_requested_stop_sticks_even_when_a_message_is_waiting(tmp_path: Path) -> None:
    # Python 3.11's wait_for can swallow a cancellation that coincides with a message;
    # the orchestrator's stop flag must end the run anyway.
    import asyncio

    from orchestrator.launch import _Fleet

    fleet = _Fleet(
        load_config(Path("configs/paper.yaml")),
        tmp_path,
        None,
        print,
        None,
        "127.0.0.1",
        frozenset(),
    )

    async def main() -> None:
        queue: asyncio.Queue[m.Ack | m.Hello] = asyncio.Queue()
        ack = m.Ack(vehicle=1, sample=0)
        queue.put_nowait(ack)
        assert await fleet._next(queue, 0.1) == ack  # no stop: messages flow
        queue.put_nowait(ack)
        fleet._stop_requested = True
        with pytest.raises(asyncio.CancelledError):
            await fleet._next(queue, 0.1)

    asyncio.run(main())
