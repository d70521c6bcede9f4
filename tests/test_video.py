"""Episode videos: codecs by suffix, files that decode, the heightmap panel, --record errors."""

from __future__ import annotations

import json
import shutil
import subprocess

import cv2
import numpy as np
import pytest
from conftest import assert_one_line_error
from typer.testing import CliRunner

from gsctl.cli import app
from gsctl.core.actions import GRASP, RIGHT_SLIDE, Action
from gsctl.core.plots import (
    VIDEO_CODECS,
    VideoError,
    VideoRecorder,
    action_panel,
    beside,
    check_video_path,
    count_frames,
    video_codec,
)
from gsctl.core.presets import smoke
from gsctl.eval.recording import PANEL_SIDE

runner = CliRunner()


def _frames(count, size=(120, 161)):
    """Moving-square RGB frames; an odd width on purpose (the writer evens it)."""
    height, width = size
    frames = []
    for i in range(count):
        frame = np.zeros((height, width, 3), np.uint8)
        frame[20:60, 10 + 8 * i : 50 + 8 * i] = (255, 128, 0)
        frames.append(frame)
    return frames


def _ffprobe(path):
    """(codec name, width, height) of the first video stream, as ffprobe reads it."""
    done = subprocess.run(
        ["ffprobe", "-v", "error", "-select_streams", "v:0", "-show_entries",
         "stream=codec_name,width,height", "-of", "json", str(path)],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    stream = json.loads(done.stdout)["streams"][0]
    return stream["codec_name"], stream["width"], stream["height"]


@pytest.mark.parametrize("suffix", sorted(VIDEO_CODECS))
def test_each_suffix_writes_a_video_that_decodes(tmp_path, suffix):
    path = tmp_path / f"episode{suffix}"
    recorder = VideoRecorder(path)
    assert (recorder.fourcc, recorder.codec) in VIDEO_CODECS[suffix]
    for frame in _frames(6):
        recorder.add(frame)
    recorder.close()
    assert count_frames(path) == 6
    capture = cv2.VideoCapture(str(path))
    ok, first = capture.read()
    capture.release()
    assert ok and first.shape == (120, 160, 3)
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left beside it
    if shutil.which("ffprobe"):
        codec, width, height = _ffprobe(path)
        assert (width, height) == (160, 120)
        assert codec in {"h264", "vp9", "vp8", "mpeg4"}


def test_browser_codecs_are_chosen_where_opencv_has_them():
    # VP9 (or H.264 for .mp4) is what browsers play; MPEG-4 Part 2 only a last resort.
    assert video_codec(".webm")[1] in ("VP9", "VP8")
    assert video_codec(".mp4")[1] in ("H.264", "VP9")
    assert video_codec(".MP4") == video_codec(".mp4")


def test_an_unknown_suffix_or_a_missing_folder_is_refused(tmp_path):
    with pytest.raises(VideoError, match=r"--record: cannot write '\.gif'.*\.mp4 or \.webm"):
        check_video_path(tmp_path / "episode.gif")
    with pytest.raises(VideoError, match="--record: folder .*missing does not exist"):
        VideoRecorder(tmp_path / "missing" / "episode.mp4")
    assert not (tmp_path / "missing").exists()


def test_an_empty_recorder_writes_nothing(tmp_path):
    VideoRecorder(tmp_path / "empty.webm").close()
    assert not list(tmp_path.iterdir())


def test_the_panel_draws_both_heightmaps_and_the_action():
    ws = smoke().workspace
    n = ws.pixels
    color = np.full((n, n, 3), 90, np.uint8)
    height = np.zeros((n, n), np.float32)
    empty = action_panel(color, height, None, 4, ws, 100, 0.08)
    assert empty.shape == (200, 100, 3) and empty.dtype == np.uint8
    for action in (Action(GRASP, 1, 16, 16), Action(RIGHT_SLIDE, 0, 8, 8)):
        drawn = action_panel(color, height, action, 4, ws, 100, 0.08)
        changed = np.any(drawn != empty, axis=2)
        assert changed[:100].any() and changed[100:].any()  # on both heightmaps
    # The pixel (row 8, col 8) lies in the upper-left quarter of each heightmap.
    centre = (int((8 + 0.5) * 100 / n), int((8 + 0.5) * 100 / n))
    assert tuple(drawn[centre]) == (255, 0, 255)
    joined = beside(np.zeros((360, 480, 3), np.uint8), np.zeros((360, 180, 3), np.uint8))
    assert joined.shape == (360, 480 + 180, 3)


def test_record_into_a_missing_folder_is_one_line_and_writes_nothing(tmp_path):
    out = tmp_path / "out"
    target = tmp_path / "nowhere" / "episode.mp4"
    args = ["eval", "--policy", "random", "--preset", "smoke", "--density", "min",
            "--episodes", "1", "--record", str(target), "--out", str(out)]  # fmt: skip
    assert_one_line_error(runner.invoke(app, args), "--record", "nowhere", "does not exist")
    assert not out.exists() and not target.parent.exists()


def test_record_with_an_unknown_suffix_is_one_line(tmp_path):
    args = ["eval", "--policy", "random", "--preset", "smoke", "--record",
            str(tmp_path / "episode.avi"), "--out", str(tmp_path / "out")]  # fmt: skip
    assert_one_line_error(runner.invoke(app, args), "--record", ".avi", ".mp4", ".webm")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_eval_records_the_first_episode_with_the_heightmaps_beside_the_view(tmp_path):
    def record(episodes):
        video = tmp_path / f"episodes-{episodes}.webm"
        args = ["eval", "--policy", "random", "--preset", "smoke", "--density", "min",
                "--episodes", str(episodes), "--seed", "3", "--record", str(video),
                "--out", str(tmp_path / f"out-{episodes}")]  # fmt: skip
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        return video

    one, two = record(1), record(2)
    capture = cv2.VideoCapture(str(one))
    ok, frame = capture.read()
    capture.release()
    assert ok and frame.shape == (360, 480 + PANEL_SIDE, 3)
    # The video is of the first episode, however many follow it.
    assert count_frames(one) == count_frames(two) >= 2
