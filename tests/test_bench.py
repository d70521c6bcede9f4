"""`gsctl bench`: the JSON contract, the memory helpers and the benchmark's action choice."""

from __future__ import annotations

import json
import math
import mmap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from rich.console import Console

from gsctl.agents.heuristic import FINGERTIP_RADIUS_M, OCCUPIED_M
from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, slide_direction
from gsctl.core.presets import smoke
from gsctl.tools.bench import (
    SERIES,
    SETTINGS,
    bench_table,
    grasp_action,
    run_bench,
    slide_action,
    write_json,
)
from gsctl.tools.bench_memory import PeakMemory, current_rss, run_memory_step
from gsctl.tools.bench_throughput import THROUGHPUT_KEYS
from gsctl.tools.bench_timing import BenchError

MIB = 1024 * 1024
BLOCK_MIB = 64
CONTRACT_KEYS = ("decision_ms", "train_step_ms", "sim_action_s")
STRINGS = ("preset", "device", "machine", "backbone")


def table_text(results: dict) -> str:
    console = Console(width=160, record=True)
    console.print(bench_table(results))
    return console.export_text()


def check_results(results: dict) -> None:
    """Every key of the contract and of SERIES / SETTINGS is present and a positive number
    (those of the throughput part, which trains for minutes, only when it ran:
    tests/test_actors.py checks them)."""
    for key in STRINGS:
        assert isinstance(results[key], str) and results[key]
    for key in CONTRACT_KEYS:
        assert key in results
    assert any(key.endswith("_ratio") for key in results)
    for name, _ in SERIES:
        if name in THROUGHPUT_KEYS and name not in results:
            continue
        for key in (name, f"{name}_min", f"{name}_max"):
            assert key in results, key
        assert results[f"{name}_min"] <= results[name] <= results[f"{name}_max"]
    for key in SETTINGS:
        assert key in results or key in THROUGHPUT_KEYS, key
    assert isinstance(results["settings"], list)
    for key, value in results.items():
        if key in STRINGS or key == "settings":
            continue
        assert isinstance(value, (int, float)) and not isinstance(value, bool), key
        assert math.isfinite(value) and value > 0, (key, value)


@pytest.mark.slow
def test_run_bench_smoke_writes_every_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The figures are not checked; one thread keeps a shared machine from thrashing.
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    threads = torch.get_num_threads()
    path = tmp_path / "out.json"
    lines: list[str] = []
    results = run_bench(smoke(), "cpu", repeat=2, json_path=path, log=lines.append)
    assert torch.get_num_threads() == threads
    assert results["torch_threads"] == 1
    written = json.loads(path.read_text())
    assert written == results
    check_results(written)
    assert written["preset"] == "smoke" and written["device"] == "cpu"
    assert written["repeat"] == 2 and written["memory_input_px"] == 64
    assert lines and any("decision" in line for line in lines)
    text = table_text(written)
    for name, _ in SERIES:
        assert (name in text) == (name in written), name
    assert not any(key in written for key in THROUGHPUT_KEYS)  # only with --only throughput


def test_json_and_table_of_synthetic_results(tmp_path: Path) -> None:
    results = {
        "preset": "smoke",
        "device": "cpu",
        "machine": "test machine",
        "backbone": "res_lite",
        "settings": ["sim.solver_iterations=20"],
    }
    for i, (name, _) in enumerate(SERIES, start=1):
        results.update({name: float(i), f"{name}_min": i * 0.5, f"{name}_max": i * 2.0})
    results.update({key: 7 for key in SETTINGS})
    check_results(results)
    path = tmp_path / "nested" / "bench.json"
    write_json(path, results)
    assert json.loads(path.read_text()) == results
    assert not list(path.parent.glob(".*.tmp"))  # the temporary file was renamed away
    text = table_text(results)
    for column in ("name", "median", "min", "max", "unit"):
        assert column in text
    assert "--set sim.solver_iterations=20" in text  # the settings measured, beside the figures
    row = next(line for line in text.splitlines() if "decision_ms" in line)
    assert "1" in row and "0.5" in row and "2" in row and "ms" in row


def _touched_block() -> mmap.mmap:
    """A fresh anonymous mapping of BLOCK_MIB with every page written, so it is resident."""
    block = mmap.mmap(-1, BLOCK_MIB * MIB)
    np.frombuffer(block, dtype=np.uint8)[:] = 1
    return block


@pytest.mark.parametrize("method", ["hwm", "sample"])
def test_peak_memory_sees_a_transient_block(method: str) -> None:
    if method == "hwm":
        try:
            Path("/proc/self/clear_refs").write_text("5")
        except OSError:
            pytest.skip("the peak-RSS counter cannot be reset on this system")
    before = current_rss()
    probe = _touched_block()
    shown = current_rss() - before
    probe.close()
    if shown < 0.75 * BLOCK_MIB * MIB:
        # Some sandboxes report a resident set that written pages do not raise; there is
        # nothing for PeakMemory to see.
        pytest.skip(f"/proc/self/statm showed {shown} of {BLOCK_MIB} MiB written pages")
    with PeakMemory("cpu", method=method) as idle:
        pass
    with PeakMemory("cpu", method=method) as busy:
        block = _touched_block()
        time.sleep(0.02)  # the sampler needs a few periods to see it
        block.close()
    assert busy.added >= 0.75 * BLOCK_MIB * MIB
    assert busy.peak >= busy.baseline + busy.added
    assert idle.added < 0.25 * BLOCK_MIB * MIB


def test_memory_step_runs_in_a_fresh_process() -> None:
    model = smoke().model
    result = run_memory_step(model, 32, torch.device("cpu"))
    # The smoke network's step is small enough for the allocator to serve it from memory it
    # already holds, so its peak may add nothing; the measurement itself is tested above.
    # What it adds is the step's own memory, not the process's: a torch process's resident
    # set is several times BLOCK_MIB.
    assert 0 <= result["added_bytes"] < BLOCK_MIB * MIB and result["step_s"] > 0
    assert result["padded_px"] == 48  # 32 px heightmap, diagonal 46.3 px, stride 8
    with pytest.raises(BenchError, match=r"memory step \(memory_efficient=.*rotations"):
        run_memory_step(replace(model, rotations=0), 32, torch.device("cpu"))


def scene() -> dict[str, np.ndarray]:
    """One 5 cm cube (4 mm pixels: 13 x 13) near the middle of an otherwise empty lite grid."""
    pixels = 112
    height = np.zeros((pixels, pixels), np.float32)
    color = np.zeros((pixels, pixels, 3), np.uint8)
    height[50:63, 40:53] = 0.05
    color[50:63, 40:53] = (200, 40, 40)
    return {"color": color, "height": height}


def test_slide_starts_on_free_belt_and_pushes_into_the_object() -> None:
    from gsctl.core.presets import lite

    config = lite()
    obs = scene()
    action = slide_action(config, obs)
    assert action.kind in (LEFT_SLIDE, RIGHT_SLIDE)
    height = obs["height"]
    assert height[action.row, action.col] <= OCCUPIED_M
    radius_px = FINGERTIP_RADIUS_M / config.workspace.pixel_size
    rows, cols = np.nonzero(height > OCCUPIED_M)
    gaps = np.hypot(rows - action.row, cols - action.col)
    assert gaps.min() > radius_px  # the fingertips do not land on the cube
    assert gaps.min() < radius_px + 0.1 / config.workspace.pixel_size  # but next to it
    dx, dy = slide_direction(action, config.model.rotations)
    to_cube = np.array([cols.mean() - action.col, rows.mean() - action.row])
    assert (to_cube @ np.array([dx, dy])) / np.linalg.norm(to_cube) > 0.9


def test_grasp_targets_the_object() -> None:
    from gsctl.core.presets import lite

    action = grasp_action(lite(), scene())
    assert action.kind == GRASP
    assert 50 <= action.row < 63 and 40 <= action.col < 53


def test_set_changes_what_is_measured_and_is_recorded() -> None:
    results = run_bench(
        smoke(), "cpu", repeat=1, log=lambda line: None, only=["train"],
        settings=["train.replay_targets=stored", "model.rotations=2"],
    )  # fmt: skip
    assert results["settings"] == ["train.replay_targets=stored", "model.rotations=2"]
    assert results["rotations"] == 2
    for key in ("train_step_ms", "train_step_recompute_ms", "train_step_stored_ms"):
        assert results[key] > 0, key
    # train_step_ms is the learner the settings name.
    assert results["train_step_ms"] == results["train_step_stored_ms"]
