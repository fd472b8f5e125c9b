"""Crash-safe records: the journal, status.json after every sample, ``fleet summarize``,
and ``fleet run`` killed with SIGKILL mid-run (both engines)."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import pytest

from fleet_agents.config import load_config
from fleet_agents.errors import RecordError
from fleet_agents.wire.messages import FleetEvent
from orchestrator.bench.crash import compare_records, kill_and_recover
from orchestrator.inprocess import run_inprocess
from orchestrator.journal import JOURNAL_NAME, Journal, read_journal
from orchestrator.runfolder import summarize_folder

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper.yaml"


def _quiet(_text: str) -> None:
    pass


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper run, undisturbed, in process."""
    out = tmp_path_factory.mktemp("ref") / "paper"
    run_inprocess(load_config(PAPER, ["run.engine=inprocess"]), out, log=_quiet, figures=False)
    return out


def _event(k: int) -> FleetEvent:
    return FleetEvent(vehicle=1, sample=k, event="suspect", subject=2, detail="x")


def test_journal_reads_back_every_whole_entry_and_ignores_a_cut_last_one(
    tmp_path: Path,
) -> None:
    path = tmp_path / JOURNAL_NAME
    journal = Journal(path)
    for k in range(5):
        journal.message(_event(k))
        journal.channel(k, 1, [(1.0, 2, k, "state", 32, True, "delivered")])
        journal.event({"event": "tick", "sample": k})
        journal.flush()
    journal.close()
    entries = list(read_journal(path))
    assert len(entries) == 15
    assert entries[0] == _event(0)
    assert entries[1] == (
        0,
        1,
        [(1.0, 2, 0, "state", 32, True, "delivered")],
    )
    data = path.read_bytes()
    path.write_bytes(data[:-3])  # the last entry cut short, as by a kill mid-write
    assert len(list(read_journal(path))) == 14


def test_journal_entries_that_do_not_read_are_an_error(tmp_path: Path) -> None:
    path = tmp_path / JOURNAL_NAME
    path.write_bytes(msgpack.packb(("m", {"type": 200})) + msgpack.packb(("z", 1)))
    with pytest.raises(RecordError, match="entry 0"):
        list(read_journal(path))
    path.write_bytes(msgpack.packb(("z", 1)))
    with pytest.raises(RecordError, match="expected a tag m, c or e, got 'z'"):
        list(read_journal(path))


def test_status_says_where_the_run_is_after_every_sample(tmp_path: Path) -> None:
    out = tmp_path / "run"
    seen: list[tuple[int, int | None, bool]] = []

    def progress(done: int, _total: int) -> None:
        status = json.loads((out / "status.json").read_text())
        seen.append(
            (status["sample"], status["last_complete_sample"], (out / JOURNAL_NAME).is_file())
        )

    config = load_config(PAPER, ["run.engine=inprocess", "run.samples=12"])
    run_inprocess(config, out, progress, log=_quiet, figures=False)
    assert seen == [(k + 1, k, True) for k in range(12)]
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "done"
    assert status["last_complete_sample"] == 11
    assert not (out / JOURNAL_NAME).exists()  # the record is written: no journal left


def test_summarize_refuses_what_is_not_a_cut_run(tmp_path: Path, reference: Path) -> None:
    with pytest.raises(RecordError, match="not a run folder"):
        summarize_folder(tmp_path, log=_quiet)
    before = (reference / "summary.json").read_bytes()
    outcome = summarize_folder(reference, log=_quiet)  # complete: left as it is
    assert not outcome.summary.get("cut")
    assert (reference / "summary.json").read_bytes() == before
    running = tmp_path / "running"
    running.mkdir()
    (running / "config.json").write_text((reference / "config.json").read_text())
    (running / "status.json").write_text(json.dumps({"state": "running", "orchestrator_pid": 1}))
    with pytest.raises(RecordError, match="still going on"):
        summarize_folder(running, log=_quiet)


@pytest.mark.slow
@pytest.mark.processes
@pytest.mark.parametrize(("at_sample", "jitter_s"), [(1, 0.0), (57, 0.003), (148, 0.01)])
def test_inprocess_run_killed_loses_no_complete_sample(
    tmp_path: Path, reference: Path, at_sample: int, jitter_s: float
) -> None:
    cut = tmp_path / "cut"
    row = kill_and_recover(PAPER, cut, at_sample, ("run.engine=inprocess",), jitter_s)
    assert row["cut"]
    assert row["orphans"] == 0
    assert row["recovered"] >= row["seen"] >= at_sample
    lost, _partial = compare_records(reference, cut, row["recovered"])
    assert lost == 0
    status = json.loads((cut / "status.json").read_text())
    assert status["state"] == "cut"
    assert status["last_complete_sample"] == row["recovered"] - 1
    summary = json.loads((cut / "summary.json").read_text())
    assert summary["interrupted"]
    assert summary["telemetry_rows"] >= 5 * row["recovered"]
    assert not (cut / JOURNAL_NAME).exists()
    assert (cut / "formation_error.png").is_file()


@pytest.mark.slow
@pytest.mark.chaos
def test_process_run_killed_loses_no_complete_sample_and_leaves_no_agent(
    tmp_path: Path, reference: Path
) -> None:
    cut = tmp_path / "cut"
    row = kill_and_recover(PAPER, cut, 63, ("run.engine=process",), 0.004)
    assert row["orphans"] == 0
    assert row["cut"]
    assert row["recovered"] >= row["seen"] >= 63
    # the process engine's lockstep record is the in-process one, byte for byte
    lost, _partial = compare_records(reference, cut, row["recovered"])
    assert lost == 0


def _fail_at(monkeypatch: pytest.MonkeyPatch, sample: int) -> None:
    """Make every vehicle raise at ``sample`` (a bug inside the run)."""
    from fleet_agents.vehicle import Vehicle

    real = Vehicle.sample

    def broken(self: Vehicle, k: int, now: float | None = None) -> object:
        if k == sample:
            raise RuntimeError(f"a bug at sample {sample}")
        return real(self, k, now)

    monkeypatch.setattr(Vehicle, "sample", broken)


def test_a_run_that_fails_keeps_its_journal_and_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A bug inside the run: the status says failed (not running under a live pid),
    the journal is closed and kept, and fleet summarize rebuilds what was recorded."""
    _fail_at(monkeypatch, 10)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError, match="a bug at sample 10"):
        run_inprocess(load_config(PAPER, ["run.engine=inprocess"]), out, log=_quiet, figures=False)
    status = json.loads((out / "status.json").read_text())
    assert status["state"] == "failed"
    assert status["last_complete_sample"] == 9
    assert (out / JOURNAL_NAME).is_file()
    monkeypatch.undo()
    outcome = summarize_folder(out, log=_quiet)
    assert outcome.summary["cut"]
    assert outcome.summary["samples_completed"] == 10
    assert outcome.summary["telemetry_rows"] == 50


def test_summarize_survives_a_power_cut_an_empty_status_and_a_garbage_tail(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """After a power cut the status can be empty and the journal end in zeros: what was
    whole is rebuilt, the samples complete are read from the acks, with a warning."""
    _fail_at(monkeypatch, 12)
    out = tmp_path / "run"
    with pytest.raises(RuntimeError):
        run_inprocess(load_config(PAPER, ["run.engine=inprocess"]), out, log=_quiet, figures=False)
    monkeypatch.undo()
    (out / "status.json").write_text("")  # renamed, but its data never reached the disk
    with (out / JOURNAL_NAME).open("ab") as fh:
        fh.write(b"\x00" * 4096)  # a tail the disk never wrote
    warnings: list[str] = []
    outcome = summarize_folder(out, log=warnings.append)
    assert any("does not read" in w for w in warnings)
    assert outcome.summary["samples_completed"] == 12  # from the acks
    assert outcome.summary["telemetry_rows"] == 5 * 12


def test_the_recorder_counts_record_messages_per_sample_and_forgets_old_samples() -> None:
    """The lockstep barrier waits until it holds the record messages each ack counts
    (``Recorder.records_of``). The counts are kept for recent samples only: a
    100,000-sample mission must not keep one entry per vehicle and sample."""
    from fleet_agents.comm.bus import FleetKeys, InMemoryHub
    from fleet_agents.wire.codec import Codec
    from orchestrator.record import _COUNTED, Recorder

    hub = InMemoryHub()
    keys = FleetKeys("count")
    codec = Codec(b"k" * 32, 5)
    recorder = Recorder(hub.bus(), keys, codec)
    sender = hub.bus()
    samples = 1000
    for k in range(samples):
        for index in (0, 1):  # two events of vehicle 1 (a replay would be counted once)
            event = FleetEvent(vehicle=1, sample=k, index=index, event="suspect", subject=2)
            sender.publish(keys.record("events"), codec.encode(event))
    assert recorder.records_of(samples - 1, 1) == 2
    assert recorder.records_of(samples - 1, 2) == 0
    assert recorder.records_of(0, 1) == 0  # forgotten
    assert len(recorder._records) <= _COUNTED
