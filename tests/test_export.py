"""`gsctl export`: parity of the exported model with PyTorch, the manifest, refused inputs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from gsctl.core.actions import pixel_to_xy
from gsctl.core.config import ACTION_NAMES
from gsctl.core.presets import smoke
from gsctl.model.qnet import QNetwork, argmax_action
from gsctl.tools.export import (
    ONNX_EXTRA_HINT,
    ExportError,
    export_checkpoint,
    manifest_path,
    run_onnx,
    sample_heightmaps,
)
from gsctl.train.checkpoints import CheckpointError, load_learned

TOLERANCE = 1e-4


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory, write_checkpoint) -> Path:
    """A smoke-preset checkpoint with random (untrained) weights and moved BN statistics."""
    config = smoke()
    torch.manual_seed(3)
    qnet = QNetwork(config.model, config.workspace.pixels)
    # Non-trivial running statistics, so eval-mode batch norm is not the identity.
    qnet.train()
    color, height = sample_heightmaps(config.workspace.pixels, seed=5)
    with torch.no_grad():
        qnet(*qnet.preprocess(color, height))
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "smoke.pt", config, qnet)


@pytest.fixture(scope="module")
def exported(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The smoke checkpoint exported to TorchScript once: (model file, manifest file)."""
    out = tmp_path_factory.mktemp("export") / "model.ts"
    return out, export_checkpoint(checkpoint, "torchscript", out)


def with_hole(color: np.ndarray, height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The heightmaps with a NaN hole in the heights (the export must handle missing depth)."""
    height = height.copy()
    height[0, :3] = np.nan
    return color, height


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
def test_torchscript_matches_pytorch(
    checkpoint: Path, exported: tuple[Path, Path], heightmaps
) -> None:
    out, written = exported
    assert written == manifest_path(out) and written.is_file() and out.is_file()
    _, qnet = load_learned(str(checkpoint))
    model = torch.jit.load(str(out))
    pixels = smoke().workspace.pixels
    for seed in (11, 12):
        color, height = with_hole(*heightmaps(pixels, seed))
        expected = qnet.q_maps(color, height)
        with torch.inference_mode():
            got = model(torch.from_numpy(color), torch.from_numpy(height)).numpy()
        assert got.dtype == np.float32 and got.shape == expected.shape
        assert np.max(np.abs(got - expected)) < TOLERANCE
        assert argmax_action(got)[:4] == argmax_action(expected)[:4]
    # Not a constant network: different inputs give different maps.
    assert np.max(np.abs(got - qnet.q_maps(*with_hole(*heightmaps(pixels, 14))))) > TOLERANCE


def test_manifest_describes_the_model(exported: tuple[Path, Path]) -> None:
    data = json.loads(exported[1].read_text())
    config = smoke()
    ws, rotations = config.workspace, config.model.rotations
    assert data["preset"] == "smoke" and data["model_format"] == "torchscript"
    assert data["model_file"] == "model.ts"
    assert data["heightmap"] == {"pixels": ws.pixels, "pixel_size_m": ws.pixel_size}
    assert data["workspace"]["size_m"] == ws.size_m
    assert data["workspace"]["origin_world_m"] == list(ws.origin_world)
    assert data["rotation_angles_deg"] == [i * 360.0 / rotations for i in range(rotations)]
    assert data["actions"] == list(ACTION_NAMES)
    assert data["output"]["layout"] == "(action, rotation, row, col)"
    assert data["output"]["shape"] == [3, rotations, ws.pixels, ws.pixels]
    names = [(i["name"], i["dtype"], i["shape"]) for i in data["inputs"]]
    assert names == [
        ("color", "uint8", [ws.pixels, ws.pixels, 3]),
        ("height", "float32", [ws.pixels, ws.pixels]),
    ]
    norm = data["normalisation"]
    assert norm["color_mean"] == list(config.model.color_mean)
    assert norm["color_std"] == list(config.model.color_std)
    assert norm["height_mean_m"] == config.model.height_mean
    assert norm["height_std_m"] == config.model.height_std
    assert data["export_check"]["max_abs_diff"] <= TOLERANCE
    # The written formula is the one the simulator uses.
    size, px = data["workspace"]["size_m"], data["heightmap"]["pixel_size_m"]
    for row, col in ((0, 0), (5, 17), (ws.pixels - 1, 2)):
        x = eval(
            data["pixel_to_workspace"]["x_m"], {"size_m": size, "col": col, "pixel_size_m": px}
        )
        y = eval(
            data["pixel_to_workspace"]["y_m"], {"size_m": size, "row": row, "pixel_size_m": px}
        )
        assert (x, y) == pytest.approx(pixel_to_xy(row, col, ws))


def test_onnx_matches_pytorch(checkpoint: Path, tmp_path: Path, heightmaps) -> None:
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    out = tmp_path / "model.onnx"
    export_checkpoint(checkpoint, "onnx", out)
    _, qnet = load_learned(str(checkpoint))
    color, height = with_hole(*heightmaps(smoke().workspace.pixels, 21))
    expected = qnet.q_maps(color, height)
    got = run_onnx(out, color, height)
    assert np.max(np.abs(got - expected)) < TOLERANCE
    assert argmax_action(got)[:4] == argmax_action(expected)[:4]


def test_onnx_without_the_extra_is_refused(
    checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    out = tmp_path / "model.onnx"
    with pytest.raises(ExportError) as info:
        export_checkpoint(checkpoint, "onnx", out)
    assert str(info.value) == ONNX_EXTRA_HINT
    assert not out.exists() and not manifest_path(out).exists()


def test_non_checkpoints_are_refused(tmp_path: Path) -> None:
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint\n")
    foreign = tmp_path / "weights.pt"
    torch.save({"conv.weight": torch.zeros(2)}, foreign)
    for path, expected in (
        (text, "not a readable checkpoint"),
        (foreign, "not a gsctl checkpoint"),
    ):
        out = tmp_path / f"{path.stem}.ts"
        with pytest.raises(CheckpointError) as info:
            export_checkpoint(path, "torchscript", out)
        message = str(info.value)
        assert expected in message and str(path) in message and "\n" not in message
        assert not out.exists() and not manifest_path(out).exists()
    with pytest.raises(CheckpointError, match="not found"):
        export_checkpoint(tmp_path / "missing.pt", "torchscript", tmp_path / "m.ts")


def test_bad_format_and_folder_output(checkpoint: Path, tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="unknown format"):
        export_checkpoint(checkpoint, "tflite", tmp_path / "m.tflite")
    with pytest.raises(ExportError, match="is a folder"):
        export_checkpoint(checkpoint, "torchscript", tmp_path)


def test_cli_reports_a_foreign_file_in_one_line(tmp_path: Path) -> None:
    from gsctl.cli import app

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00\x01 definitely not a pickle")
    args = ["export", "--checkpoint", str(junk), "--format", "torchscript"]
    result = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "m.ts")])
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "not a readable checkpoint" in lines[0]
