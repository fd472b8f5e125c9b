"""A replay of a run, drawn from its CSV files (so it works on any run folder, also the
partial one an interrupted run leaves): ``fleet plot RUN_DIR --animate``.

Each frame shows every vehicle as a triangle along its heading in its colour, V0 in
black, thin lines from leader to follower, a fading trail, the sample and the time.
Faulty vehicles (their own FDI reports a fault, most of the in-plane others hold them
out, or they are missing from the telemetry after they were present: then grey, at
their last known pose) are circled in red; vehicles out of the plane (escaping, or away
on a communication fault) get a violet square.

The axes hold the whole run's bounds. The artists are made once; per frame they are
updated and blitted over the background (axes, grid, legend), which is drawn once. A
GIF needs nothing but Pillow; an MP4 needs ``ffmpeg`` on the PATH.
"""

from __future__ import annotations

import csv
import os
import subprocess
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from matplotlib import animation, colormaps
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PathCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.path import Path as MplPath
from matplotlib.transforms import BboxBase, IdentityTransform
from matplotlib.typing import ColorType
from PIL import Image

from fleet_agents.errors import ArgumentError, FleetError, RecordError
from fleet_agents.wire.messages import OUT_OF_PLANE, FaultStatus
from orchestrator.record import parse_removed

__all__ = ["Replay", "animate_run", "load_replay", "replay_frame"]

_TELEMETRY_COLUMNS = ("sample", "vehicle", "x", "y", "theta", "leader")
_V0_COLUMNS = ("sample", "x", "y", "theta")
_OWN_FAULTS = frozenset({FaultStatus.ACTUATOR_FAULT, FaultStatus.SENSOR_FAULT})
_MAX_LEGEND = 20
_ESCAPED_COLOUR = "darkviolet"
_GONE_COLOUR = to_rgba("0.72")
_FIGSIZE = (9.0, 6.0)  # inches
_AXES = (0.07, 0.09, 0.71, 0.84)  # left, bottom, width, height (of the figure)


@dataclass(frozen=True)
class Replay:
    """A run as arrays: K samples (sorted), N vehicles (sorted by id).

    ``pose`` (K, N, 3): x, y (m), theta (rad); a vehicle missing after it was present
    keeps its last pose, NaN before its first row. ``present`` (K, N): it has a row.
    ``faulty`` (K, N): its own FDI reports an actuator or sensor fault, most of the
    in-plane others hold it out, or it is missing after it was present. ``escaped``
    (K, N): its fault state is one out of the plane (escaping, communication fault,
    rejoining).
    ``leader`` (K, N): its leader's id (0: V0), -1 without a row. ``v0`` (K, 3): V0's
    pose, NaN where not recorded. ``time_s`` (K,): NaN where not recorded.
    """

    samples: np.ndarray
    time_s: np.ndarray
    vehicles: tuple[int, ...]
    pose: np.ndarray
    present: np.ndarray
    faulty: np.ndarray
    escaped: np.ndarray
    leader: np.ndarray
    v0: np.ndarray


def _read(path: Path, columns: Sequence[str]) -> list[dict[str, str]]:
    if not path.is_file():
        raise FleetError(f"{path}: not found (is this a run folder?)")
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise FleetError(
                f"{path}: expected the columns {', '.join(columns)}; missing {', '.join(missing)}"
            )
        return list(reader)


def _number(path: Path, line: int, row: dict[str, str], column: str, default: float) -> float:
    value = row.get(column) or ""
    if value == "":
        return default
    try:
        return float(value)
    except ValueError:
        raise FleetError(
            f"{path}: line {line}, column {column}: expected a number, got {value!r}"
        ) from None


def _int(path: Path, line: int, row: dict[str, str], column: str) -> int:
    value = _number(path, line, row, column, float("nan"))
    if not np.isfinite(value):
        raise FleetError(f"{path}: line {line}, column {column}: expected an integer, got none")
    return int(value)


def _removed(path: Path, line: int, text: str) -> list[int]:
    """The ids of a ``removed`` cell (:func:`parse_removed`), the cell named if bad."""
    try:
        return list(parse_removed(text))
    except RecordError as exc:
        raise RecordError(f"{path}: line {line}, column {exc}") from None


def load_replay(run_dir: str | Path) -> Replay:
    """Read ``telemetry.csv`` (and ``telemetry_v0.csv`` if there is one) of ``run_dir``.

    Raises :class:`FleetError` if the folder holds no telemetry, or a malformed one.
    """
    folder = Path(run_dir)
    path = folder / "telemetry.csv"
    rows = _read(path, _TELEMETRY_COLUMNS)
    if not rows:
        raise FleetError(f"{path}: expected telemetry rows, got none (no sample was recorded)")
    keys = [
        (_int(path, i + 2, r, "sample"), _int(path, i + 2, r, "vehicle"))
        for i, r in enumerate(rows)
    ]
    samples = np.array(sorted({k for k, _ in keys}))
    vehicles = tuple(sorted({v for _, v in keys}))
    row_of = {int(k): i for i, k in enumerate(samples)}
    col_of = {v: i for i, v in enumerate(vehicles)}
    n_k, n_v = len(samples), len(vehicles)
    pose = np.full((n_k, n_v, 3), np.nan)
    present = np.zeros((n_k, n_v), dtype=bool)
    in_plane = np.zeros((n_k, n_v), dtype=bool)
    own_fault = np.zeros((n_k, n_v), dtype=bool)
    leader = np.full((n_k, n_v), -1, dtype=int)
    held_by = np.zeros((n_k, n_v), dtype=int)  # how many in-plane others hold it out
    time_s = np.full(n_k, np.nan)
    for line, (r, (sample, vehicle)) in enumerate(zip(rows, keys, strict=True), start=2):
        k, n = row_of[sample], col_of[vehicle]
        pose[k, n] = [_number(path, line, r, c, np.nan) for c in ("x", "y", "theta")]
        present[k, n] = True
        fault = int(_number(path, line, r, "fault", 0.0))
        in_plane[k, n] = fault not in OUT_OF_PLANE
        own_fault[k, n] = fault in _OWN_FAULTS
        leader[k, n] = _int(path, line, r, "leader")
        time_s[k] = _number(path, line, r, "time_s", np.nan)
        if in_plane[k, n]:
            for subject in _removed(path, line, r.get("removed") or ""):
                col = col_of.get(subject)
                if col is not None and col != n:
                    held_by[k, col] += 1
    if not np.isfinite(pose[..., :2]).any():
        raise FleetError(f"{path}: expected positions (x, y), got none")
    witnesses = in_plane.sum(axis=1, keepdims=True) - in_plane  # the in-plane others
    faulty = own_fault | ((witnesses > 0) & (held_by * 2 > witnesses))
    for k in range(1, n_k):  # missing after it was present: faulty, at its last pose
        lost = ~present[k] & np.isfinite(pose[k - 1, :, 0])
        pose[k, lost] = pose[k - 1, lost]
        faulty[k, lost] = True
    escaped = present & ~in_plane
    return Replay(
        samples, time_s, vehicles, pose, present, faulty, escaped, leader, _v0(folder, row_of)
    )


def _v0(folder: Path, row_of: dict[int, int]) -> np.ndarray:
    v0 = np.full((len(row_of), 3), np.nan)
    path = folder / "telemetry_v0.csv"
    if not path.is_file():
        return v0
    for line, r in enumerate(_read(path, _V0_COLUMNS), start=2):
        k = row_of.get(_int(path, line, r, "sample"))
        if k is not None:
            v0[k] = [_number(path, line, r, c, np.nan) for c in ("x", "y", "theta")]
    return v0


class _Canvas(Protocol):
    """What the blitting needs of an Agg canvas (whose methods have no annotations)."""

    def draw(self) -> None: ...
    def copy_from_bbox(self, bbox: BboxBase) -> object: ...
    def restore_region(self, region: object) -> None: ...
    def buffer_rgba(self) -> memoryview: ...
    def get_width_height(self) -> tuple[int, int]: ...


def _triangle(theta: float) -> MplPath:
    """A triangle of unit size pointing along ``theta`` (rad), for a marker in points."""
    c, s = np.cos(theta), np.sin(theta)
    pts = np.array([(1.0, 0.0), (-0.7, 0.6), (-0.7, -0.6), (1.0, 0.0)]) @ [[c, s], [-s, c]]
    return MplPath(pts, closed=True)


class _Scene:
    """The figure and its artists, made once; :meth:`draw` moves them to one sample and
    :meth:`frames` renders samples by blitting them over the static background."""

    def __init__(self, replay: Replay, trail: int, dpi: float, title: str) -> None:
        self.replay, self.trail = replay, trail
        n = len(replay.vehicles)
        cmap = colormaps["tab10" if n <= 10 else "tab20"]
        self.colours = np.array([to_rgba(cmap(i % cmap.N)) for i in range(n)] + [to_rgba("k")])
        # the trail's points: vehicles then V0, NaN where nothing was recorded
        xy = np.where(replay.present[..., None], replay.pose[..., :2], np.nan)
        self.track = np.concatenate([xy, replay.v0[:, None, :2]], axis=1)  # (K, N+1, 2)
        self.links = self._links()
        # the boats: vehicles then V0; paint: colour index (N+1: grey, lost), -1: hidden
        self.poses = np.concatenate([replay.pose, replay.v0[:, None, :]], axis=1)
        self.palette = np.vstack([self.colours, _GONE_COLOUR])
        seen = np.isfinite(replay.pose[..., 0])
        paint = np.where(replay.present, np.arange(n), np.where(seen, n + 1, -1))
        v0_paint = np.where(np.isfinite(replay.v0).all(axis=1), n, -1)
        self.paint = np.concatenate([paint, v0_paint[:, None]], axis=1)  # (K, N+1)

        self.fig = Figure(figsize=_FIGSIZE, dpi=dpi)
        self.canvas: _Canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes(_AXES)
        self._axes(title)
        self.trails = LineCollection([], linewidths=1.2, zorder=1)
        self.leads = LineCollection([], colors="0.45", linewidths=0.7, zorder=2)
        self.boats = PathCollection(
            [_triangle(0.0)],
            sizes=[49.0],
            transform=IdentityTransform(),
            offset_transform=self.ax.transData,
            zorder=3,
        )
        for collection in (self.trails, self.leads, self.boats):
            self.ax.add_collection(collection, autolim=False)
        self.faulty = self.ax.scatter(
            [], [], s=300, facecolors="none", edgecolors="red", linewidths=1.5, zorder=4
        )
        self.escaped = self.ax.scatter(
            [], [], s=520, marker="s", facecolors="none", edgecolors=_ESCAPED_COLOUR, zorder=4
        )
        self.clock = self.ax.text(
            0.02,
            0.97,
            "",
            transform=self.ax.transAxes,
            va="top",
            fontsize=9,
            family="monospace",
            bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "0.8"},
            zorder=5,
        )
        self._legend()

    def _links(self) -> np.ndarray:
        """(K, N): the column (N: V0) of each vehicle's leader, -1 where no line is drawn
        (no row, out of the plane, or a leader without a row or out of the plane)."""
        r = self.replay
        n = len(r.vehicles)
        col_of = {v: i for i, v in enumerate(r.vehicles)} | {0: n}
        links = np.full(r.leader.shape, -1, dtype=int)
        in_plane = r.present & ~r.escaped
        for k, i in zip(*np.nonzero(in_plane), strict=True):
            col = col_of.get(int(r.leader[k, i]), -1)
            if col == n or (col >= 0 and in_plane[k, col]):
                links[k, i] = col
        return links

    def _axes(self, title: str) -> None:
        """Fixed limits: the whole run's bounds (vehicles and V0), padded, widened to the
        axes' shape (one metre is as long along x as along y)."""
        pts = self.poses[..., :2].reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(axis=1)]
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        span = (hi - lo) * 1.1 + 2.0
        shape = (_FIGSIZE[0] * _AXES[2]) / (_FIGSIZE[1] * _AXES[3])  # width / height
        span = np.maximum(span, [span[1] * shape, span[0] / shape])
        centre = (lo + hi) / 2
        self.ax.set_xlim(centre[0] - span[0] / 2, centre[0] + span[0] / 2)
        self.ax.set_ylim(centre[1] - span[1] / 2, centre[1] + span[1] / 2)
        self.ax.set_aspect("equal", adjustable="box")
        self.ax.set_xlabel("x (m)")
        self.ax.set_ylabel("y (m)")
        self.ax.set_title(f"Replay of {title}")
        self.ax.grid(True, alpha=0.25)

    def _legend(self) -> None:
        def boat(colour: ColorType, label: str) -> Line2D:
            return Line2D([], [], ls="", marker=(3, 0, -90), ms=8, color=colour, label=label)

        handles = [boat("k", "V0 (virtual leader)")]
        vehicles = self.replay.vehicles
        if len(vehicles) <= _MAX_LEGEND:
            handles += [boat(tuple(self.colours[i]), f"V{v}") for i, v in enumerate(vehicles)]
        else:
            handles.append(boat("0.4", f"{len(vehicles)} vehicles\n(colours cycle)"))
        handles += [
            Line2D([], [], color="0.45", lw=0.7, label="leader → follower"),
            Line2D([], [], ls="", marker="o", ms=13, mfc="none", mec="red", label="faulty"),
            boat(_GONE_COLOUR, "lost: last known pose"),
            Line2D(
                [],
                [],
                ls="",
                marker="s",
                ms=12,
                mfc="none",
                mec=_ESCAPED_COLOUR,
                label="out of the plane",
            ),
        ]
        self.ax.legend(
            handles=handles,
            loc="upper left",
            bbox_to_anchor=(1.02, 1.0),
            fontsize=8,
            frameon=False,
        )

    def draw(self, k: int) -> list[Artist]:
        """Move every moving artist to sample index ``k``; returns them."""
        r = self.replay
        paint = self.paint[k]
        shown = paint >= 0
        self.boats.set_paths([_triangle(float(th)) for th in self.poses[k, shown, 2]])
        self.boats.set_offsets(self.poses[k, shown, :2])
        self.boats.set_facecolor(self.palette[paint[shown]])
        self.boats.set_edgecolor(self.palette[paint[shown]])

        ends = self.track[k]  # (N+1, 2)
        followers = np.nonzero(self.links[k] >= 0)[0]
        leads = np.stack([ends[self.links[k, followers]], ends[followers]], axis=1)
        self.leads.set_segments(list(leads[np.isfinite(leads).all(axis=(1, 2))]))

        start = max(0, k - self.trail)
        pts = self.track[start : k + 1]  # (L, N+1, 2)
        segments = np.stack([pts[:-1], pts[1:]], axis=2).reshape(-1, 2, 2)
        age = np.repeat(k - 1 - np.arange(start, k), len(ends))  # samples, 0: the newest
        rgba = np.tile(self.colours, (k - start, 1))
        rgba[:, 3] = 0.9 * (1.0 - age / max(self.trail, 1))
        ok = np.isfinite(segments).all(axis=(1, 2))
        self.trails.set_segments(list(segments[ok]))
        self.trails.set_colors(rgba[ok])

        self.faulty.set_offsets(r.pose[k, r.faulty[k], :2].reshape(-1, 2))
        self.escaped.set_offsets(r.pose[k, r.escaped[k], :2].reshape(-1, 2))
        t = r.time_s[k]
        when = f"   t = {t:7.1f} s" if np.isfinite(t) else ""
        self.clock.set_text(f"sample {r.samples[k]:>4} / {r.samples[-1]}{when}")
        return [self.trails, self.leads, self.boats, self.faulty, self.escaped, self.clock]

    def frames(self, indices: Iterable[int]) -> Iterator[np.ndarray]:
        """Render each sample index: the background (axes, grid, legend) is drawn once,
        then per frame only the moving artists over it. Yields (H, W, 4) uint8 RGBA."""
        moving = self.draw(0)
        for artist in moving:
            artist.set_animated(True)  # left out of the background
        self.canvas.draw()
        background = self.canvas.copy_from_bbox(self.fig.bbox)
        for k in indices:
            self.canvas.restore_region(background)
            for artist in self.draw(k):
                self.ax.draw_artist(artist)
            yield np.array(self.canvas.buffer_rgba())


def _write_gif(frames: Iterable[np.ndarray], target: Path, fps: int) -> None:
    images = [
        Image.fromarray(f).convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE)
        for f in frames
    ]
    images[0].save(
        target,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=round(1000 / fps),
        loop=0,
    )


def _write_mp4(
    frames: Iterable[np.ndarray], target: Path, fps: int, size: tuple[int, int], name: Path
) -> None:
    """Pipe raw RGBA frames to ffmpeg (H.264, yuv420p: plays everywhere); ``name``: the
    file the user asked for, for the error message."""
    command = [
        animation.FFMpegWriter.bin_path(),
        "-y",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgba",
        "-s",
        f"{size[0]}x{size[1]}",
        "-r",
        str(fps),
        "-i",
        "-",
        "-an",
        "-vf",
        "pad=ceil(iw/2)*2:ceil(ih/2)*2",  # H.264 in yuv420p needs even sides
        "-vcodec",
        "libx264",
        "-pix_fmt",
        "yuv420p",
        "-f",
        "mp4",
        str(target),
    ]
    with subprocess.Popen(command, stdin=subprocess.PIPE, stderr=subprocess.PIPE) as proc:
        assert proc.stdin is not None
        assert proc.stderr is not None
        try:
            for frame in frames:
                proc.stdin.write(frame.tobytes())
            proc.stdin.close()
        except BrokenPipeError:
            pass  # ffmpeg stopped: its message follows
        message = proc.stderr.read().decode(errors="replace").strip().splitlines()
        code = proc.wait()
    if code != 0:
        first = message[0] if message else "no message"
        raise FleetError(f"{name}: ffmpeg failed (exit code {code}): {first}")


def _check(name: str, value: float, low: float) -> None:
    if not value >= low:
        raise ArgumentError(f"{name}: expected a number >= {low:g}, got {value!r}")


def animate_run(
    run_dir: str | Path,
    out: str | Path | None = None,
    *,
    fps: int = 10,
    every: int = 1,
    trail: int = 20,
    dpi: float = 100.0,
) -> Path:
    """Write the replay of ``run_dir`` (default ``replay.gif`` in it); returns its path.

    One frame per ``every`` samples (the first sample, then every ``every``-th), ``fps``
    frames per second; ``trail``: samples of fading track behind each vehicle; ``dpi``:
    pixels per inch of the 9 x 6 inch frame. ``.gif`` (Pillow) or ``.mp4`` (needs
    ffmpeg). The file is written under a temporary name and renamed. A GIF holds every
    frame in memory until written (about ``0.54 * (dpi/100)**2`` MB a frame): give a long
    run a larger ``every``.
    """
    for name, value, low in (("fps", fps, 1), ("every", every, 1), ("trail", trail, 0)):
        if not isinstance(value, int) or value < low:
            raise ArgumentError(f"{name}: expected an integer >= {low}, got {value!r}")
    _check("dpi", dpi, 10)
    folder = Path(run_dir)
    target = Path(out) if out is not None else folder / "replay.gif"
    suffix = target.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ArgumentError(f"out: expected a .gif or .mp4 file, got {str(target)!r}")
    if suffix == ".mp4" and not animation.writers.is_available("ffmpeg"):
        raise FleetError(
            f"{target}: an .mp4 needs ffmpeg on the PATH, found none (write a .gif instead)"
        )
    scene = _Scene(load_replay(folder), trail, dpi, folder.resolve().name)
    frames = scene.frames(range(0, len(scene.replay.samples), every))
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp")
    try:
        if suffix == ".gif":
            _write_gif(frames, tmp, fps)
        else:
            width, height = scene.canvas.get_width_height()
            _write_mp4(frames, tmp, fps, (width, height), target)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    return target


def replay_frame(
    run_dir: str | Path,
    sample: int,
    out: str | Path | None = None,
    *,
    trail: int = 20,
    dpi: float = 120.0,
) -> Path:
    """Write the replay's frame at ``sample`` as a PNG (default ``replay-<sample>.png``
    in ``run_dir``); returns its path."""
    _check("trail", trail, 0)
    _check("dpi", dpi, 10)
    folder = Path(run_dir)
    replay = load_replay(folder)
    where = np.nonzero(replay.samples == sample)[0]
    if len(where) == 0:
        raise ArgumentError(
            f"sample: expected a recorded sample ({replay.samples[0]} to "
            f"{replay.samples[-1]}), got {sample}"
        )
    target = Path(out) if out is not None else folder / f"replay-{sample}.png"
    scene = _Scene(replay, trail, dpi, folder.resolve().name)
    scene.draw(int(where[0]))
    target.parent.mkdir(parents=True, exist_ok=True)
    scene.fig.savefig(target)
    return target
