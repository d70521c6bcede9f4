"""Pictures and videos with OpenCV: Q-map grids, episode videos, line plots (numpy + cv2 only)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gsctl.config import ACTION_NAMES, rotation_yaw_deg
from gsctl.errors import GsctlError
from gsctl.results import atomic_write_with, read_csv

FONT = cv2.FONT_HERSHEY_SIMPLEX
TILE_PX = 160
"""Side of one Q-map tile in the heatmap grid, pixels."""
VIDEO_FPS = 2.0
"""Frames per second of episode videos (one frame per action)."""
PLOT_SIZE = (900, 500)
"""Width and height of line plots, pixels."""
PLOT_COLORS = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
)
"""RGB line colours of plots, one per series."""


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


class VideoRecorder:
    """Collects RGB frames and writes them as an MP4 (mp4v) on `close`, atomically."""

    def __init__(self, path: Path, fps: float = VIDEO_FPS) -> None:
        self.path = Path(path)
        self.fps = fps
        self.frames: list[np.ndarray] = []

    def add(self, frame_rgb: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 RGB frame; all frames must share one size."""
        self.frames.append(np.ascontiguousarray(frame_rgb))

    def close(self) -> None:
        """Encode the frames; an empty recorder writes nothing."""
        if not self.frames:
            return
        height, width = self.frames[0].shape[:2]

        def _write(tmp: Path) -> None:
            fourcc = cv2.VideoWriter_fourcc(*"mp4v")
            writer = cv2.VideoWriter(str(tmp), fourcc, self.fps, (width, height))
            if not writer.isOpened():
                raise OSError(f"{self.path}: OpenCV cannot write MP4 video here")
            for frame in self.frames:
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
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
    cv2.putText(img, title, (left, 25), FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (width // 2 - 40, height - 10), FONT, 0.45, (0, 0, 0), 1)
    cv2.putText(img, ylabel, (8, 25), FONT, 0.45, (0, 0, 0), 1)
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


def training_curves(
    episodes: Sequence[Mapping[str, Any]], window: int
) -> dict[str, tuple[list[float], list[float]]]:
    """Moving-average success rate and grasp success versus episode from episodes.csv rows."""

    def num(value: Any) -> float:
        return float(value) if value not in ("", None) else float("nan")

    xs = [float(r["episode"]) for r in episodes]
    return {
        "success rate": (xs, moving_average([num(r["success_rate"]) for r in episodes], window)),
        "grasp success": (xs, moving_average([num(r["grasp_success"]) for r in episodes], window)),
    }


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
        path = Path(run) / "episodes.csv" if Path(run).is_dir() else Path(run)
        if not path.is_file():
            raise GsctlError(f"{path}: no episodes.csv here")
        part = read_csv(path)
        if not part or "success_rate" not in part[0] or "episode" not in part[0]:
            raise GsctlError(f"{path}: no episode rows with a success_rate column")
        if rows and int(part[0]["episode"]) <= int(rows[-1]["episode"]):
            raise GsctlError(
                f"{path}: starts at episode {part[0]['episode']}, not after episode "
                f"{rows[-1]['episode']} of the run before it"
            )
        rows += part
    return rows


def write_training_curve(runs: Sequence[Path], out: Path, window: int) -> None:
    """A PNG of moving-average success rate and grasp success against episode of the
    joined logs of `runs` (see `join_episode_logs`)."""
    rows = join_episode_logs(runs)
    first, last = rows[0]["episode"], rows[-1]["episode"]
    image = line_plot(
        training_curves(rows, window),
        f"training (episodes {first}-{last}, moving average over {window})",
        "episode",
        "rate",
    )
    write_png(out, image)
