"""The replay of a run: drawn from the CSV files of any run folder (also a partial one),
one frame per sample shown, faulty and escaped vehicles found, clear errors."""

from __future__ import annotations

import csv
import warnings
from pathlib import Path

import numpy as np
import pytest
from matplotlib import animation
from PIL import Image

from fleet_agents.errors import ArgumentError, FleetError
from orchestrator.animate import animate_run, load_replay, replay_frame
from orchestrator.cli import main

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper.yaml"
COLUMNS = ["sample", "time_s", "vehicle", "leader", "x", "y", "theta", "fault", "removed"]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short recorded run of the paper's scenario (12 samples, in process)."""
    out = tmp_path_factory.mktemp("replay") / "paper"
    args = ["run", str(PAPER), "--engine", "inprocess", "--set", "run.samples=12"]
    assert main([*args, "--out", str(out)]) == 0
    return out


def _frames(path: Path) -> int:
    with Image.open(path) as gif:
        assert gif.format == "GIF"
        assert gif.size == (900, 600)
        return int(getattr(gif, "n_frames", 1))


@pytest.mark.parametrize(("every", "frames"), [(1, 12), (5, 3)])
def test_gif_has_one_frame_per_sample_shown(
    run: Path, tmp_path: Path, every: int, frames: int
) -> None:
    out = animate_run(run, tmp_path / "replay.gif", every=every, fps=4)
    assert _frames(out) == frames
    with Image.open(out) as gif:
        assert gif.info["duration"] == 250  # ms, at 4 frames per second
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind


def test_default_file_is_replay_gif_in_the_run_folder(run: Path) -> None:
    out = animate_run(run, every=4)
    assert out == run / "replay.gif"
    assert _frames(out) == 3


def test_partial_run_folder(run: Path, tmp_path: Path) -> None:
    """An interrupted run: only the telemetry so far, V0's record even shorter, no
    summary or config."""
    for name, last in (("telemetry.csv", 6), ("telemetry_v0.csv", 4)):
        lines = (run / name).read_text().splitlines(keepends=True)
        kept = [line for line in lines[1:] if int(line.split(",", 1)[0]) <= last]
        (tmp_path / name).write_text(lines[0] + "".join(kept))
    assert _frames(animate_run(tmp_path)) == 7
    replay = load_replay(tmp_path)
    assert np.isnan(replay.v0[5:]).all()
    assert np.isfinite(replay.v0[:5]).all()


def _write(folder: Path, rows: list[list[object]], columns: list[str] = COLUMNS) -> None:
    with (folder / "telemetry.csv").open("w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(columns)
        out.writerows(rows)


def _fleet(samples: int = 6) -> list[list[object]]:
    """Four vehicles behind V0 (V1 follows V0, V2 and V3 follow V1, V4 follows V3): V2
    escapes at sample 2 and holds V1 and V3 out (out of the plane, it is no witness), V1
    and V4 hold V3 out from sample 3, V4 is missing from sample 4, V1's own FDI reports a
    fault at sample 5."""
    rows: list[list[object]] = []
    for k in range(samples):
        for v, lead in ((1, 0), (2, 1), (3, 1), (4, 3)):
            if v == 4 and k >= 4:
                continue
            fault = 4 if (v == 2 and k >= 2) else 1 if (v == 1 and k == 5) else 0
            removed = "[3]" if (v in (1, 4) and k >= 3) else "[]"
            if v == 4 and k == 3:
                removed = "3"  # run folders written before the brackets
            if v == 2 and k >= 2:
                removed = "[1;3]"
            rows.append([k, float(k), v, lead, k - 2.0 * v, float(v), 0.1 * v, fault, removed])
    return rows


def test_faulty_escaped_and_lost_vehicles_are_found(tmp_path: Path) -> None:
    _write(tmp_path, _fleet())
    replay = load_replay(tmp_path)
    assert replay.vehicles == (1, 2, 3, 4)
    assert replay.samples.tolist() == [0, 1, 2, 3, 4, 5]
    escaped = [[int(k >= 2 and v == 2) for v in range(1, 5)] for k in range(6)]
    assert replay.escaped.astype(int).tolist() == escaped
    faulty = [
        [0, 0, 0, 0],
        [0, 0, 0, 0],
        [0, 0, 0, 0],
        [0, 0, 1, 0],  # V3: held out by V1 and V4, both in the plane
        [0, 0, 1, 1],  # V4: missing; V3 held out by V1, the only in-plane other
        [1, 0, 1, 1],  # V1: its own FDI
    ]
    assert replay.faulty.astype(int).tolist() == faulty
    assert replay.present[:, 3].tolist() == [True] * 4 + [False] * 2
    np.testing.assert_array_equal(replay.pose[5, 3], replay.pose[3, 3])  # its last pose
    assert replay.leader[0].tolist() == [0, 1, 1, 3]
    assert np.isnan(replay.v0).all()  # no telemetry_v0.csv: no V0 drawn


def test_a_frame_of_every_kind_of_vehicle_draws_without_warnings(tmp_path: Path) -> None:
    _write(tmp_path, _fleet())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = replay_frame(tmp_path, 5, trail=3)
        gif = animate_run(tmp_path)
    with Image.open(out) as png:
        assert png.format == "PNG"
        assert png.size == (1080, 720)
    assert _frames(gif) == 6


@pytest.mark.parametrize(
    ("columns", "rows", "match"),
    [
        (None, None, "telemetry.csv: not found"),
        (COLUMNS, [], "expected telemetry rows, got none"),
        (COLUMNS[:-3], [[0, 0.0, 1, 0, 1.0, 2.0]], "missing theta"),
        (COLUMNS, [[0, 0.0, 1, 0, "east", 2.0, 0.0, 0, "[]"]], "line 2, column x: .* 'east'"),
        (COLUMNS, [[0, 0.0, "", 0, 1.0, 2.0, 0.0, 0, "[]"]], "column vehicle: expected"),
        (COLUMNS, [[0, 0.0, 1, 0, "", "", 0.0, 0, "[]"]], "expected positions"),
        (COLUMNS, [[0, 0.0, 1, 0, 1.0, 2.0, 0.0, 0, "[V2]"]], "column removed: .*'\\[V2\\]'"),
    ],
)
def test_not_a_run_folder_is_a_clear_error(
    tmp_path: Path,
    columns: list[str] | None,
    rows: list[list[object]] | None,
    match: str,
) -> None:
    if columns is not None and rows is not None:
        _write(tmp_path, rows, columns)
    with pytest.raises(FleetError, match=match):
        animate_run(tmp_path)
    assert not list(tmp_path.glob("*.gif"))


def test_bad_arguments(run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ArgumentError, match=r"expected a \.gif or \.mp4 file"):
        animate_run(run, tmp_path / "replay.avi")
    with pytest.raises(ArgumentError, match="every: expected an integer >= 1, got 0"):
        animate_run(run, every=0)
    with pytest.raises(ArgumentError, match=r"expected a recorded sample \(0 to 11\), got 12"):
        replay_frame(run, 12)
    monkeypatch.setattr(animation.writers, "is_available", lambda name: False)
    with pytest.raises(FleetError, match="needs ffmpeg on the PATH"):
        animate_run(run, tmp_path / "replay.mp4")


def test_cli(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gif = tmp_path / "out" / "run.gif"
    assert main(["plot", str(run), "--animate", "--out", str(gif), "--every", "4"]) == 0
    assert _frames(gif) == 3
    png = tmp_path / "frame.png"
    assert main(["plot", str(run), "--frame", "5", "--out", str(png)]) == 0
    with Image.open(png) as image:
        assert image.format == "PNG"
    assert f"wrote {png}" in capsys.readouterr().out.replace("\n", "")

    assert main(["plot", str(tmp_path), "--animate"]) == 2
    assert "error: " in capsys.readouterr().out
    assert main(["plot", str(run), "--out", str(gif)]) == 2
    assert "--out: expected with --animate or --frame" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["plot", str(run), "--animate", "--frame", "3"])
