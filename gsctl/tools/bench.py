"""`gsctl bench`: decision, learning-step and simulation speed, and what each optimisation buys.

Every timed figure is repeated `repeat` times (after a warm-up) and reported as its median
under its plain name (e.g. `decision_ms`) with `<name>_min` and `<name>_max` beside it:

    decision_ms              one greedy decision: preprocessing, all FCNs at all rotations
                             (QNetwork.q_maps, inference mode) and the argmax;
    train_step_ms            one learner update (agents.factory.build_learner, the preset's method):
                             targets, forward and backward on the new transition plus
                             `train.replay_batch` replayed ones, SGD step; the mean of a
                             block of `train.label_refresh` updates. `train_step_recompute_ms`
                             and `train_step_stored_ms` are the same with each value of
                             `train.replay_targets` (train_step_ms is the preset's);
    sim_grasp_s, sim_slide_s one primitive in a BENCH_OBJECTS-object clutter, planning
                             included: the heuristic policy's grasp, and a slide started
                             on free belt next to an object and pushing into it;
    sim_action_s             mean of the grasp and slide medians (min / max over both);
    sim_reset_s              building and settling the clutter (not part of sim_action_s);
    sim_realtime_factor      simulated seconds / wall seconds over those actions (free-space
                             arm motions skipped by `sim.teleport_free_space` count as 0);
    episode_s                a whole BENCH_OBJECTS-object episode with the preset's (untrained)
                             network deciding greedily, up to the action cap; `episode_actions`
                             is the median number of actions it took. At most
                             EPISODE_REPEAT_CAP episodes (`episode_repeat`).

Ratios (`*_ratio`) compare an optimisation with the plain version on the same inputs in the
same run; above 1 is better for speed ratios:

    rotation_batching_ratio  per-rotation batch-1 loop time / batched forward time;
    bf16_ratio               fp32 forward time / bf16-autocast forward time (with
                             `bf16_q_max_abs_diff`, the largest Q difference it causes, and
                             `bf16_q_max_rel_diff`, that over the largest |Q|);
    channels_last_ratio      contiguous forward time / channels-last forward time;
    stored_targets_ratio     learner update time with recomputed / with stored replay targets;
    bn_fold_ratio            forward time with eval-mode batch norms run as their own pass /
                             folded into the preceding convolutions (`ModelConfig.fold_bn`),
                             with `bn_fold_q_max_abs_diff`, the largest Q difference;
    memory_efficient_ratio   peak memory that one training step of the paper network adds
                             with memory-efficient DenseNet layers / without (below 1 saves;
                             the largest over `repeat` steps), `memory_standard_mb` and
                             `memory_efficient_mb` the two peaks and
                             `memory_efficient_speed_ratio` the median step time without /
                             with (below 1: the recomputation's cost).

Torch uses OMP_NUM_THREADS threads when that is set, else every core this process may use.
The memory part is gsctl.tools.bench_memory's, the throughput part gsctl.tools.bench_throughput's.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from rich.table import Table

from gsctl.agents.factory import build_learner
from gsctl.agents.greedy import GreedyQPolicy
from gsctl.agents.heuristic import FINGERTIP_RADIUS_M, OCCUPIED_M, HeuristicPolicy, find_blobs
from gsctl.agents.policy import Observation, Policy
from gsctl.agents.replay import Transition
from gsctl.core.actions import GRASP, LEFT_SLIDE, RIGHT_SLIDE, Action, slide_direction
from gsctl.core.config import REPLAY_TARGETS, Config
from gsctl.core.hosts import machine_line
from gsctl.core.progress import ProgressHook
from gsctl.core.results import atomic_write_text
from gsctl.core.settings import with_settings
from gsctl.loop.rollout import EpisodeHook, run_episode
from gsctl.model.backbones import set_bn_folding
from gsctl.model.qnet import QNetwork, argmax_action
from gsctl.sim.env import GraspSlideEnv
from gsctl.tools.bench_memory import measure_memory, memory_pixels
from gsctl.tools.bench_throughput import THROUGHPUT_SECONDS, measure_throughput
from gsctl.tools.bench_timing import (
    BENCH_SEED,
    WARMUP,
    BenchError,
    add_series,
    bench_threads,
    random_heightmaps,
    synchronize,
    timed,
)
from gsctl.train.training import resolve_device

BENCH_OBJECTS = 10
"""Objects in the benchmark clutters (the paper's training N)."""
EPISODE_REPEAT_CAP = 3
"""Most whole episodes timed (each can take up to the action cap, tens of actions)."""
TINY = 1e-12
"""Guards divisions by a zero magnitude."""
SLIDE_GAP_M = 0.01
"""Free belt left between an object and the closed fingertips at the start of a slide, metres."""

SERIES: tuple[tuple[str, str], ...] = (
    ("decision_ms", "ms"),
    ("train_step_ms", "ms"),
    ("train_step_recompute_ms", "ms"),
    ("train_step_stored_ms", "ms"),
    ("sim_grasp_s", "s"),
    ("sim_slide_s", "s"),
    ("sim_action_s", "s"),
    ("sim_reset_s", "s"),
    ("sim_realtime_factor", "x"),
    ("episode_s", "s"),
    ("episode_actions", "actions"),
    ("rotation_batching_ratio", "x"),
    ("bf16_ratio", "x"),
    ("bf16_q_max_abs_diff", "Q"),
    ("bf16_q_max_rel_diff", "of max |Q|"),
    ("channels_last_ratio", "x"),
    ("stored_targets_ratio", "x"),
    ("bn_fold_ratio", "x"),
    ("bn_fold_q_max_abs_diff", "Q"),
    ("memory_efficient_ratio", "x"),
    ("memory_standard_mb", "MiB"),
    ("memory_efficient_mb", "MiB"),
    ("memory_efficient_speed_ratio", "x"),
    ("iterations_per_hour_reference", "/h"),
    ("iterations_per_hour_sequential", "/h"),
    ("iterations_per_hour_actors", "/h"),
    ("updates_per_hour_actors", "/h"),
    ("throughput_ratio", "x"),
    ("speedup_vs_reference", "x"),
    ("throughput_learner_wait_fraction", "of wall"),
    ("throughput_actor_busy_fraction", "of wall"),
)
"""Measured figures in report order, with their units; each has _min and _max companions."""
SETTINGS: tuple[str, ...] = (
    "repeat",
    "episode_repeat",
    "torch_threads",
    "pixels",
    "rotations",
    "memory_input_px",
    "memory_padded_px",
    "throughput_seconds",
    "throughput_actors",
    "throughput_episodes_reference",
    "throughput_episodes_sequential",
    "throughput_episodes_actors",
)
"""Numbers that describe the run rather than measure it."""


# --- network -----------------------------------------------------------------------------------


def build_network(config: Config, device: torch.device) -> torch.nn.Module:
    """The preset's Q-network with seeded random weights, in eval mode."""
    torch.manual_seed(BENCH_SEED)
    return QNetwork(config.model, config.workspace.pixels).to(device).eval()


def measure_decision(qnet: torch.nn.Module, repeat: int, device: torch.device) -> list[float]:
    """Milliseconds of one greedy decision (q_maps + argmax) on a random heightmap."""
    color, height = random_heightmaps(qnet.pixels, np.random.default_rng(BENCH_SEED))
    times = timed(lambda: argmax_action(qnet.q_maps(color, height)), repeat)
    return [1e3 * t for t in times]


def _paired(
    plain: Callable[[], Any],
    variant: Callable[[], Any],
    repeat: int,
    sync: Callable[[], None],
) -> list[float]:
    """Per-repetition time ratios plain / variant, the two alternating (after a warm-up each)."""
    ratios = []
    for fn in (plain, variant):
        timed(fn, 0, WARMUP, sync)
    for _ in range(repeat):
        t_plain = timed(plain, 1, 0, sync)[0]
        t_variant = timed(variant, 1, 0, sync)[0]
        ratios.append(t_plain / t_variant)
    return ratios


def measure_forward_ratios(
    qnet: torch.nn.Module, repeat: int, device: torch.device, log: Callable[[str], None]
) -> dict[str, list[float]]:
    """rotation batching, bf16 and channels-last ratios on the same inputs (inference mode)."""
    color, height = random_heightmaps(qnet.pixels, np.random.default_rng(BENCH_SEED + 1))
    with torch.inference_mode():
        color_n, height_n = qnet.preprocess(color, height)
    sync = lambda: synchronize(device)  # noqa: E731

    def forward(net: torch.nn.Module = qnet, c: torch.Tensor = color_n) -> torch.Tensor:
        with torch.inference_mode():
            return net(c, height_n)

    def loop() -> torch.Tensor:
        with torch.inference_mode():
            return qnet.rotation_batch_loop(color_n, height_n)

    def bf16() -> torch.Tensor:
        with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16):
            return qnet(color_n, height_n)

    out: dict[str, list[float]] = {}
    log("  rotation batching ...")
    out["rotation_batching_ratio"] = _paired(loop, forward, repeat, sync)
    log("  bf16 ...")
    out["bf16_ratio"] = _paired(forward, bf16, repeat, sync)
    reference = forward().float()
    diff = float((reference - bf16().float()).abs().max())
    out["bf16_q_max_abs_diff"] = [diff]
    out["bf16_q_max_rel_diff"] = [diff / max(float(reference.abs().max()), TINY)]
    log("  channels last ...")
    cl_net = copy.deepcopy(qnet).to(memory_format=torch.channels_last)
    cl_input = color_n.contiguous(memory_format=torch.channels_last)
    out["channels_last_ratio"] = _paired(forward, lambda: forward(cl_net, cl_input), repeat, sync)
    log("  batch-norm folding ...")
    unfolded = copy.deepcopy(qnet)
    set_bn_folding(unfolded, False)
    set_bn_folding(qnet, True)
    out["bn_fold_ratio"] = _paired(lambda: forward(unfolded), forward, repeat, sync)
    out["bn_fold_q_max_abs_diff"] = [float((forward(unfolded) - forward()).abs().max())]
    set_bn_folding(qnet, qnet.config.fold_bn)
    return out


def _random_transition(pixels: int, rotations: int, rng: np.random.Generator) -> Any:
    color, height = random_heightmaps(pixels, rng)
    next_color, next_height = random_heightmaps(pixels, rng)
    kind = int(rng.integers(3))
    action = Action(
        kind, int(rng.integers(rotations)), *(int(v) for v in rng.integers(pixels, size=2))
    )
    reward = float(rng.choice([0.0, 0.5, 1.0]))
    return Transition(color, height, action, reward, next_color, next_height, False, reward > 0)


def measure_train_step(config: Config, device: torch.device, repeat: int) -> list[float]:
    """Milliseconds of one learner update, with the replay already holding enough transitions.

    Each repetition is the mean over a block of `train.label_refresh` updates (at least
    one), so that with stored replay targets every block holds one relabelling, as a run
    does on average.
    """
    learner = build_learner(config.with_overrides(train={"seed": BENCH_SEED}), device)
    rng = np.random.default_rng(BENCH_SEED)
    pixels, rotations = config.workspace.pixels, config.model.rotations
    # Enough updates that every timed one replays `replay_batch` labelled transitions.
    for _ in range(config.train.replay_batch + WARMUP):
        learner.update(_random_transition(pixels, rotations, rng))
    block = max(1, config.train.label_refresh)
    times = []
    for _ in range(repeat):
        transitions = [_random_transition(pixels, rotations, rng) for _ in range(block)]
        start = time.perf_counter()
        for transition in transitions:
            learner.update(transition)
        synchronize(device)
        times.append((time.perf_counter() - start) / block)
    return [1e3 * t for t in times]


# --- simulation --------------------------------------------------------------------------------


def grasp_action(config: Config, obs: dict[str, np.ndarray]) -> Action:
    """The heuristic policy's grasp; its fallback (the highest object) when it would slide."""
    decision = HeuristicPolicy(config).act(obs, np.random.default_rng(BENCH_SEED))
    if decision.action.kind == GRASP:
        return decision.action
    _, blobs = find_blobs(obs["color"], obs["height"], config.workspace.pixel_size)
    highest = max(blobs, key=lambda b: b.top)
    return Action(GRASP, 0, *highest.grasp_pixel)


def slide_action(config: Config, obs: dict[str, np.ndarray]) -> Action:
    """A slide whose fingertips start on free belt next to an object and push into it.

    For every object and push direction the start lies behind the object (against the
    push): from the object's grasp pixel, past its edge, then the fingertips' radius plus
    SLIDE_GAP_M further. Of the starts inside the heightmap whose fingertip disc is free,
    the one farthest from every other object wins (the gripper's body is wider than its
    fingertips, so tall neighbours next to the start would stop the descent).
    """
    height = np.asarray(obs["height"], dtype=np.float32)
    side, rotations = height.shape[0], config.model.rotations
    clearance_px = (FINGERTIP_RADIUS_M + SLIDE_GAP_M) / config.workspace.pixel_size
    occupied = height > OCCUPIED_M
    free_distance = cv2.distanceTransform((~occupied).astype(np.uint8), cv2.DIST_L2, 5)
    labels, blobs = find_blobs(obs["color"], height, config.workspace.pixel_size)

    def inside(row: float, col: float) -> bool:
        return 0 <= round(row) < side and 0 <= round(col) < side

    best: tuple[float, Action] | None = None
    for blob in blobs:
        others = occupied & (labels != blob.label)
        distance = cv2.distanceTransform((~others).astype(np.uint8), cv2.DIST_L2, 5)
        row, col = blob.grasp_pixel
        for kind in (RIGHT_SLIDE, LEFT_SLIDE):
            for rotation in range(rotations):
                dx, dy = slide_direction(Action(kind, rotation, 0, 0), rotations)
                back = 1.0
                while (
                    inside(row - back * dy, col - back * dx)
                    and occupied[round(row - back * dy), round(col - back * dx)]
                ):
                    back += 1.0
                back += clearance_px
                sr, sc = round(row - back * dy), round(col - back * dx)
                if not inside(sr, sc) or free_distance[sr, sc] < clearance_px - 1.0:
                    continue
                score = float(distance[sr, sc])
                if best is None or score > best[0]:
                    best = (score, Action(kind, rotation, int(sr), int(sc)))
    return best[1] if best is not None else Action(RIGHT_SLIDE, 0, side // 2, side // 2)


def measure_sim(
    config: Config,
    repeat: int,
    log: Callable[[str], None],
    progress: ProgressHook | None = None,
) -> dict[str, list[float]]:
    """Grasp and slide wall times, reset times and real-time factors, one clutter per repetition.

    Args:
        config: the preset whose work cell is timed.
        repeat: timed repetitions (after WARMUP untimed ones).
        log: without `progress`, receives a line per timed action.
        progress: told of every repetition (task `simulation`), or None.
    """
    env = GraspSlideEnv(config, seed=BENCH_SEED)
    out: dict[str, list[float]] = {
        k: [] for k in ("sim_grasp_s", "sim_slide_s", "sim_reset_s", "sim_realtime_factor")
    }
    if progress is not None:
        progress("simulation", 0, repeat + WARMUP, "")
    try:
        for rep in range(repeat + WARMUP):
            start = time.perf_counter()
            obs, _ = env.reset(seed=BENCH_SEED + rep, options={"objects": BENCH_OBJECTS})
            reset_s = time.perf_counter() - start
            sim_s = wall_s = 0.0
            walls = {}
            for name, choose in (("sim_grasp_s", grasp_action), ("sim_slide_s", slide_action)):
                action = choose(config, obs)
                start = time.perf_counter()
                obs, _, _, _, info = env.step(action)
                walls[name] = time.perf_counter() - start
                sim_s += float(info["sim_seconds"])
                wall_s += walls[name]
                if rep >= WARMUP and progress is None:
                    reason = info["reason"] or "ok"
                    log(
                        f"  {action.name} at ({action.row}, {action.col}): "
                        f"{walls[name]:.2f} s, {reason}"
                    )
            if progress is not None:
                note = f"grasp {walls['sim_grasp_s']:.2f} s, slide {walls['sim_slide_s']:.2f} s"
                progress("simulation", rep + 1, repeat + WARMUP, note)
            if rep < WARMUP:
                continue
            for name, wall in walls.items():
                out[name].append(wall)
            out["sim_reset_s"].append(reset_s)
            out["sim_realtime_factor"].append(sim_s / wall_s)
    finally:
        env.close()
    return out


def episode_repeat(repeat: int) -> int:
    """How many whole episodes to time: `repeat`, at most EPISODE_REPEAT_CAP."""
    return min(repeat, EPISODE_REPEAT_CAP)


class _EpisodeTimer(EpisodeHook):
    """Notes when an episode's scene is ready: the episode time excludes the reset."""

    start = 0.0

    def on_reset(self, env: GraspSlideEnv, policy: Policy, obs: Observation, info: Any) -> None:
        self.start = time.perf_counter()


def measure_episode(
    config: Config,
    qnet: torch.nn.Module,
    repeat: int,
    log: Callable[[str], None],
    progress: ProgressHook | None = None,
) -> dict[str, list[float]]:
    """Wall seconds and actions of `repeat` whole greedy episodes of the preset's network.

    Args:
        config: the preset whose work cell plays them.
        qnet: the network that acts.
        repeat: episodes.
        log: without `progress`, receives a line per episode.
        progress: told of every episode (task `episode`), or None.
    """
    env = GraspSlideEnv(config, seed=BENCH_SEED)
    policy = GreedyQPolicy(qnet)
    rng = np.random.default_rng(BENCH_SEED)
    timer = _EpisodeTimer()
    seconds, actions = [], []
    if progress is not None:
        progress("episode", 0, repeat, "")
    try:
        for rep in range(repeat):
            seed = BENCH_SEED + 100 + rep
            result = run_episode(env, policy, seed, {"objects": BENCH_OBJECTS}, rng, (timer,))
            seconds.append(time.perf_counter() - timer.start)
            actions.append(len(result.outcomes))
            placed = sum(outcome.placed for outcome in result.outcomes)
            line = f"{actions[-1]} actions, {placed} placed, {seconds[-1]:.1f} s"
            if progress is not None:
                progress("episode", rep + 1, repeat, line)
            else:
                log(f"  episode {rep}: {line}")
    finally:
        env.close()
    return {"episode_s": seconds, "episode_actions": actions}


# --- the whole benchmark -----------------------------------------------------------------------


BENCH_PARTS: tuple[str, ...] = ("decision", "train", "sim", "memory", "throughput")
"""Groups of measurements `gsctl bench --only` can select."""
DEFAULT_PARTS: tuple[str, ...] = ("decision", "train", "sim", "memory")
"""What `gsctl bench` measures without --only (throughput trains for minutes: ask for it)."""


def _measure_all(
    results: dict[str, Any],
    config: Config,
    dev: torch.device,
    repeat: int,
    log: Callable[[str], None],
    parts: frozenset[str] = frozenset(DEFAULT_PARTS),
    throughput_seconds: float = THROUGHPUT_SECONDS,
    progress: ProgressHook | None = None,
) -> None:
    """The measurements of `run_bench` named in `parts`, added to `results`."""
    qnet = build_network(config, dev)
    if "decision" in parts:
        log("decision ...")
        add_series(results, "decision_ms", measure_decision(qnet, repeat, dev))
        log(f"  {results['decision_ms']:.1f} ms")
        log("forward ratios ...")
        for name, values in measure_forward_ratios(qnet, repeat, dev, log).items():
            add_series(results, name, values)
    if "train" in parts:
        steps = {}
        for mode in REPLAY_TARGETS:
            log(f"train step ({mode} replay targets) ...")
            moded = config.with_overrides(train={"replay_targets": mode})
            steps[mode] = measure_train_step(moded, dev, repeat)
            add_series(results, f"train_step_{mode}_ms", steps[mode])
            log(f"  {results[f'train_step_{mode}_ms']:.1f} ms")
        add_series(results, "train_step_ms", steps[config.train.replay_targets])
        ratios = [r / s for r, s in zip(steps["recompute"], steps["stored"], strict=True)]
        add_series(results, "stored_targets_ratio", ratios)
    if "sim" in parts:
        _measure_sim_parts(results, config, qnet, repeat, log, progress)
    if "memory" in parts:
        _measure_memory_part(results, config, dev, repeat, log, progress)
    if "throughput" in parts:
        results.update(measure_throughput(config, throughput_seconds, log, progress))


def _measure_sim_parts(
    results: dict[str, Any],
    config: Config,
    qnet: torch.nn.Module,
    repeat: int,
    log: Callable[[str], None],
    progress: ProgressHook | None = None,
) -> None:
    log(f"simulation ({BENCH_OBJECTS} objects) ...")
    sim = measure_sim(config, repeat, log, progress)
    for name, values in sim.items():
        add_series(results, name, values)
    results["sim_action_s"] = (results["sim_grasp_s"] + results["sim_slide_s"]) / 2.0
    both = sim["sim_grasp_s"] + sim["sim_slide_s"]
    results["sim_action_s_min"], results["sim_action_s_max"] = min(both), max(both)
    log("episode ...")
    episodes = episode_repeat(repeat)
    results["episode_repeat"] = episodes
    for name, values in measure_episode(config, qnet, episodes, log, progress).items():
        add_series(results, name, values)


def _measure_memory_part(
    results: dict[str, Any],
    config: Config,
    dev: torch.device,
    repeat: int,
    log: Callable[[str], None],
    progress: ProgressHook | None = None,
) -> None:
    pixels = memory_pixels(config)
    log(f"memory: paper network, {pixels} px heightmap, one rotation, fresh processes ...")
    memory = measure_memory(config, dev, repeat, log, progress)
    for name in (
        "memory_efficient_ratio",
        "memory_standard_mb",
        "memory_efficient_mb",
        "memory_efficient_speed_ratio",
    ):
        add_series(results, name, [memory[name]])
    results["memory_input_px"] = pixels
    results["memory_padded_px"] = memory["memory_padded_px"]


def write_json(path: Path, results: dict[str, Any]) -> None:
    """Write the results as one JSON object, atomically."""
    atomic_write_text(Path(path), json.dumps(results, indent=2) + "\n")


def run_bench(
    config: Config,
    device: str = "cpu",
    repeat: int = 5,
    json_path: Path | None = None,
    log: Callable[[str], None] = print,
    only: Sequence[str] | None = None,
    throughput_seconds: float = THROUGHPUT_SECONDS,
    progress: ProgressHook | None = None,
    settings: Sequence[str] = (),
) -> dict[str, Any]:
    """Run the measurements and return (and optionally write) the results.

    Args:
        config: the preset to measure (its network, learner and work cell).
        device: 'cpu', 'cuda' or 'auto' for the network (the simulation is CPU).
        repeat: timed repetitions of each measurement.
        json_path: where to write the results as JSON (atomically), or None.
        log: receives one progress line per step (without `progress`, one per timed
            action, episode, memory process and training episode too).
        only: groups of BENCH_PARTS to measure (None: DEFAULT_PARTS), e.g. ["decision"]
            for the paper preset on a CPU, whose simulated episode takes many minutes.
        throughput_seconds: wall seconds of each training run of "throughput".
        progress: told of the long parts' units in place of their lines (tasks
            `simulation`, `episode`, `memory`, `throughput reference`, `throughput sequential`,
            `throughput actors`),
            or None.
        settings: `section.field=value` settings applied to `config` first (`--set`),
            recorded in the results as `settings`.

    Returns:
        {"preset", "device", "machine", "backbone"} strings, `settings` (the list given),
        and numbers: every SERIES name with its `_min` / `_max`, and the SETTINGS.

    Raises:
        TrainingError: unknown device, or cuda without a GPU.
        BenchError: a measurement failed.
    """
    if repeat < 1:
        raise BenchError(f"--repeat must be at least 1, got {repeat}")
    config = with_settings(config, list(settings))
    parts = frozenset(only or DEFAULT_PARTS)
    unknown = sorted(parts - set(BENCH_PARTS))
    if unknown:
        raise BenchError(f"--only: unknown part {unknown[0]!r}; expected {', '.join(BENCH_PARTS)}")
    dev = resolve_device(device)
    threads = bench_threads()
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    results: dict[str, Any] = {
        "preset": config.preset,
        "device": str(dev),
        "machine": machine_line(dev),
        "repeat": repeat,
        "torch_threads": threads,
        "pixels": config.workspace.pixels,
        "rotations": config.model.rotations,
        "backbone": config.model.backbone,
        "settings": list(settings),
    }
    log(f"bench {config.preset} on {results['machine']}, device {dev}, {repeat} repetitions")
    try:
        _measure_all(results, config, dev, repeat, log, parts, throughput_seconds, progress)
    finally:
        torch.set_num_threads(previous)
    if json_path is not None:
        write_json(json_path, results)
    return results


def _fmt(value: float) -> str:
    if value == 0 or not math.isfinite(value):
        return str(value)
    return f"{value:.3g}" if abs(value) < 1e4 else f"{value:.0f}"


def bench_table(results: dict[str, Any]) -> Table:
    """A rich table of the results: name, median, min, max, unit."""
    table = Table(
        title=f"gsctl bench: {results.get('preset', '?')} on {results.get('device', '?')} "
        f"({results.get('repeat', '?')} repetitions)"
    )
    for column in ("name", "median", "min", "max", "unit"):
        table.add_column(column, justify="left" if column in ("name", "unit") else "right")
    for name, unit in SERIES:
        if name not in results:
            continue
        low, high = (
            results.get(f"{name}_min", results[name]),
            results.get(f"{name}_max", results[name]),
        )
        table.add_row(name, _fmt(results[name]), _fmt(low), _fmt(high), unit)
    for name in SETTINGS:
        if name in results:
            table.add_row(name, _fmt(results[name]), "", "", "")
    if results.get("settings"):
        table.caption = "--set " + " --set ".join(results["settings"])
    return table
