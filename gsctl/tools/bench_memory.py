"""The memory part of `gsctl bench`: the peak memory of a training step, with and without
memory-efficient DenseNet layers.

The memory step is the paper preset's network (DenseNet-121 trunks) on one executed rotation:
`q_at` at batch 1 on the padded square of a `memory_input_px` heightmap (the paper's 224,
64 for the smoke preset), forward with gradients and backward, each setting in its own fresh
Python process. Only what the step adds over what the process held just before counts: the
weights, their gradient buffers and one-time caches (filled by one untimed step first) are
excluded. On CPU the resident-set high-water mark (`VmHWM`, reset through
/proc/self/clear_refs, or sampled every millisecond where that is refused), with glibc's
malloc told to return large blocks at once so that freed memory does not hide the peak; on
CUDA `torch.cuda.max_memory_allocated`.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import re
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from gsctl.core.actions import GRASP
from gsctl.core.config import Config, ModelConfig
from gsctl.core.presets import paper
from gsctl.core.progress import ProgressHook
from gsctl.model.qnet import QNetwork
from gsctl.tools.bench_timing import (
    BENCH_SEED,
    WARMUP,
    BenchError,
    bench_threads,
    random_heightmaps,
    synchronize,
)

MEMORY_PAPER_PIXELS = 224
"""Heightmap side of the memory measurement for the paper and lite presets (the paper's)."""
MEMORY_SMOKE_PIXELS = 64
"""Reduced heightmap side of the memory measurement for the smoke preset, pixels."""
MEMORY_SAMPLE_S = 0.001
"""Sampling period of the RSS sampler used where the high-water mark cannot be reset, s."""
MALLOC_MMAP_THRESHOLD = 64 * 1024
"""glibc malloc serves blocks above this with mmap in the memory child, bytes, so that a
freed block leaves the resident set at once (a fixed threshold also stops glibc raising it)."""
MEBIBYTE = 1024 * 1024

_STATM = Path("/proc/self/statm")
_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")
_RESET_HWM = "5"
"""Writing this to /proc/self/clear_refs resets the process's VmHWM to its current RSS."""


def current_rss() -> int:
    """Resident set size of this process, bytes (Linux)."""
    resident_pages = int(_STATM.read_text().split()[1])
    return resident_pages * os.sysconf("SC_PAGE_SIZE")


def _status_kib(field: str) -> int:
    found = re.search(rf"^{field}:\s+(\d+)\s+kB", _STATUS.read_text(), re.MULTILINE)
    if found is None:
        raise OSError(f"{_STATUS}: no {field} line")
    return int(found.group(1))


def _reset_high_water_mark() -> bool:
    try:
        _CLEAR_REFS.write_text(_RESET_HWM)
        return True
    except OSError:
        return False


class _RssSampler(threading.Thread):
    """Reads the RSS every MEMORY_SAMPLE_S until stopped and keeps the largest value."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak = current_rss()
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.is_set():
            self.peak = max(self.peak, current_rss())
            time.sleep(MEMORY_SAMPLE_S)

    def stop(self) -> int:
        self._done.set()
        self.join()
        return max(self.peak, current_rss())


class PeakMemory:
    """Context manager: how many bytes the block's peak memory rose above its start.

    Args:
        device: 'cuda' measures torch.cuda.max_memory_allocated; anything else the
            process's resident set (Linux /proc).
        method: for the resident set, 'auto' (high-water mark when it can be reset, else
            sampling), 'hwm' or 'sample'.

    After the block, `.baseline` and `.peak` are absolute bytes and `.added` their difference.
    """

    def __init__(self, device: str | torch.device = "cpu", method: str = "auto") -> None:
        self.device = torch.device(device)
        self.method = method
        self.baseline = self.peak = self.added = 0
        self._sampler: _RssSampler | None = None

    def __enter__(self) -> PeakMemory:
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self.baseline = torch.cuda.memory_allocated(self.device)
            return self
        self.baseline = current_rss()
        use_hwm = self.method in ("auto", "hwm") and _reset_high_water_mark()
        if self.method == "hwm" and not use_hwm:
            raise BenchError(f"{_CLEAR_REFS}: the peak-RSS counter cannot be reset here")
        if not use_hwm:
            self._sampler = _RssSampler()
            self._sampler.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak = torch.cuda.max_memory_allocated(self.device)
        elif self._sampler is not None:
            self.peak = self._sampler.stop()
        else:
            self.peak = max(_status_kib("VmHWM") * 1024, current_rss())
        self.added = max(self.peak - self.baseline, 0)


def memory_step(
    model: ModelConfig, pixels: int, device: str, seed: int, repeat: int = 1
) -> dict[str, float]:
    """Training steps of a Q-network on one executed rotation; the peak memory they add.

    Meant to run alone in a fresh process (see `run_memory_step`).

    Args:
        model: the network's configuration.
        pixels: heightmap side; the FCN runs on its padded square.
        device: 'cpu' or 'cuda'.
        seed: weights and inputs.
        repeat: measured steps (after one untimed step).

    Returns:
        {"added_bytes": the largest peak a step added, "step_s": median step time,
        "padded_px"}.
    """
    torch.set_num_threads(bench_threads())
    torch.manual_seed(seed)
    dev = torch.device(device)
    qnet = QNetwork(model, pixels).to(dev).train()
    for parameter in qnet.parameters():
        # Gradient buffers are model state: allocate them before the measured step.
        parameter.grad = torch.zeros_like(parameter)
    color, height = random_heightmaps(pixels, np.random.default_rng(seed))
    color_n, height_n = qnet.preprocess(color, height)
    kinds = torch.tensor([GRASP], device=dev)
    rotations = torch.tensor([1 % qnet.rotations], device=dev)
    row = col = pixels // 2

    def step() -> float:
        start = time.perf_counter()
        q = qnet.q_at(color_n, height_n, kinds, rotations)
        loss = torch.nn.functional.huber_loss(q[:, row, col], torch.ones(1, device=dev))
        loss.backward()
        synchronize(dev)
        return time.perf_counter() - start

    for _ in range(WARMUP):
        # One-time allocations (kernel and allocator caches) are not the step's memory.
        step()
    added, times = [], []
    for _ in range(max(1, repeat)):
        with PeakMemory(dev) as peak:
            times.append(step())
        added.append(peak.added)
    return {
        "added_bytes": float(max(added)),
        "step_s": statistics.median(times),
        "padded_px": float(qnet.padded),
    }


_CHILD_CODE = "from gsctl.tools.bench_memory import memory_child; memory_child()"
"""What the fresh memory process runs: arguments as JSON on stdin, the result on stdout."""


def memory_child() -> None:
    """Entry point of the memory process: `memory_step` on JSON arguments read from stdin."""
    args = json.loads(sys.stdin.read())
    model = Config.from_dict({"model": args["model"]}, source="memory step").model
    result = memory_step(model, args["pixels"], args["device"], args["seed"], args["repeat"])
    sys.stdout.write("\n" + json.dumps(result) + "\n")


def run_memory_step(
    model: ModelConfig, pixels: int, device: torch.device, repeat: int = 1
) -> dict[str, float]:
    """`memory_step` in a new Python process, so nothing of this process's heap counts.

    On CPU the child's glibc malloc returns every block above MALLOC_MMAP_THRESHOLD to the
    system when it is freed, so the resident set follows the live tensors.

    Raises:
        BenchError: the process failed (its last error line is in the message).
    """
    env = dict(os.environ)
    # The folder that holds the gsctl package, so the child imports this very copy.
    package_root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    if device.type != "cuda":
        env["MALLOC_MMAP_THRESHOLD_"] = str(MALLOC_MMAP_THRESHOLD)
        env["MALLOC_TRIM_THRESHOLD_"] = str(MALLOC_MMAP_THRESHOLD)
    args = {"model": dataclasses.asdict(model), "pixels": pixels, "device": str(device)}
    args.update(seed=BENCH_SEED, repeat=repeat)
    done = subprocess.run(
        [sys.executable, "-c", _CHILD_CODE],
        input=json.dumps(args),
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    if done.returncode != 0:
        lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
        raise BenchError(
            f"memory step (memory_efficient={model.memory_efficient}) failed: "
            f"{lines[-1] if lines else f'exit code {done.returncode}'}"
        )
    return json.loads(done.stdout.strip().splitlines()[-1])


def memory_pixels(config: Config) -> int:
    """Heightmap side of the memory measurement for this preset."""
    return MEMORY_SMOKE_PIXELS if config.preset == "smoke" else MEMORY_PAPER_PIXELS


def measure_memory(
    config: Config,
    device: torch.device,
    repeat: int,
    log: Callable[[str], None],
    progress: ProgressHook | None = None,
) -> dict[str, float]:
    """memory_efficient on vs off for training steps of the paper network (fresh processes).

    Args:
        config: the preset (its name picks the heightmap size, `memory_pixels`).
        device: where the steps run.
        repeat: timed steps in each process.
        log: without `progress`, receives a line per process.
        progress: told of each of the two processes (task `memory`), or None.
    """
    pixels = memory_pixels(config)
    base = paper().model
    steps = {}
    if progress is not None:
        progress("memory", 0, 2, "")
    for done, flag in enumerate((False, True), start=1):
        steps[flag] = run_memory_step(replace(base, memory_efficient=flag), pixels, device, repeat)
        label = "memory-efficient" if flag else "standard"
        line = (
            f"{label}: +{steps[flag]['added_bytes'] / MEBIBYTE:.0f} MiB peak, "
            f"{steps[flag]['step_s']:.2f} s per step (median of {repeat})"
        )
        if progress is not None:
            progress("memory", done, 2, line)
        else:
            log(f"  {line}")
    standard, efficient = steps[False], steps[True]
    if standard["added_bytes"] <= 0 or efficient["added_bytes"] <= 0:
        raise BenchError("memory measurement saw no memory added by a training step")
    return {
        "memory_efficient_ratio": efficient["added_bytes"] / standard["added_bytes"],
        "memory_standard_mb": standard["added_bytes"] / MEBIBYTE,
        "memory_efficient_mb": efficient["added_bytes"] / MEBIBYTE,
        "memory_efficient_speed_ratio": standard["step_s"] / efficient["step_s"],
        "memory_padded_px": standard["padded_px"],
    }
