"""Pictures and videos with OpenCV: Q-map grids, episode videos, line plots (numpy + cv2 only).

Videos: the codec follows the file's suffix (VIDEO_CODECS). The pip wheels of OpenCV carry
no H.264 encoder (it is patent-encumbered), so an .mp4 is H.264 only where OpenCV was built
with one, and VP9 otherwise, which browsers and desktop players (VLC, mpv, ffmpeg) decode;
a .webm is VP9 as well, the format every browser plays.
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gsctl.core.actions import GRASP, Action, action_direction, slide_direction
from gsctl.core.config import ACTION_NAMES, GRIPPER_MAX_OPENING_M, WorkspaceConfig, rotation_yaw_deg
from gsctl.core.errors import GsctlError
from gsctl.core.results import atomic_write_with, read_csv
from gsctl.core.streams import STDERR_FD, quiet_descriptor

FONT = cv2.FONT_HERSHEY_SIMPLEX
TILE_PX = 160
"""Side of one Q-map tile in the heatmap grid, pixels."""
VIDEO_FPS = 2.0
"""Frames per second of episode videos. A frame is taken every `sim.video_frame_steps`
physics steps (0.1 s simulated), so a video plays at a fifth of the cell's speed, time
enough to read its captions."""
VIDEO_CODECS: dict[str, tuple[tuple[str, str], ...]] = {
    ".mp4": (("avc1", "H.264"), ("vp09", "VP9"), ("mp4v", "MPEG-4 Part 2")),
    ".webm": (("VP90", "VP9"), ("VP80", "VP8")),
}
"""Video file suffix -> OpenCV fourcc codes to try in order, with their names; the first
that this OpenCV can write is used. MPEG-4 Part 2 is the last resort of .mp4: desktop
players decode it, browsers do not."""
HEIGHT_SCALE_M = 0.15
"""Height drawn at the top of the colour scale of the height heightmap in videos, metres."""
PLOT_SIZE = (900, 500)
"""Width and height of line plots, pixels."""
PLOT_COLORS = tuple(
    tuple(bytes.fromhex(code))
    for code in "1f77b4 ff7f0e 2ca02c d62728 9467bd 8c564b e377c2 7f7f7f".split()
)
"""RGB line colours of plots, one per series (the first eight of matplotlib's tab10)."""


def write_png(path: Path, image_rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 RGB image as PNG, atomically."""
    bgr = cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR)

    def _write(tmp: Path) -> None:
        if not cv2.imwrite(str(tmp), bgr):
            raise OSError(f"{path}: could not write the image")

    atomic_write_with(Path(path), _write)


def heatmap(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) values -> (H, W, 3) uint8 RGB with OpenCV's JET map over [lo, hi]."""
    scaled = np.clip((values - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_JET)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def q_grid(q: np.ndarray, color: np.ndarray, chosen: tuple[int, int, int, int]) -> np.ndarray:
    """A 3 x R grid of Q maps blended over the colour heightmap, the chosen pixel circled.

    Args:
        q: (3, R, H, W) float32 Q maps.
        color: (H, W, 3) uint8 colour heightmap.
        chosen: (kind, rotation, row, col) of the executed action.

    Returns:
        (3 * (TILE_PX + label), R * TILE_PX, 3) uint8 RGB image, one shared colour scale.
    """
    kinds, rotations = q.shape[:2]
    lo, hi = float(q.min()), float(q.max())
    label_px = 18
    canvas = np.full((kinds * (TILE_PX + label_px), rotations * TILE_PX, 3), 255, np.uint8)
    base = cv2.resize(color, (TILE_PX, TILE_PX), interpolation=cv2.INTER_NEAREST)
    scale = TILE_PX / q.shape[-1]
    for k in range(kinds):
        for r in range(rotations):
            tile = cv2.resize(heatmap(q[k, r], lo, hi), (TILE_PX, TILE_PX))
            tile = cv2.addWeighted(tile, 0.6, base, 0.4, 0.0)
            if (k, r) == tuple(chosen[:2]):
                centre = (int((chosen[3] + 0.5) * scale), int((chosen[2] + 0.5) * scale))
                cv2.circle(tile, centre, 6, (255, 255, 255), 2)
                cv2.rectangle(tile, (0, 0), (TILE_PX - 1, TILE_PX - 1), (255, 0, 0), 3)
            y0 = k * (TILE_PX + label_px)
            canvas[y0 + label_px : y0 + label_px + TILE_PX, r * TILE_PX : (r + 1) * TILE_PX] = tile
            text = f"{ACTION_NAMES[k]} {rotation_yaw_deg(r, rotations):.1f}deg"
            cv2.putText(canvas, text, (r * TILE_PX + 2, y0 + 13), FONT, 0.38, (0, 0, 0), 1)
    return canvas


def caption(image: np.ndarray, lines: Sequence[str]) -> np.ndarray:
    """A copy of an RGB image with text lines drawn on a dark band at the top."""
    out = image.copy()
    band = 16 * len(lines) + 6
    out[:band] = (out[:band] * 0.35).astype(np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(out, line, (6, 16 + 16 * i), FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


class VideoError(GsctlError):
    """A video that cannot be written: its suffix, its folder, or no codec for it here."""


def _open_writer(path: Path, fourcc: str, fps: float, size: tuple[int, int]) -> cv2.VideoWriter:
    # OpenCV's FFmpeg backend prints a line for every codec tag it remaps or encoder it
    # cannot open, even when another one then works.
    with quiet_descriptor(STDERR_FD):
        return cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, size)


@cache
def video_codec(suffix: str) -> tuple[str, str]:
    """The (fourcc, name) this OpenCV writes for a video file suffix (VIDEO_CODECS).

    Each candidate is tried once per process by writing a few frames into a temporary
    folder and reading them back.

    Raises:
        VideoError: an unknown suffix, or none of its codecs can be written here.
    """
    suffix = suffix.lower()
    if suffix not in VIDEO_CODECS:
        raise VideoError(
            f"--record: cannot write {suffix or 'suffix-less'!r} video files; "
            f"expected a name ending in {' or '.join(VIDEO_CODECS)}"
        )
    frame = np.zeros((64, 64, 3), np.uint8)
    with tempfile.TemporaryDirectory() as folder:
        for fourcc, name in VIDEO_CODECS[suffix]:
            probe = Path(folder) / f"probe-{fourcc}{suffix}"
            writer = _open_writer(probe, fourcc, VIDEO_FPS, (64, 64))
            if not writer.isOpened():
                continue
            for _ in range(3):
                writer.write(frame)
            writer.release()
            if count_frames(probe) == 3:
                return fourcc, name
    tried = ", ".join(name for _, name in VIDEO_CODECS[suffix])
    others = [s for s in VIDEO_CODECS if s != suffix]
    raise VideoError(
        f"--record: OpenCV here cannot write {suffix} video (tried {tried}); "
        f"try a {' or '.join(others)} file"
    )


def count_frames(path: Path) -> int:
    """The frames OpenCV decodes from a video file (0 when it cannot open it)."""
    capture = cv2.VideoCapture(str(path))
    frames = 0
    try:
        while capture.read()[0]:
            frames += 1
    finally:
        capture.release()
    return frames


def check_video_path(path: Path) -> tuple[str, str]:
    """The (fourcc, name) a video at `path` will be written with, checked before any work.

    Raises:
        VideoError: the folder does not exist, or the suffix cannot be written
            (`video_codec`); the message names --record.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise VideoError(f"--record: folder {path.parent} does not exist (for {path})")
    return video_codec(path.suffix)


def action_panel(
    color: np.ndarray,
    height: np.ndarray,
    action: Action | None,
    rotations: int,
    ws: WorkspaceConfig,
    side: int,
    slide_length_m: float,
) -> np.ndarray:
    """The two heightmaps of an observation, stacked, with an action drawn on both.

    A grasp is drawn as its jaw axis through the pixel (the fingers close along it), a
    slide as an arrow of its push, its length the slide's; row grows downwards and column
    rightwards, as in the heightmap arrays.

    Args:
        color: (H, W, 3) uint8 colour heightmap.
        height: (H, W) float32 height heightmap, metres above the belt.
        action: the action to draw (None: none).
        rotations: R of the action's rotation index.
        ws: the workspace of the heightmaps (pixel size).
        side: side of each drawn heightmap, pixels.
        slide_length_m: the length of a slide, metres.

    Returns:
        (2 * side, side, 3) uint8 RGB: colour on top, height (JET, 0 to HEIGHT_SCALE_M)
        below.
    """
    tiles = [
        cv2.resize(np.ascontiguousarray(color), (side, side), interpolation=cv2.INTER_NEAREST),
        cv2.resize(
            heatmap(height, 0.0, HEIGHT_SCALE_M), (side, side), interpolation=cv2.INTER_NEAREST
        ),
    ]
    scale = side / color.shape[1]
    labels = ("colour heightmap", f"height 0-{HEIGHT_SCALE_M * 100:.0f} cm")
    for tile, label in zip(tiles, labels, strict=True):
        cv2.putText(tile, label, (4, side - 6), FONT, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        if action is None:
            continue
        centre = np.array([(action.col + 0.5) * scale, (action.row + 0.5) * scale])
        if action.kind == GRASP:
            # Half the full opening either side: where the open fingers come down.
            dx, dy = action_direction(action, rotations)
            reach = GRIPPER_MAX_OPENING_M / 2.0 / ws.pixel_size * scale
            ends = [centre - reach * np.array([dx, dy]), centre + reach * np.array([dx, dy])]
            a, b = (tuple(int(round(v)) for v in end) for end in ends)
            cv2.line(tile, a, b, (255, 255, 255), 2, cv2.LINE_AA)
        else:
            dx, dy = slide_direction(action, rotations)
            reach = slide_length_m / ws.pixel_size * scale
            end = centre + reach * np.array([dx, dy])
            a, b = tuple(int(round(v)) for v in centre), tuple(int(round(v)) for v in end)
            cv2.arrowedLine(tile, a, b, (255, 255, 255), 2, cv2.LINE_AA, tipLength=0.25)
        cv2.circle(tile, tuple(int(round(v)) for v in centre), 4, (255, 0, 255), -1)
        text = f"{ACTION_NAMES[action.kind]} {rotation_yaw_deg(action.rotation, rotations):.0f}deg"
        cv2.putText(tile, text, (4, 14), FONT, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate(tiles, axis=0)


def beside(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Two RGB images side by side, the right one scaled to the left one's height."""
    height = left.shape[0]
    width = int(round(right.shape[1] * height / right.shape[0]))
    right = cv2.resize(right, (width, height), interpolation=cv2.INTER_AREA)
    return np.concatenate([left, right], axis=1)


class VideoRecorder:
    """Collects RGB frames and writes them as a video on `close`, atomically.

    The codec follows the suffix (VIDEO_CODECS; H.264 or VP9 for .mp4, VP9 for .webm)
    and is checked when the recorder is made, so a video that cannot be written stops a
    command before it starts.

    Raises:
        VideoError: the folder does not exist or the suffix cannot be written here.
    """

    def __init__(self, path: Path, fps: float = VIDEO_FPS) -> None:
        self.path = Path(path)
        self.fps = fps
        self.fourcc, self.codec = check_video_path(self.path)
        self.frames: list[np.ndarray] = []

    def add(self, frame_rgb: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 RGB frame; all frames must share one size."""
        self.frames.append(np.ascontiguousarray(frame_rgb))

    def close(self) -> None:
        """Encode the frames; an empty recorder writes nothing."""
        if not self.frames:
            return
        height, width = self.frames[0].shape[:2]
        # H.264 and VP9 store colour at half resolution: an odd side loses its last pixel.
        height, width = height - height % 2, width - width % 2

        def _write(tmp: Path) -> None:
            writer = _open_writer(tmp, self.fourcc, self.fps, (width, height))
            if not writer.isOpened():
                raise VideoError(f"{self.path}: OpenCV cannot write {self.codec} video here")
            for frame in self.frames:
                writer.write(cv2.cvtColor(frame[:height, :width], cv2.COLOR_RGB2BGR))
            writer.release()

        atomic_write_with(self.path, _write)


def line_plot(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    title: str,
    xlabel: str,
    ylabel: str,
    ylim: tuple[float, float] = (0.0, 1.0),
) -> np.ndarray:
    """A simple line plot of named (x, y) series; returns (H, W, 3) uint8 RGB."""
    width, height = PLOT_SIZE
    left, right, top, bottom = 70, 190, 40, 50
    # The legend gets the room its longest name needs; the plot keeps its size.
    names = [cv2.getTextSize(name, FONT, 0.45, 1)[0][0] for name in series]
    extra = max(0, max(names, default=0) + 50 - right)
    width, right = width + extra, right + extra
    img = np.full((height, width, 3), 255, np.uint8)
    xs_all = [x for xs, _ in series.values() for x in xs]
    x0, x1 = (min(xs_all), max(xs_all)) if xs_all else (0.0, 1.0)
    x1 = x1 if x1 > x0 else x0 + 1.0
    y0, y1 = ylim

    def to_px(x: float, y: float) -> tuple[int, int]:
        px = left + (x - x0) / (x1 - x0) * (width - left - right)
        py = height - bottom - (y - y0) / (y1 - y0) * (height - top - bottom)
        return int(round(px)), int(round(py))

    for frac in np.linspace(0, 1, 6):
        yv = y0 + frac * (y1 - y0)
        p0, p1 = to_px(x0, yv), to_px(x1, yv)
        cv2.line(img, p0, p1, (225, 225, 225), 1)
        cv2.putText(img, f"{yv:.2f}", (8, p0[1] + 4), FONT, 0.4, (60, 60, 60), 1)
    for frac in np.linspace(0, 1, 6):
        xv = x0 + frac * (x1 - x0)
        px, py = to_px(xv, y0)
        cv2.putText(img, f"{xv:.0f}", (px - 10, py + 18), FONT, 0.4, (60, 60, 60), 1)
    cv2.rectangle(img, to_px(x0, y1), to_px(x1, y0), (0, 0, 0), 1)
    for i, (name, (xs, ys)) in enumerate(series.items()):
        rgb = PLOT_COLORS[i % len(PLOT_COLORS)]
        points = [to_px(float(x), float(y)) for x, y in zip(xs, ys, strict=True) if y == y]
        if len(points) > 1:
            cv2.polylines(img, [np.array(points, np.int32)], False, rgb, 2, cv2.LINE_AA)
        ly = top + 20 * i + 10
        cv2.line(img, (width - right + 10, ly), (width - right + 35, ly), rgb, 3)
        cv2.putText(img, name, (width - right + 40, ly + 4), FONT, 0.45, (0, 0, 0), 1)
    # The title sits above the y label's line: a long y label would run under it.
    cv2.putText(img, title, (left, top - 22), FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (width // 2 - 40, height - 10), FONT, 0.45, (0, 0, 0), 1)
    cv2.putText(img, ylabel, (8, top - 7), FONT, 0.45, (0, 0, 0), 1)
    return img


def moving_average(values: Sequence[float], window: int) -> list[float]:
    """Trailing moving average ignoring NaNs (NaN where the window has no value)."""
    out = []
    arr = np.asarray(values, dtype=np.float64)
    for i in range(len(arr)):
        chunk = arr[max(0, i - window + 1) : i + 1]
        chunk = chunk[~np.isnan(chunk)]
        out.append(float(chunk.mean()) if chunk.size else float("nan"))
    return out


CURVE_AXES: tuple[str, ...] = ("episode", "iteration")
"""What a training curve can be drawn against: the episode, or the learner's update count
by the time it was logged (the running maximum of episodes.csv's `iterations`)."""


def training_curves(
    episodes: Sequence[Mapping[str, Any]], window: int, x: str = "episode", label: str = ""
) -> dict[str, tuple[list[float], list[float]]]:
    """Moving-average success rate and grasp success from episodes.csv rows, against the
    episode or the iteration (`x`, one of CURVE_AXES); `label` prefixes the names."""

    def num(value: Any) -> float:
        return float(value) if value not in ("", None) else float("nan")

    column = "episode" if x == "episode" else "iterations"
    xs = [float(r[column]) for r in episodes]
    if x == "iteration":
        # With actors an episode logged after another can end at a lower count; the curve
        # goes by the updates made by the time each episode was logged.
        xs = np.maximum.accumulate(xs).tolist() if xs else xs
    prefix = f"{label} " if label else ""
    success = moving_average([num(r["success_rate"]) for r in episodes], window)
    grasp = moving_average([num(r["grasp_success"]) for r in episodes], window)
    return {f"{prefix}success rate": (xs, success), f"{prefix}grasp success": (xs, grasp)}


def _episode_log(run: Path) -> list[dict[str, str]]:
    """The episodes.csv rows of a run folder (or of an episodes.csv file)."""
    path = Path(run) / "episodes.csv" if Path(run).is_dir() else Path(run)
    if not path.is_file():
        raise GsctlError(f"{path}: no episodes.csv here")
    part = read_csv(path)
    if not part or "success_rate" not in part[0] or "episode" not in part[0]:
        raise GsctlError(f"{path}: no episode rows with a success_rate column")
    return part


def _run_label(run: Path) -> str:
    """A run's name in a legend: its folder's name."""
    path = Path(run).resolve()
    return path.name if path.is_dir() else path.parent.name


def join_episode_logs(runs: Sequence[Path]) -> list[dict[str, str]]:
    """The episodes.csv rows of several runs, joined in episode order.

    Args:
        runs: run folders or episodes.csv files; each must start after the one before it
            (a run warm-started from another continues its episode numbers).

    Raises:
        GsctlError: a missing log, one without episode rows, or runs out of order.
    """
    rows: list[dict[str, str]] = []
    for run in runs:
        part = _episode_log(run)
        path = Path(run)
        if rows and int(part[0]["episode"]) <= int(rows[-1]["episode"]):
            raise GsctlError(
                f"{path}: starts at episode {part[0]['episode']}, not after episode "
                f"{rows[-1]['episode']} of the run before it"
            )
        rows += part
    return rows


def write_training_curve(
    runs: Sequence[Path], out: Path, window: int, overlay: bool = False, x: str = "episode"
) -> None:
    """A PNG of moving-average success rate and grasp success against the episode or the
    iteration (`x`): of the joined logs of `runs` (see `join_episode_logs`), or with
    `overlay`, of each run on its own, on one figure, named by its folder.

    Raises:
        GsctlError: a missing or empty log, runs out of order (joined), an unknown `x`.
    """
    if x not in CURVE_AXES:
        raise GsctlError(f"--x: expected one of {', '.join(CURVE_AXES)}, got {x!r}")
    if x == "iteration":
        for run in runs:
            if "iterations" not in _episode_log(run)[0]:
                raise GsctlError(f"{run}: its episodes.csv has no iterations column for --x")
    if overlay:
        series: dict[str, tuple[list[float], list[float]]] = {}
        for run in runs:
            series.update(training_curves(_episode_log(run), window, x, _run_label(run)))
        title = f"training, {len(runs)} runs (moving average over {window})"
    else:
        rows = join_episode_logs(runs)
        first, last = rows[0]["episode"], rows[-1]["episode"]
        series = training_curves(rows, window, x)
        title = f"training (episodes {first}-{last}, moving average over {window})"
    write_png(out, line_plot(series, title, x, "rate"))
