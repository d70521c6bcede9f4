"""`gsctl pretrain` and `--pretrained`: the written trunk file loads into the Q-network,
outputs are never overwritten unasked, and a file that does not fit is one error line.

The fast tests replace the rendering (PyBullet) with synthetic samples; the slow ones
render in the work cell.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error
from typer.testing import CliRunner

import gsctl.train.pretrain as pretrain_module
from gsctl.cli import app
from gsctl.core.presets import lite, smoke
from gsctl.model.backbones import PretrainedError, build_trunk
from gsctl.model.qnet import QNetwork
from gsctl.sim.pretrain_data import SPLITS, PretrainSamples
from gsctl.train.pretrain import PRETRAIN_BACKBONES, PretrainError, card_path, run_pretrain

runner = CliRunner()

pytestmark = pytest.mark.usefixtures("one_thread")


def synthetic(count: int, pixels: int, seed: int) -> PretrainSamples:
    """Random heightmaps with labels of the right types (no simulation)."""
    rng = np.random.default_rng(seed)
    height = rng.uniform(0.0, 0.1, (count, pixels, pixels)).astype(np.float32)
    return PretrainSamples(
        color=rng.integers(0, 256, (count, pixels, pixels, 3), dtype=np.uint8),
        height=height,
        shape=np.arange(count, dtype=np.int64) % 10,
        object_height=height.max(axis=(1, 2)),
    )


@pytest.fixture
def no_rendering(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Synthetic samples in place of the work cell's; returns the splits asked for."""
    asked: list[str] = []

    def render(config, count, seed, split, progress=None):  # noqa: ANN001, ANN202
        asked.append(split)
        return synthetic(count, config.workspace.pixels, seed + 100 * SPLITS[split])

    monkeypatch.setattr(pretrain_module, "render_samples", render)
    return asked


@pytest.mark.parametrize("backbone", PRETRAIN_BACKBONES)
def test_the_written_file_loads_into_every_trunk_of_a_lite_qnetwork(
    tmp_path: Path, no_rendering: list[str], backbone: str
) -> None:
    out = tmp_path / f"pretrained-{backbone}.pt"
    card = run_pretrain(backbone, out, "lite", samples=6, heldout=3, epochs=1, command="gsctl x")
    assert no_rendering == ["train", "heldout"]
    written = torch.load(out, map_location="cpu", weights_only=True)
    assert set(written) == set(build_trunk(backbone, lite().model.width).state_dict())
    model = replace(lite().model, backbone=backbone)
    net = QNetwork(model, lite().workspace.pixels)
    net.load_pretrained(out)  # the loader `--pretrained PATH` uses
    for fcn in net.fcns.values():
        assert len(fcn.trunks()) == 2
        for trunk in fcn.trunks():
            for key, value in trunk.state_dict().items():
                assert torch.equal(value, written[key]), key
    info = json.loads(card.read_text())
    assert card == card_path(out) == out.with_suffix(".json")
    assert info["backbone"] == backbone and info["width"] == 16 and info["file"] == out.name
    assert (info["samples"], info["heldout"], info["epochs"], info["seed"]) == (6, 3, 1, 0)
    assert info["command"] == "gsctl x" and "classify the shape" in info["task"]
    assert 0.0 <= info["heldout_accuracy"] <= 1.0 and info["heldout_height_mae_mm"] >= 0.0
    assert set(info["heldout_per_shape_accuracy"]) >= {"cube", "t_block"}
    assert info["parameters"] == sum(p.numel() for p in build_trunk(backbone, 16).parameters())


def test_a_file_of_the_other_trunk_family_is_refused_naming_the_key(
    tmp_path: Path, no_rendering: list[str]
) -> None:
    out = tmp_path / "res.pt"
    run_pretrain("res_lite", out, "lite", samples=2, heldout=2, epochs=1)
    net = QNetwork(replace(lite().model, backbone="dense_lite"), lite().workspace.pixels)
    with pytest.raises(PretrainedError, match=r"res\.pt.*dense_lite.*missing key 'conv0\.weight'"):
        net.load_pretrained(out)


def test_an_existing_output_asks_for_force(tmp_path: Path, no_rendering: list[str]) -> None:
    out = tmp_path / "trunk.pt"
    run_pretrain("res_lite", out, "smoke", samples=2, heldout=2, epochs=1, seed=1)
    first = out.read_bytes()
    with pytest.raises(PretrainError, match="--force"):
        run_pretrain("res_lite", out, "smoke", samples=2, heldout=2, epochs=1, seed=2)
    assert out.read_bytes() == first
    assert json.loads(card_path(out).read_text())["seed"] == 1
    run_pretrain("res_lite", out, "smoke", samples=2, heldout=2, epochs=1, seed=2, force=True)
    assert json.loads(card_path(out).read_text())["seed"] == 2
    # A card alone is an output too.
    out.unlink()
    with pytest.raises(PretrainError, match=r"trunk\.json"):
        run_pretrain("res_lite", out, "smoke", samples=2, heldout=2, epochs=1)
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["trunk.json"]  # no temporary file left


def test_cli_refusals_are_one_line(tmp_path: Path, no_rendering: list[str]) -> None:
    out = tmp_path / "t.pt"
    out.write_bytes(b"x")
    result = runner.invoke(app, ["pretrain", "--backbone", "res_lite", "--out", str(out)])
    assert_one_line_error(result, "t.pt", "--force")
    assert out.read_bytes() == b"x"
    result = runner.invoke(app, ["pretrain", "--backbone", "densenet121", "--out", str(out)])
    assert_one_line_error(result, "--backbone", "dense_lite and res_lite")
    assert no_rendering == []


def test_rendered_samples_are_kept_and_reused(
    tmp_path: Path, no_rendering: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    data = tmp_path / "samples.npz"
    run_pretrain("res_lite", tmp_path / "a.pt", "smoke", samples=3, heldout=2, epochs=1, data=data)
    assert data.is_file() and no_rendering == ["train", "heldout"]

    def refuse(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise AssertionError("rendered again")

    monkeypatch.setattr(pretrain_module, "render_samples", refuse)
    run_pretrain("res_lite", tmp_path / "b.pt", "smoke", samples=3, heldout=2, epochs=1, data=data)
    a = torch.load(tmp_path / "a.pt", weights_only=True)
    b = torch.load(tmp_path / "b.pt", weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)  # same data, same seed: same trunk
    with pytest.raises(PretrainError, match=r"other settings \(samples\)"):
        run_pretrain("res_lite", tmp_path / "c.pt", "smoke", samples=4, heldout=2, data=data)


# --- --pretrained files that do not fit ----------------------------------------------------------


def test_train_with_a_file_of_another_trunk_is_one_line(tmp_path: Path, write_trunk) -> None:  # noqa: ANN001
    # smoke trains dense_lite at width 4; a res_lite file names dense_lite's first key.
    path = write_trunk(tmp_path / "res.pt", "res_lite", smoke().model.width)
    run = tmp_path / "run"
    result = runner.invoke(
        app, ["train", "--preset", "smoke", "--pretrained", str(path), "--run-dir", str(run)]
    )
    assert_one_line_error(result, "res.pt", "missing key 'conv0.weight'", "dense_lite")
    assert not run.exists()


def test_train_with_an_unexpected_key_is_one_line(tmp_path: Path, write_trunk) -> None:  # noqa: ANN001
    extra = {"denseblock2.denselayer99.conv1.weight": torch.zeros(1)}
    path = write_trunk(tmp_path / "deeper.pt", "dense_lite", smoke().model.width, extra=extra)
    run = tmp_path / "run"
    result = runner.invoke(
        app, ["train", "--preset", "smoke", "--pretrained", str(path), "--run-dir", str(run)]
    )
    assert_one_line_error(
        result, "deeper.pt", "unexpected key 'denseblock2.denselayer99.conv1.weight'"
    )
    assert not run.exists()


def test_published_classifier_keys_are_still_ignored(tmp_path: Path, write_trunk) -> None:  # noqa: ANN001
    extra = {"classifier.weight": torch.zeros(10, 4), "classifier.bias": torch.zeros(10)}
    path = write_trunk(tmp_path / "with-head.pt", "dense_lite", 4, extra=extra)
    net = QNetwork(smoke().model, smoke().workspace.pixels)
    net.load_pretrained(path)
    expected = torch.load(path, weights_only=True)["conv0.weight"]
    assert torch.equal(net.fcns["grasp"].color_trunk.conv0.weight, expected)


# --- rendering in the work cell ------------------------------------------------------------------


@pytest.mark.slow
def test_rendered_samples_are_labelled_with_what_the_sensor_sees() -> None:
    from gsctl.sim.pretrain_data import render_samples

    config = lite()
    done: list[int] = []
    first = render_samples(config, 5, 3, "train", done.append)
    assert done == [1, 2, 3, 4, 5]
    pixels = config.workspace.pixels
    assert first.color.shape == (5, pixels, pixels, 3) and first.color.dtype == np.uint8
    assert first.height.shape == (5, pixels, pixels) and first.height.dtype == np.float32
    assert first.shape.dtype == np.int64 and ((first.shape >= 0) & (first.shape < 10)).all()
    # The label is the simulator's, the input the sensor's: they agree on the height.
    assert np.all(np.abs(first.height.max(axis=(1, 2)) - first.object_height) < 0.005)
    assert np.all((first.object_height > 0.02) & (first.object_height < 0.11))
    again = render_samples(config, 3, 3, "train")
    np.testing.assert_array_equal(again.shape, first.shape[:3])
    np.testing.assert_array_equal(again.color, first.color[:3])
    np.testing.assert_allclose(again.object_height, first.object_height[:3], atol=1e-6)
    other = render_samples(config, 3, 3, "heldout")
    assert not np.array_equal(other.color, first.color[:3])


@pytest.mark.slow
def test_gsctl_pretrain_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "dense.pt"
    args = ["pretrain", "--preset", "smoke", "--backbone", "dense_lite", "--out", str(out)]
    result = runner.invoke(app, [*args, "--samples", "4", "--heldout", "2", "--epochs", "1"])
    assert result.exit_code == 0, result.output
    assert "epoch 1/1" in result.output
    info = json.loads(card_path(out).read_text())
    assert info["preset"] == "smoke" and info["command"].startswith("gsctl ")
    QNetwork(smoke().model, smoke().workspace.pixels).load_pretrained(out)
