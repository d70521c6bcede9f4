"""Q-network: rotation convention, shapes, batching, executed-FCN gradients, pretrained, bf16."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from gsctl.core.config import ModelConfig, rotation_yaw_rad
from gsctl.core.presets import lite, paper, smoke
from gsctl.model.backbones import dense_lite, set_bn_folding
from gsctl.model.fcn import ActionFCN
from gsctl.model.qnet import QNetwork, _padded_size, argmax_action

pytestmark = pytest.mark.usefixtures("one_thread")


def small_model(**changes) -> ModelConfig:
    return dataclasses.replace(smoke().model, **changes)


def image_with_pixel(pixels: int, row: int, col: int) -> torch.Tensor:
    image = torch.zeros(1, 1, pixels, pixels)
    image[0, 0, row, col] = 1.0
    return image


def peak(image: torch.Tensor) -> tuple[int, int]:
    flat = int(torch.argmax(image.reshape(-1)))
    return divmod(flat, image.shape[-1])


# --- rotation convention -----------------------------------------------------------------------


@pytest.mark.parametrize("pixels", [40, 41])
@pytest.mark.parametrize("rotations", [4, 8, 16])
def test_a_pixel_rotated_in_and_out_returns_to_its_place(rotations: int, pixels: int) -> None:
    net = QNetwork(small_model(rotations=rotations), pixels)
    for row, col in [(3, 5), (20, 20), (37, 12), (10, 33), (0, pixels - 1)]:
        image = image_with_pixel(pixels, row, col)
        for i in range(rotations):
            angle = net.yaws[i : i + 1]
            padded = net._rotate_in(image, angle)
            assert padded.shape[-1] == net.padded
            # Bilinear sampling spreads the pixel over at most four neighbours.
            assert padded.max() > 0.2, "the pixel fell off the padded square"
            back = net._rotate_out(padded, angle)
            assert back.shape[-2:] == (pixels, pixels)
            r, c = peak(back)
            assert abs(r - row) <= 1 and abs(c - col) <= 1, (i, (row, col), (r, c))


@pytest.mark.parametrize("pixels", [48, 49])
@pytest.mark.parametrize("rotations", [8, 16])
def test_rotation_i_turns_world_yaw_i_onto_the_plus_col_axis(rotations: int, pixels: int) -> None:
    distance = 14
    net = QNetwork(small_model(rotations=rotations), pixels)
    centre = pixels / 2.0  # continuous coordinate of the heightmap centre (pixel k spans k..k+1)
    centre_padded = net.pad_before + centre
    for i in range(rotations):
        theta = rotation_yaw_rad(i, rotations)
        # Workspace direction (cos, sin) in (x, y) = (col, row).
        col = math.floor(centre + distance * math.cos(theta))
        row = math.floor(centre + distance * math.sin(theta))
        rotated = net._rotate_in(image_with_pixel(pixels, row, col), net.yaws[i : i + 1])
        r, c = peak(rotated)
        offset = np.hypot(col + 0.5 - centre, row + 0.5 - centre)
        assert abs(r + 0.5 - centre_padded) <= 1.0, (i, r)
        assert abs(c + 0.5 - (centre_padded + offset)) <= 1.0, (i, c)


class LookAhead(nn.Module):
    """A stand-in FCN whose Q map at a pixel is the height `distance` pixels further along +col."""

    def __init__(self, distance: int, stride: int) -> None:
        super().__init__()
        self.distance = distance
        self.stride = stride
        self.weight = nn.Parameter(torch.ones(()))

    def forward(self, color: torch.Tensor, height: torch.Tensor) -> torch.Tensor:
        shifted = torch.roll(height, shifts=-self.distance, dims=-1)
        return shifted * self.weight


def test_q_maps_look_along_the_world_yaw_of_their_rotation() -> None:
    pixels, distance, rotations = 48, 12, 8
    net = QNetwork(small_model(rotations=rotations), pixels)
    for name in net.fcns:
        net.fcns[name] = LookAhead(distance, net.stride)
    target_row, target_col = 24, 24
    height = torch.zeros(1, 1, pixels, pixels)
    height[0, 0, target_row - 1 : target_row + 2, target_col - 1 : target_col + 2] = 1.0
    color = torch.zeros(1, 3, pixels, pixels)
    with torch.no_grad():
        q = net(color, height)
    for i in range(rotations):
        theta = rotation_yaw_rad(i, rotations)
        # The detector at p fires when the object lies `distance` ahead of p along yaw theta.
        r, c = peak(q[0, 0, i])
        expected_row = target_row - distance * math.sin(theta)
        expected_col = target_col - distance * math.cos(theta)
        assert abs(r - expected_row) <= 1.5 and abs(c - expected_col) <= 1.5, (i, (r, c))


def test_padded_size_holds_the_diagonal_and_is_a_stride_multiple() -> None:
    for pixels, stride in [(32, 8), (112, 8), (224, 32), (45, 8), (7, 4)]:
        padded = _padded_size(pixels, stride)
        assert padded % stride == 0
        assert pixels * math.sqrt(2.0) < padded < pixels * math.sqrt(2.0) + 1 + stride
    assert QNetwork(lite().model, 112).padded == 160


# --- shapes ------------------------------------------------------------------------------------


def check_shapes(model: ModelConfig, pixels: int, heightmaps: Callable) -> None:
    net = QNetwork(model, pixels).eval()
    color, height = heightmaps(pixels, 0)
    q = net.q_maps(color, height)
    assert q.shape == (3, model.rotations, pixels, pixels) and q.dtype == np.float32
    assert np.isfinite(q).all()
    c, h = net.preprocess(*heightmaps(pixels, 1, batch=2))
    assert c.shape == (2, 3, pixels, pixels) and h.shape == (2, 1, pixels, pixels)
    with torch.no_grad():
        maps = net.q_at(c, h, torch.tensor([2, 0]), torch.tensor([1, model.rotations - 1]))
    assert maps.shape == (2, pixels, pixels)


def test_smoke_and_lite_shapes(heightmaps) -> None:
    for cfg in (smoke(), lite()):
        check_shapes(cfg.model, cfg.workspace.pixels, heightmaps)


def test_paper_shapes_at_a_small_pixel_count(heightmaps) -> None:
    check_shapes(dataclasses.replace(paper().model, rotations=2), 32, heightmaps)


@pytest.mark.slow
def test_paper_shapes_at_full_size(heightmaps) -> None:
    cfg = paper()
    # One dimension at a time (224 px with two rotations, all 16 rotations at 64 px): both at
    # once is a whole paper decision (9.6 s in `gsctl bench` on the Xeon) through the same code.
    check_shapes(dataclasses.replace(cfg.model, rotations=2), cfg.workspace.pixels, heightmaps)
    check_shapes(cfg.model, 64, heightmaps)
    check_shapes(dataclasses.replace(cfg.model, backbone="resnet101", rotations=2), 64, heightmaps)


def test_no_depth_uses_one_trunk(heightmaps) -> None:
    with_depth = QNetwork(small_model(), 32)
    without = QNetwork(small_model(depth=False), 32).eval()
    assert without.fcn(0).depth_trunk is None
    n = sum(p.numel() for p in without.parameters())
    assert n < sum(p.numel() for p in with_depth.parameters())
    q = without.q_maps(*heightmaps(32, 2))
    assert q.shape == (3, 4, 32, 32)
    c, h = without.preprocess(*heightmaps(32, 2))
    with torch.no_grad():
        other_height = without(c, torch.randn_like(h))
    np.testing.assert_allclose(other_height[0].numpy(), q, atol=1e-5)


def test_preprocess_normalises_and_validates() -> None:
    model = small_model()
    net = QNetwork(model, 32)
    color = np.zeros((32, 32, 3), np.uint8)
    color[..., 0] = 255
    height = np.full((32, 32), 0.04, np.float32)
    height[0, 0] = np.nan
    c, h = net.preprocess(color, height)
    assert c.dtype == torch.float32 and c.device == net.device
    expected_red = (1.0 - model.color_mean[0]) / model.color_std[0]
    expected_green = (0.0 - model.color_mean[1]) / model.color_std[1]
    assert torch.allclose(c[0, 0], torch.full((32, 32), expected_red))
    assert torch.allclose(c[0, 1], torch.full((32, 32), expected_green))
    expected_h = (0.04 - model.height_mean) / model.height_std
    assert h[0, 0, 5, 5].item() == pytest.approx(expected_h)
    assert h[0, 0, 0, 0].item() == pytest.approx(-model.height_mean / model.height_std)
    with pytest.raises(ValueError, match="uint8"):
        net.preprocess(color.astype(np.float32), height)
    with pytest.raises(ValueError, match="H = W = 32"):
        net.preprocess(np.zeros((16, 16, 3), np.uint8), np.zeros((16, 16), np.float32))
    with pytest.raises(ValueError, match="height"):
        net.preprocess(color, height[:8])


# --- forward passes ----------------------------------------------------------------------------


def test_argmax_action_equals_brute_force() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=(3, 4, 7, 9)).astype(np.float32)
        best = (-np.inf, None)
        for k in range(3):
            for r in range(4):
                for y in range(7):
                    for x in range(9):
                        if q[k, r, y, x] > best[0]:
                            best = (q[k, r, y, x], (k, r, y, x))
        kind, rot, row, col, value = argmax_action(q)
        assert (kind, rot, row, col) == best[1]
        assert value == pytest.approx(float(best[0]))
    q[1, 2, 3, 4] = np.nan
    q[0, 0, 0, 0] = 100.0
    assert argmax_action(q)[:4] == (0, 0, 0, 0)
    with pytest.raises(ValueError):
        argmax_action(np.full((3, 1, 2, 2), np.nan))
    with pytest.raises(ValueError):
        argmax_action(np.zeros((3, 2, 2)))


def test_forward_equals_the_per_rotation_loop(heightmaps) -> None:
    torch.manual_seed(0)
    net = QNetwork(small_model(rotations=8), 32).eval()
    c, h = net.preprocess(*heightmaps(32, 3, batch=2))
    with torch.no_grad():
        batched = net(c, h)
        looped = net.rotation_batch_loop(c, h)
    assert batched.shape == looped.shape == (2, 3, 8, 32, 32)
    torch.testing.assert_close(batched, looped, atol=1e-4, rtol=1e-4)
    assert not torch.allclose(batched[:, 0], batched[:, 1]), "FCNs must have separate weights"


def test_q_at_equals_the_forward_maps_it_selects(heightmaps) -> None:
    torch.manual_seed(1)
    net = QNetwork(small_model(rotations=4), 32).eval()
    c, h = net.preprocess(*heightmaps(32, 4, batch=3))
    kinds, rotations = torch.tensor([2, 0, 2]), torch.tensor([1, 3, 0])
    with torch.no_grad():
        full = net(c, h)
        selected = net.q_at(c, h, kinds, rotations)
    for b in range(3):
        torch.testing.assert_close(selected[b], full[b, kinds[b], rotations[b]])
    with pytest.raises(ValueError, match="rotations"):
        net.q_at(c, h, kinds, torch.tensor([0, 4, 0]))
    with pytest.raises(ValueError, match="kinds"):
        net.q_at(c, h, torch.tensor([0, 3, 0]), rotations)


@pytest.mark.parametrize("memory_efficient", [False, True])
def test_gradient_reaches_only_the_executed_fcn(memory_efficient: bool, heightmaps) -> None:
    net = QNetwork(small_model(memory_efficient=memory_efficient), 32).train()
    c, h = net.preprocess(*heightmaps(32, 5))
    q = net.q_at(c, h, torch.tensor([1]), torch.tensor([2]))
    F.smooth_l1_loss(q[:, 10, 20], torch.tensor([0.5])).backward()
    grads = {name: [p.grad for p in fcn.parameters()] for name, fcn in net.fcns.items()}
    assert all(g is None for g in grads["grasp"])
    assert all(g is None for g in grads["right_slide"])
    assert sum(float(g.abs().sum()) for g in grads["left_slide"] if g is not None) > 0
    trunk = net.fcns["left_slide"].depth_trunk
    assert all(p.grad is not None for p in trunk.parameters())


def test_full_forward_gradient_at_one_map_stays_in_its_fcn(heightmaps) -> None:
    net = QNetwork(small_model(), 32).train()
    c, h = net.preprocess(*heightmaps(32, 6))
    q = net(c, h)
    q[0, 2, 3, 16, 16].backward()
    for name in ("grasp", "left_slide"):
        for p in net.fcns[name].parameters():
            assert p.grad is None or not p.grad.any()
    assert any(p.grad is not None and p.grad.any() for p in net.fcns["right_slide"].parameters())


def test_memory_efficient_q_at_matches_standard(heightmaps) -> None:
    torch.manual_seed(2)
    standard = QNetwork(small_model(memory_efficient=False), 32).train()
    efficient = QNetwork(small_model(memory_efficient=True), 32).train()
    efficient.load_state_dict(standard.state_dict())
    c, h = standard.preprocess(*heightmaps(32, 7, batch=2))
    kinds, rotations = torch.tensor([0, 0]), torch.tensor([1, 2])
    for net in (standard, efficient):
        net.q_at(c, h, kinds, rotations)[:, 8:24, 8:24].sum().backward()
    compared = 0
    for (name, a), (_, b) in zip(
        standard.named_parameters(), efficient.named_parameters(), strict=True
    ):
        assert (a.grad is None) == (b.grad is None), name
        if a.grad is not None:
            torch.testing.assert_close(b.grad, a.grad, atol=1e-5, rtol=1e-4, msg=name)
            compared += 1
    # The grasp FCN was trained on: every one of its parameters has a gradient to compare.
    assert compared >= len(list(standard.fcns["grasp"].parameters()))


def test_q_maps_is_inference_only_and_keeps_the_mode(heightmaps) -> None:
    net = QNetwork(small_model(), 32).eval()
    color, height = heightmaps(32, 8)
    first = net.q_maps(color, height)
    np.testing.assert_array_equal(first, net.q_maps(color, height))
    assert not net.training
    batched = net.q_maps(*heightmaps(32, 8, batch=2))
    assert batched.shape == (2, 3, 4, 32, 32)
    np.testing.assert_allclose(batched[0], first, atol=1e-5)


def test_bf16_autocast_runs_the_same_network(heightmaps) -> None:
    """bf16 is off in every preset: it moved lite Q maps by more than 1e-2 (see ModelConfig.bf16).

    With the option on, q_maps still returns float32 maps strongly correlated with fp32.
    """
    assert not any(cfg.model.bf16 for cfg in (paper(), lite(), smoke()))
    torch.manual_seed(3)
    fp32 = QNetwork(small_model(width=8), 32).eval()
    bf16 = QNetwork(small_model(width=8, bf16=True), 32).eval()
    bf16.load_state_dict(fp32.state_dict())
    color, height = heightmaps(32, 9)
    a, b = fp32.q_maps(color, height), bf16.q_maps(color, height)
    assert b.dtype == np.float32 and b.shape == a.shape
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.95


def test_channels_last_does_not_change_the_maps(heightmaps) -> None:
    torch.manual_seed(4)
    a = QNetwork(small_model(channels_last=False), 32).eval()
    b = QNetwork(small_model(channels_last=True), 32).eval()
    b.load_state_dict(a.state_dict())
    color, height = heightmaps(32, 10)
    np.testing.assert_allclose(b.q_maps(color, height), a.q_maps(color, height), atol=1e-4)


def test_pretrained_file_loads_into_every_trunk(tmp_path) -> None:
    model = small_model()
    source = dense_lite(model.width)
    with torch.no_grad():
        for p in source.parameters():
            p.uniform_(-1, 1)
    path = tmp_path / "trunk.pt"
    torch.save({"features." + k: v for k, v in source.state_dict().items()}, path)
    net = QNetwork(model, 32)
    net.load_pretrained(path)
    reference = source.state_dict()
    for fcn in net.fcns.values():
        assert isinstance(fcn, ActionFCN) and len(fcn.trunks()) == 2
        for trunk in fcn.trunks():
            for key, value in trunk.state_dict().items():
                assert torch.equal(value, reference[key]), key


@pytest.mark.parametrize("backbone", ["dense_lite", "res_lite"])
def test_folded_batch_norm_gives_the_same_maps_and_action(backbone: str, heightmaps) -> None:
    torch.manual_seed(6)
    net = QNetwork(small_model(backbone=backbone, width=8), 32)
    net.train()
    with torch.no_grad():  # running statistics away from the identity
        for seed in range(3):
            net(*net.preprocess(*heightmaps(32, 20 + seed, batch=2)))
    net.eval()
    for seed in range(4):
        color, height = heightmaps(32, 30 + seed)
        set_bn_folding(net, True)
        folded = net.q_maps(color, height)
        set_bn_folding(net, False)
        plain = net.q_maps(color, height)
        scale = float(np.abs(plain).max())
        np.testing.assert_allclose(folded, plain, rtol=1e-5, atol=1e-5 * scale)
        assert argmax_action(folded)[:4] == argmax_action(plain)[:4]


def test_folding_leaves_training_mode_alone(heightmaps) -> None:
    torch.manual_seed(7)
    a = QNetwork(small_model(fold_bn=True), 32).train()
    b = QNetwork(small_model(fold_bn=False), 32).train()
    b.load_state_dict(a.state_dict())
    inputs = a.preprocess(*heightmaps(32, 40, batch=2))
    torch.testing.assert_close(a(*inputs), b(*inputs))
    for name, value in a.state_dict().items():  # same running-statistics updates
        torch.testing.assert_close(value, b.state_dict()[name], msg=name)
