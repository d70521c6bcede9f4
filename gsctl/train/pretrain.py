"""`gsctl pretrain`: supervised pretraining of the CPU trunks on rendered heightmaps.

The paper starts its DenseNet-121 and ResNet-101 trunks from ImageNet weights. The CPU
trunks (`dense_lite`, `res_lite`) have no published weights, so gsctl makes its own:

Task. One object of the 10 shapes alone in the work cell, as the environment's sensors
see it (gsctl.sim.pretrain_data): classify its shape (10 classes, cross-entropy) and
regress its height above the belt at rest (smooth L1 on the height in centimetres).
Both labels come from the simulator. The task asks the trunk for what the Q-network's
FCNs need from it: the outline and top surface of an object in the colour image (which
shape, which way it lies) and the heights of the depth image in the same
metres-above-the-belt scale and normalisation as every episode. It is the domain's own
version of the paper's ImageNet classification; the paper surmises that ImageNet
weights helped little because heightmaps look nothing like photographs.

Network. The one trunk being trained runs on both inputs, the colour heightmap and the
height cloned to three channels (DDD), in one batch, exactly as the Q-network's colour
and depth trunks will see them: a `--pretrained` file is one trunk state dict that
`QNetwork.load_pretrained` copies into both trunks of all three FCNs. Each input's
features are max- and mean-pooled over the image (one object covers a few percent of
it); the four, concatenated, feed a linear classifier and a linear height regressor,
which are dropped at the end. Batch norm's running statistics are therefore those of
the mixed batches; the Q-learning updates (train mode, each trunk its own input, momentum
0.1) move them to each trunk's own input within a few dozen updates of its FCN.

Output. FILE (torch.save of the trunk's state dict: the plain keys of `build_trunk`'s
module, as gsctl.model.backbones.read_state_dict reads them) and its card FILE.json
(the task, data sizes, epochs, seed, the held-out figures and the command). Both are
written atomically, the card first, so a FILE is never there without its card; an
existing FILE or card is only replaced with `force`.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsctl import __version__
from gsctl.core.config import Config, ModelConfig
from gsctl.core.errors import GsctlError
from gsctl.core.hosts import machine_card
from gsctl.core.presets import preset
from gsctl.core.progress import ProgressHook
from gsctl.core.results import atomic_write_text, atomic_write_with
from gsctl.model.backbones import build_trunk
from gsctl.model.fcn import DEPTH_CLONES
from gsctl.model.qnet import UINT8_MAX
from gsctl.scenes.shape_geometry import SHAPE_NAMES
from gsctl.sim.pretrain_data import PretrainSamples, render_samples
from gsctl.train.checkpoints import save_torch

PRETRAIN_BACKBONES: tuple[str, ...] = ("dense_lite", "res_lite")
"""Trunks `gsctl pretrain` trains (the paper-size trunks take the published ImageNet files)."""
CARD_FORMAT = "gsctl-pretrained-trunk"
"""`format` of a pretraining card."""
DATA_FORMAT = "gsctl-pretrain-data"
"""`format` of a cached data file (`--data`)."""
TASK = (
    "single object of the 10 shapes in the work cell at a random place, yaw, drop height "
    "and colour, seen by the environment's sensors: classify the shape (10 classes) and "
    "regress its height above the belt at rest"
)
"""The task, in words, as the card records it."""
BATCH = 32
"""Samples per optimiser step (each runs through the trunk twice: colour and DDD)."""
LR = 1e-3
"""Adam learning rate at the first epoch; cosine-annealed to 0 over the epochs."""
WEIGHT_DECAY = 1e-4
"""Adam weight decay (L2)."""
HEIGHT_UNIT_M = 0.01
"""The height is regressed in this unit, metres: a smooth L1 loss on centimetres is
quadratic below a 1 cm error and linear above it."""
HEIGHT_WEIGHT = 1.0
"""Weight of the height loss against the classification loss."""
EVAL_BATCH = 64
"""Samples per forward pass when measuring the held-out figures."""


class PretrainError(GsctlError):
    """Bad pretraining input (an existing output, an unknown trunk, a foreign data file)."""


@dataclass(frozen=True)
class HeldOut:
    """Held-out figures of a pretrained network."""

    accuracy: float
    """Share of held-out samples whose shape is classified right."""
    per_shape: dict[str, float]
    """Accuracy per shape name (NaN for a shape without held-out samples)."""
    height_mae_m: float
    """Mean absolute error of the height regression, metres."""


class PretrainNet(nn.Module):
    """One trunk shared by the colour and the DDD input, and two linear heads.

    Args:
        backbone: `dense_lite` or `res_lite`.
        width: the trunk's width (the preset's `model.width`).
        classes: number of shape classes.
    """

    def __init__(self, backbone: str, width: int, classes: int) -> None:
        super().__init__()
        self.trunk = build_trunk(backbone, width)
        features = 4 * self.trunk.out_channels  # (max, mean) x (colour, DDD)
        self.classify = nn.Linear(features, classes)
        self.regress = nn.Linear(features, 1)

    def forward(self, color_n: Tensor, height_n: Tensor) -> tuple[Tensor, Tensor]:
        """Shape logits (B, classes) and object heights (B,) in HEIGHT_UNIT_M.

        Args:
            color_n: (B, 3, H, W) normalised colour.
            height_n: (B, 1, H, W) normalised height.
        """
        batch = color_n.shape[0]
        ddd = height_n.expand(-1, DEPTH_CLONES, -1, -1)
        features = self.trunk(torch.cat([color_n, ddd], 0))
        # Max and mean: one object covers a few percent of the image, so its features
        # would be lost in a mean over the empty belt alone.
        pooled = torch.cat([features.amax(dim=(2, 3)), features.mean(dim=(2, 3))], 1)
        joint = torch.cat([pooled[:batch], pooled[batch:]], 1)
        return self.classify(joint), self.regress(joint)[:, 0]


def normalise(color: np.ndarray, height: np.ndarray, model: ModelConfig) -> tuple[Tensor, Tensor]:
    """The Q-network's input normalisation (QNetwork.preprocess) of a batch of heightmaps.

    Args:
        color: (B, H, W, 3) uint8.
        height: (B, H, W) float32 metres above the belt.
        model: the normalisation constants.

    Returns:
        colour (B, 3, H, W) and height (B, 1, H, W), float32.
    """
    mean = torch.tensor(model.color_mean, dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(model.color_std, dtype=torch.float32).view(1, 3, 1, 1)
    c = torch.from_numpy(np.ascontiguousarray(color)).permute(0, 3, 1, 2).float()
    c = (c / UINT8_MAX - mean) / std
    h = torch.from_numpy(np.nan_to_num(np.asarray(height, dtype=np.float32))).unsqueeze(1)
    return c.contiguous(), (h - model.height_mean) / model.height_std


def evaluate_net(net: PretrainNet, samples: PretrainSamples, model: ModelConfig) -> HeldOut:
    """Held-out figures of `net` (eval mode) on `samples`."""
    net.eval()
    predicted, heights = [], []
    with torch.no_grad():
        for start in range(0, len(samples), EVAL_BATCH):
            part = slice(start, start + EVAL_BATCH)
            logits, h = net(*normalise(samples.color[part], samples.height[part], model))
            predicted.append(logits.argmax(1).numpy())
            heights.append(h.numpy() * HEIGHT_UNIT_M)
    guess = np.concatenate(predicted) if predicted else np.zeros(0, dtype=np.int64)
    height = np.concatenate(heights) if heights else np.zeros(0, dtype=np.float32)
    right = guess == samples.shape
    per_shape = {
        name: float(right[samples.shape == k].mean()) if (samples.shape == k).any() else math.nan
        for k, name in enumerate(SHAPE_NAMES)
    }
    return HeldOut(
        accuracy=float(right.mean()) if right.size else math.nan,
        per_shape=per_shape,
        height_mae_m=float(np.abs(height - samples.object_height).mean())
        if height.size
        else math.nan,
    )


def train_trunk(
    train: PretrainSamples,
    heldout: PretrainSamples,
    backbone: str,
    model: ModelConfig,
    epochs: int,
    seed: int,
    log: Callable[[str], None] = lambda line: None,
    progress: ProgressHook | None = None,
) -> tuple[dict[str, Tensor], HeldOut, float]:
    """Pretrain one trunk on `train`; measure it on `heldout` after every epoch.

    Args:
        train: training samples.
        heldout: held-out samples (never trained on; only measured).
        backbone: `dense_lite` or `res_lite`.
        model: the preset's model settings (width, normalisation).
        epochs: passes over `train`.
        seed: seeds the initial weights and the batch order.
        log: receives one line per epoch, unless `progress` is given.
        progress: told of every optimiser step of all epochs (task `train`), the last
            finished epoch's figures as its note; or None.

    Returns:
        The trunk's state dict (CPU tensors), the held-out figures after the last epoch,
        and the mean training loss of the last epoch.
    """
    torch.manual_seed(seed)
    net = PretrainNet(backbone, model.width, len(SHAPE_NAMES))
    optimizer = torch.optim.Adam(net.parameters(), lr=LR, weight_decay=WEIGHT_DECAY)
    steps = epochs * math.ceil(len(train) / BATCH)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(1, steps))
    order = torch.Generator().manual_seed(seed)
    labels = torch.from_numpy(train.shape)
    targets = torch.from_numpy(train.object_height / HEIGHT_UNIT_M)
    figures, loss_mean = evaluate_net(net, heldout, model), math.nan
    # Counted in optimiser steps, not epochs: an epoch of the default data can take
    # minutes, too long a unit for an estimate of the time left.
    step, last = 0, ""  # last: the figures after the previous epoch, for the note
    if progress is not None:
        progress("train", step, steps, "")
    for epoch in range(epochs):
        net.train()
        losses = []
        for index in torch.randperm(len(train), generator=order).split(BATCH):
            chosen = index.numpy()
            logits, h = net(*normalise(train.color[chosen], train.height[chosen], model))
            loss = F.cross_entropy(logits, labels[index]) + HEIGHT_WEIGHT * F.smooth_l1_loss(
                h, targets[index]
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            losses.append(float(loss.detach()))
            step += 1
            if progress is not None:
                progress("train", step, steps, f"epoch {epoch + 1}/{epochs}{last}")
        loss_mean = float(np.mean(losses)) if losses else math.nan
        figures = evaluate_net(net, heldout, model)
        line = (
            f"epoch {epoch + 1}/{epochs}: loss {loss_mean:.4f}, held-out accuracy "
            f"{figures.accuracy:.3f}, height error {figures.height_mae_m * 1000:.2f} mm"
        )
        if progress is not None:
            progress("train", step, steps, line)
            last = f" (after {line})"
        else:
            log(line)
    state = {key: value.detach().cpu().clone() for key, value in net.trunk.state_dict().items()}
    return state, figures, loss_mean


def trunk_parameters(backbone: str, width: int) -> int:
    """Learnable parameters of one trunk (batch-norm statistics not counted)."""
    return sum(int(p.numel()) for p in build_trunk(backbone, width).parameters())


def card_path(out: Path) -> Path:
    """The card beside a pretrained file: FILE with `.json` in place of its suffix."""
    return Path(out).with_suffix(".json")


def _data_meta(config: Config, samples: int, heldout: int, seed: int) -> dict[str, Any]:
    return {
        "format": DATA_FORMAT,
        "version": 1,
        "seed": seed,
        "samples": samples,
        "heldout": heldout,
        "pixels": config.workspace.pixels,
        "size_m": config.workspace.size_m,
        "perspective_camera": config.sim.perspective_camera,
    }


def _save_data(path: Path, meta: dict[str, Any], sets: dict[str, PretrainSamples]) -> None:
    arrays = {
        f"{split}_{name}": getattr(data, name)
        for split, data in sets.items()
        for name in ("color", "height", "shape", "object_height")
    }

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:  # a handle: np.savez would add .npz to a bare name
            np.savez_compressed(handle, meta=np.array(json.dumps(meta)), **arrays)

    atomic_write_with(path, write)


def _load_data(path: Path, meta: dict[str, Any]) -> dict[str, PretrainSamples]:
    names = ("color", "height", "shape", "object_height")
    try:
        with np.load(path, allow_pickle=False) as data:
            stored = json.loads(str(data["meta"]))
            sets = {
                split: PretrainSamples(*(data[f"{split}_{name}"] for name in names))
                for split in ("train", "heldout")
            }
    except (OSError, ValueError, KeyError) as exc:
        raise PretrainError(f"--data {path}: not a gsctl pretraining data file ({exc})") from None
    differ = [key for key, value in meta.items() if stored.get(key) != value]
    if differ:
        raise PretrainError(
            f"--data {path}: made for other settings ({', '.join(differ)}); "
            "name another file to render new samples"
        )
    return sets


def _render_progress(
    split: str, count: int, log: Callable[[str], None], progress: ProgressHook | None
) -> Callable[[int], None]:
    """What `render_samples` calls with the samples done: `progress` (task `render
    <split>`, told here that it starts) when given, else `log` about every tenth."""
    every = max(1, count // 10)
    task = f"render {split}"
    if progress is not None:
        progress(task, 0, count, "")

    def rendered(done: int) -> None:
        if progress is not None:
            progress(task, done, count, "")
        elif done % every == 0 or done == count:
            log(f"rendering {split} samples: {done}/{count}")

    return rendered


def pretraining_data(
    config: Config,
    samples: int,
    heldout: int,
    seed: int,
    data: Path | None,
    log: Callable[[str], None],
    progress: ProgressHook | None = None,
) -> dict[str, PretrainSamples]:
    """The training and held-out samples: read from `data` when it holds them, else
    rendered (and then written to `data`, when given).

    Args:
        config: the preset whose work cell renders them.
        samples: training samples.
        heldout: held-out samples.
        seed: seed of the data.
        data: the .npz file to read, or to write when absent; None for neither.
        log: receives what is read and written and, without `progress`, a line about
            every tenth of each split rendered.
        progress: told of every rendered sample (tasks `render train`, `render heldout`),
            or None.
    """
    meta = _data_meta(config, samples, heldout, seed)
    if data is not None and Path(data).is_file():
        log(f"reading {samples} + {heldout} samples from {data}")
        return _load_data(Path(data), meta)
    sets = {}
    for split, count in (("train", samples), ("heldout", heldout)):
        rendered = _render_progress(split, count, log, progress)
        sets[split] = render_samples(config, count, seed, split, rendered)
    if data is not None:
        _save_data(Path(data), meta, sets)
        log(f"wrote the samples to {data}")
    return sets


def run_pretrain(
    backbone: str,
    out: Path,
    preset_name: str = "lite",
    samples: int = 6000,
    heldout: int = 1000,
    epochs: int = 12,
    seed: int = 0,
    force: bool = False,
    data: Path | None = None,
    command: str = "",
    log: Callable[[str], None] = lambda line: None,
    progress: ProgressHook | None = None,
) -> Path:
    """Render the data, pretrain the trunk, write FILE and its card; returns the card's path.

    Args:
        backbone: `dense_lite` or `res_lite`.
        out: the state-dict file to write.
        preset_name: the preset whose heightmap grid, sensors and trunk width are used.
        samples: training samples.
        heldout: held-out samples.
        epochs: passes over the training samples.
        seed: seed of the data and of the training.
        force: replace an existing `out` or card.
        data: an .npz file of rendered samples to reuse, or to write when it is absent.
        command: the command line, for the card.
        log: receives progress lines (without `progress`, a line about every tenth of
            each split rendered and one per epoch).
        progress: told of every rendered sample and every optimiser step in place of
            those lines (see `pretraining_data` and `train_trunk`), or None.

    Raises:
        PretrainError: an unknown trunk, sizes below 1, an existing output without `force`,
            or a `data` file made for other settings.
    """
    out = Path(out)
    card = card_path(out)
    if backbone not in PRETRAIN_BACKBONES:
        raise PretrainError(
            f"--backbone: pretraining covers {' and '.join(PRETRAIN_BACKBONES)}, not {backbone!r} "
            "(densenet121 and resnet101 take the published ImageNet files)"
        )
    if samples < 1 or heldout < 1 or epochs < 1:
        raise PretrainError("--samples, --heldout and --epochs: expected at least 1 each")
    if out.suffix == ".json":
        raise PretrainError(f"--out {out}: the card takes the .json name; choose e.g. a .pt file")
    existing = [str(p) for p in (out, card) if p.exists()]
    if existing and not force:
        raise PretrainError(f"{' and '.join(existing)} already exist(s); pass --force to replace")
    config = preset(preset_name)
    model = config.model
    started = time.perf_counter()
    sets = pretraining_data(config, samples, heldout, seed, data, log, progress)
    data_s = time.perf_counter() - started
    state, figures, loss = train_trunk(
        sets["train"], sets["heldout"], backbone, model, epochs, seed, log, progress
    )
    train_s = time.perf_counter() - started - data_s
    mean_height = float(sets["train"].object_height.mean())
    truth = sets["heldout"]
    majority = float(np.bincount(truth.shape, minlength=len(SHAPE_NAMES)).max() / len(truth))
    machine = machine_card()
    content = {
        "format": CARD_FORMAT,
        "version": 1,
        "file": out.name,
        "backbone": backbone,
        "width": model.width,
        "parameters": trunk_parameters(backbone, model.width),
        "task": TASK,
        "preset": config.preset,
        "pixels": config.workspace.pixels,
        "pixel_size_m": config.workspace.pixel_size,
        "samples": samples,
        "heldout": heldout,
        "epochs": epochs,
        "batch": BATCH,
        "lr": LR,
        "seed": seed,
        "heldout_accuracy": round(figures.accuracy, 4),
        "heldout_accuracy_majority_class": round(majority, 4),
        "heldout_per_shape_accuracy": {k: round(v, 4) for k, v in figures.per_shape.items()},
        "heldout_height_mae_mm": round(figures.height_mae_m * 1000.0, 3),
        "heldout_height_mae_mm_mean_predictor": round(
            float(np.abs(truth.object_height - mean_height).mean()) * 1000.0, 3
        ),
        "final_train_loss": round(loss, 5),
        "wall_s": {"data": round(data_s, 1), "training": round(train_s, 1)},
        "machine": machine,
        "gsctl_version": __version__,
        "command": command,
    }
    atomic_write_text(card, json.dumps(content, indent=2) + "\n")
    save_torch(state, out)
    return card
