"""`gsctl export`: the Q-network as a self-contained TorchScript or ONNX model plus a manifest.

The exported model takes the two raw heightmaps a robot cell produces and returns every Q map:

    color  (H, W, 3) uint8, RGB colour heightmap;
    height (H, W) float32, metres above the belt surface (NaN / inf read as 0);
    ->  q  (3, R, H, W) float32, (action, rotation, row, col).

Normalisation, padding, the R heightmap rotations and their inverses all happen inside the
model, so a robot program needs nothing from gsctl to use it. `OUT.json` beside the model
(the model path with `.json` appended) records everything needed to turn an argmax of `q`
back into a motion: workspace geometry, rotation convention, action names, pixel mapping.
"""

from __future__ import annotations

import importlib
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from gsctl import __version__
from gsctl.core.config import ACTION_NAMES, Config, rotation_yaw_deg
from gsctl.core.errors import GsctlError
from gsctl.core.results import atomic_write_text, atomic_write_with
from gsctl.train.checkpoints import load_learned

FORMATS: tuple[str, ...] = ("torchscript", "onnx")
"""Accepted `--format` values."""
MANIFEST_FORMAT = "gsctl-export"
"""Value of the manifest's `format` key."""
MANIFEST_VERSION = 1
"""Manifest layout version."""
ONNX_OPSET = 20
"""ONNX opset: the first with AffineGrid and a GridSample that covers the rotations."""
PARITY_TOLERANCE = 1e-4
"""Largest |exported - PyTorch| Q difference accepted by the export's self-check."""
SAMPLE_SEED = 0
"""Seed of the random heightmaps the model is traced and checked on."""
SAMPLE_MAX_HEIGHT_M = 0.1
"""Tallest height of the random sample heightmaps, metres."""
UINT8_LEVELS = 256
"""Number of uint8 colour levels."""
ONNX_EXTRA_HINT = "--format onnx needs the onnx extra: pip install 'gsctl[onnx]'"
"""The error when `onnx` or `onnxruntime` does not import."""
INPUT_NAMES: tuple[str, str] = ("color", "height")
"""Names of the exported model's two inputs, in call order."""
OUTPUT_NAME = "q"
"""Name of the exported model's output."""


class ExportError(GsctlError):
    """An export that cannot be done (unknown format, missing extra, bad output path)."""


class QMapModel(nn.Module):
    """A QNetwork with its preprocessing inside: raw heightmaps in, all Q maps out.

    Args:
        qnet: a `gsctl.model.qnet.QNetwork` (its weights are shared, not copied).
    """

    def __init__(self, qnet: nn.Module) -> None:
        super().__init__()
        self.qnet = qnet
        model = qnet.config
        mean = torch.tensor(model.color_mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(model.color_std, dtype=torch.float32).view(1, 3, 1, 1)
        self.register_buffer("color_mean", mean, persistent=False)
        self.register_buffer("color_std", std, persistent=False)
        self.height_mean = float(model.height_mean)
        self.height_std = float(model.height_std)
        self.color_scale = float(UINT8_LEVELS - 1)

    def forward(self, color: Tensor, height: Tensor) -> Tensor:
        """Q maps of one heightmap pair.

        Args:
            color: (H, W, 3) uint8 RGB colour heightmap.
            height: (H, W) float32 heights above the belt, metres.

        Returns:
            (3, R, H, W) float32 Q values: action (ACTION_NAMES order), rotation, row, col.
        """
        c = color.permute(2, 0, 1).unsqueeze(0).to(torch.float32) / self.color_scale
        c = (c - self.color_mean) / self.color_std
        h = torch.nan_to_num(height.to(torch.float32), nan=0.0, posinf=0.0, neginf=0.0)
        h = ((h - self.height_mean) / self.height_std).unsqueeze(0).unsqueeze(0)
        return self.qnet(c.contiguous(), h)[0].to(torch.float32)


def sample_heightmaps(pixels: int, seed: int = SAMPLE_SEED) -> tuple[np.ndarray, np.ndarray]:
    """Random heightmaps to trace and check a model on.

    Returns:
        colour (pixels, pixels, 3) uint8 and height (pixels, pixels) float32 metres in
        [0, SAMPLE_MAX_HEIGHT_M).
    """
    rng = np.random.default_rng(seed)
    color = rng.integers(0, UINT8_LEVELS, size=(pixels, pixels, 3), dtype=np.uint8)
    height = (rng.random((pixels, pixels)) * SAMPLE_MAX_HEIGHT_M).astype(np.float32)
    return color, height


def manifest(config: Config, model_file: Path, fmt: str, checkpoint: Path) -> dict[str, Any]:
    """The JSON manifest describing an exported model's inputs, output and geometry."""
    ws, model = config.workspace, config.model
    side, rotations = ws.pixels, model.rotations
    return {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "gsctl_version": __version__,
        "model_file": model_file.name,
        "model_format": fmt,
        "checkpoint": str(checkpoint),
        "preset": config.preset,
        "method": config.train.method,
        "backbone": model.backbone,
        "depth": model.depth,
        "precision": "float32",
        "heightmap": {"pixels": side, "pixel_size_m": ws.pixel_size},
        "workspace": {
            "size_m": ws.size_m,
            "origin_world_m": list(ws.origin_world),
            "frame": (
                "origin at the centre of the square workspace on the belt surface, "
                "axes parallel to the world's, z up"
            ),
        },
        "rotations": rotations,
        "rotation_angles_deg": [rotation_yaw_deg(i, rotations) for i in range(rotations)],
        "rotation_convention": (
            "rotation index i has yaw theta_i = i * 360 / R degrees about workspace z, "
            "counter-clockwise from +x; at theta the jaws close along (cos theta, sin theta); "
            "a right_slide pushes along (cos theta, sin theta), a left_slide along "
            "-(cos theta, sin theta)"
        ),
        "normalisation": {
            "inside_model": True,
            "color_scale": float(UINT8_LEVELS - 1),
            "color_mean": list(model.color_mean),
            "color_std": list(model.color_std),
            "color_formula": "(color / color_scale - color_mean) / color_std, per channel",
            "height_mean_m": model.height_mean,
            "height_std_m": model.height_std,
            "height_formula": "(height - height_mean_m) / height_std_m; NaN and inf read as 0",
        },
        "actions": list(ACTION_NAMES),
        "inputs": [
            {
                "name": INPUT_NAMES[0],
                "dtype": "uint8",
                "shape": [side, side, 3],
                "description": "RGB colour heightmap, (row, col, channel)",
            },
            {
                "name": INPUT_NAMES[1],
                "dtype": "float32",
                "shape": [side, side],
                "description": "height above the belt surface, metres, (row, col)",
            },
        ],
        "output": {
            "name": OUTPUT_NAME,
            "dtype": "float32",
            "shape": [len(ACTION_NAMES), rotations, side, side],
            "layout": "(action, rotation, row, col)",
            "description": "Q of action a at rotation r applied at heightmap pixel (row, col)",
        },
        "pixel_to_workspace": {
            "x_m": "-size_m / 2 + (col + 0.5) * pixel_size_m",
            "y_m": "-size_m / 2 + (row + 0.5) * pixel_size_m",
            "z_m": "height[row, col] (surface height above the belt)",
            "world_m": "origin_world_m + (x_m, y_m, z_m)",
            "note": "col grows with +x, row with +y; pixel centres",
        },
        "decision": (
            "argmax over the whole output; its (action, rotation, row, col) is the action "
            "(ties: first in C order)"
        ),
        "primitives": {
            "grasp_depth_m": config.sim.grasp_depth,
            "slide_length_m": config.sim.slide_length,
        },
    }


def _load(checkpoint: Path) -> tuple[Config, nn.Module]:
    config, qnet = load_learned(str(checkpoint), "cpu")
    qnet.eval()
    return config, qnet


def _reference(qnet: nn.Module, color: np.ndarray, height: np.ndarray) -> np.ndarray:
    """PyTorch Q maps in fp32 (the exported model is fp32 whatever ModelConfig.bf16 says)."""
    with torch.inference_mode():
        color_n, height_n = qnet.preprocess(color, height)
        return qnet(color_n, height_n)[0].float().cpu().numpy()


def _check(exported: np.ndarray, reference: np.ndarray, what: str) -> float:
    diff = float(np.max(np.abs(exported - reference)))
    if not diff <= PARITY_TOLERANCE:
        raise ExportError(
            f"{what}: exported model disagrees with PyTorch (max |dQ| {diff:.3g} > "
            f"{PARITY_TOLERANCE:g}); nothing was written"
        )
    return diff


def _export_torchscript(wrapper: QMapModel, color: np.ndarray, height: np.ndarray) -> Any:
    inputs = (torch.from_numpy(color), torch.from_numpy(height))
    with warnings.catch_warnings(), torch.no_grad():
        # Shapes are fixed by the manifest; the tracer's warnings about Python ints are expected.
        warnings.simplefilter("ignore")
        return torch.jit.trace(wrapper, inputs, check_trace=False)


def _onnx_modules() -> Any:
    """onnxruntime, after checking that both ONNX packages import."""
    try:
        importlib.import_module("onnx")
        return importlib.import_module("onnxruntime")
    except ImportError:
        raise ExportError(ONNX_EXTRA_HINT) from None


def _export_onnx(wrapper: QMapModel, color: np.ndarray, height: np.ndarray, tmp: Path) -> None:
    inputs = (torch.from_numpy(color), torch.from_numpy(height))
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper,
            inputs,
            str(tmp),
            input_names=list(INPUT_NAMES),
            output_names=[OUTPUT_NAME],
            opset_version=ONNX_OPSET,
            dynamo=False,
            do_constant_folding=True,
        )


def run_onnx(path: Path, color: np.ndarray, height: np.ndarray) -> np.ndarray:
    """Q maps (3, R, H, W) from an exported ONNX model through onnxruntime (CPU)."""
    ort = _onnx_modules()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {INPUT_NAMES[0]: color, INPUT_NAMES[1]: height.astype(np.float32)}
    return session.run([OUTPUT_NAME], feeds)[0]


def manifest_path(out: Path) -> Path:
    """Where the manifest of model file `out` goes: `out` with `.json` appended."""
    out = Path(out)
    return out.with_name(out.name + ".json")


def export_checkpoint(checkpoint: Path, fmt: str, out: Path) -> Path:
    """Export a gsctl checkpoint's Q-network and write its manifest.

    The exported model is checked against the PyTorch network on random heightmaps before
    anything is written (max |dQ| <= PARITY_TOLERANCE).

    Args:
        checkpoint: a gsctl checkpoint file (training's checkpoints/*.pt).
        fmt: 'torchscript' or 'onnx'.
        out: model file to write (atomically).

    Returns:
        Path of the JSON manifest (`out` with `.json` appended), written atomically.

    Raises:
        CheckpointError: missing file, or not a gsctl checkpoint.
        ExportError: unknown format, ONNX packages missing, `out` is a folder, or the exported
            model disagrees with PyTorch.
    """
    out = Path(out)
    if fmt not in FORMATS:
        raise ExportError(f"--format: unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    if out.is_dir():
        raise ExportError(f"--out: {out} is a folder; give the model file to write")
    if fmt == "onnx":
        _onnx_modules()
    config, qnet = _load(Path(checkpoint))
    wrapper = QMapModel(qnet).eval()
    color, height = sample_heightmaps(config.workspace.pixels)
    reference = _reference(qnet, color, height)
    if fmt == "torchscript":
        traced = _export_torchscript(wrapper, color, height)
        with torch.inference_mode():
            got = traced(torch.from_numpy(color), torch.from_numpy(height)).numpy()
        diff = _check(got, reference, str(out))
        atomic_write_with(out, lambda tmp: traced.save(str(tmp)))
    else:
        checked: list[float] = []

        def write_onnx(tmp: Path) -> None:
            _export_onnx(wrapper, color, height, tmp)
            checked.append(_check(run_onnx(tmp, color, height), reference, str(out)))

        atomic_write_with(out, write_onnx)
        diff = checked[0]
    data = manifest(config, out, fmt, Path(checkpoint))
    data["export_check"] = {"max_abs_diff": diff, "tolerance": PARITY_TOLERANCE}
    path = manifest_path(out)
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")
    return path
