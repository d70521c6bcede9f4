"""What every part of `gsctl bench` shares: its seed, its errors, timed repetitions and
their medians, torch's threads, and random heightmaps."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from gsctl.core.errors import GsctlError
from gsctl.core.hosts import usable_cpus
from gsctl.tools.export import sample_heightmaps

BENCH_SEED = 7
"""Seed of the benchmark scenes, network weights and random actions."""
WARMUP = 1
"""Untimed runs before each timed series (lazy initialisation, allocator, kernel caches)."""


class BenchError(GsctlError):
    """A measurement that could not be made (e.g. a failed memory subprocess)."""


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work (a CUDA kernel returns before it is done)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(
    fn: Callable[[], Any], repeat: int, warmup: int = WARMUP, sync: Callable[[], None] | None = None
) -> list[float]:
    """Wall seconds of `repeat` calls of `fn` after `warmup` untimed ones (perf_counter)."""
    for _ in range(warmup):
        fn()
    if sync is not None:
        sync()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        if sync is not None:
            sync()
        times.append(time.perf_counter() - start)
    return times


def add_series(results: dict[str, Any], name: str, values: Sequence[float]) -> None:
    """Store the median of `values` as `name` and their range as `name_min` / `name_max`."""
    values = [float(v) for v in values]
    results[name] = statistics.median(values)
    results[f"{name}_min"] = min(values)
    results[f"{name}_max"] = max(values)


def bench_threads() -> int:
    """Torch threads for the benchmark: OMP_NUM_THREADS when set, else every available core."""
    value = os.environ.get("OMP_NUM_THREADS", "")
    return int(value) if value.isdigit() and int(value) > 0 else usable_cpus()


def random_heightmaps(pixels: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Random colour (pixels, pixels, 3) uint8 and height (pixels, pixels) float32 metres."""
    return sample_heightmaps(pixels, seed=int(rng.integers(2**31)))
