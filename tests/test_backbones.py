"""Trunks: torchvision-compatible names and sizes, pretrained loading, memory-efficient DenseNet."""

from __future__ import annotations

import re

import pytest
import torch

import gsctl.model.backbones as backbones
from gsctl.model.backbones import (
    TRUNK_NAMES,
    PretrainedError,
    build_trunk,
    dense_lite,
    densenet121,
    load_pretrained,
    res_lite,
    resnet101,
)

DENSENET121_PARAMS = 6_953_856
RESNET101_PARAMS = 42_500_160


pytestmark = pytest.mark.usefixtures("one_thread")


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def randomize(module: torch.nn.Module, seed: int) -> None:
    """Give every parameter and batch-norm buffer distinctive values."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for tensor in module.state_dict().values():
            if tensor.is_floating_point():
                tensor.copy_(torch.rand(tensor.shape, generator=g) + 0.5)
            else:
                tensor.fill_(seed)


def assert_same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key


def test_densenet121_parameter_count_and_names() -> None:
    trunk = densenet121()
    assert n_params(trunk) == DENSENET121_PARAMS
    keys = set(trunk.state_dict())
    for key in (
        "conv0.weight",
        "norm0.running_mean",
        "denseblock1.denselayer1.norm1.weight",
        "denseblock1.denselayer6.conv2.weight",
        "denseblock3.denselayer24.norm2.num_batches_tracked",
        "transition1.norm.weight",
        "transition3.conv.weight",
        "denseblock4.denselayer16.conv1.weight",
        "norm5.running_var",
    ):
        assert key in keys, key
    assert not any(k.startswith(("classifier", "features")) for k in keys)
    assert trunk.state_dict()["denseblock4.denselayer16.conv1.weight"].shape == (128, 992, 1, 1)
    assert (trunk.out_channels, trunk.stride) == (1024, 32)


def test_resnet101_parameter_count_and_names() -> None:
    trunk = resnet101()
    assert n_params(trunk) == RESNET101_PARAMS
    keys = set(trunk.state_dict())
    for key in (
        "conv1.weight",
        "bn1.running_var",
        "layer1.0.downsample.0.weight",
        "layer2.0.downsample.1.running_mean",
        "layer3.22.conv3.weight",
        "layer4.2.bn3.bias",
    ):
        assert key in keys, key
    assert "layer3.23.conv1.weight" not in keys
    assert not any(k.startswith(("fc.", "avgpool")) for k in keys)
    assert (trunk.out_channels, trunk.stride) == (2048, 32)


@pytest.mark.parametrize("name", TRUNK_NAMES)
def test_trunk_output_shape_matches_out_channels_and_stride(name: str) -> None:
    trunk = build_trunk(name, width=8).eval()
    with torch.no_grad():
        y = trunk(torch.randn(2, 3, 64, 96))
    s = trunk.stride
    assert y.shape == (2, trunk.out_channels, 64 // s, 96 // s)


def test_lite_trunks_have_fine_stride_and_similar_budgets() -> None:
    for width in (4, 8, 16, 32):
        dense, res = dense_lite(width), res_lite(width)
        assert dense.stride == res.stride == 8
        ratio = n_params(res) / n_params(dense)
        assert 0.85 <= ratio <= 1.15, (width, ratio)
    assert n_params(dense_lite(16)) > 4 * n_params(dense_lite(4))


def test_build_trunk_refuses_unknown_names() -> None:
    with pytest.raises(ValueError, match="densenet121, resnet101, dense_lite, res_lite"):
        build_trunk("vgg16", 16, False)


def test_build_trunk_passes_memory_efficient_to_dense_layers() -> None:
    layers = [
        m for m in build_trunk("dense_lite", 4, True).modules() if hasattr(m, "memory_efficient")
    ]
    assert layers and all(m.memory_efficient for m in layers)


# --- pretrained loading ------------------------------------------------------------------------


def test_densenet121_state_round_trips(tmp_path) -> None:
    source, target = densenet121(), densenet121()
    randomize(source, 3)
    path = tmp_path / "densenet.pt"
    torch.save(source.state_dict(), path)
    load_pretrained(target, path)
    assert_same_state(source, target)


def old_style_densenet_file(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The published ImageNet file's layout: features. prefix, norm.1 names, classifier."""
    old = {}
    for key, value in state.items():
        if key.endswith("num_batches_tracked"):
            continue
        key = re.sub(r"(denselayer\d+\.)(norm|conv)([12])\.", r"\1\2.\3.", key)
        old["features." + key] = value
    old["classifier.weight"] = torch.zeros(1000, 1024)
    old["classifier.bias"] = torch.zeros(1000)
    return old


def test_densenet121_loads_the_published_file_layout(tmp_path) -> None:
    source, target = densenet121(), densenet121()
    randomize(source, 4)
    old = old_style_densenet_file(source.state_dict())
    assert "features.denseblock2.denselayer3.norm.1.weight" in old
    assert "features.denseblock2.denselayer3.conv.2.weight" in old
    path = tmp_path / "densenet121-a639ec97.pth"
    torch.save(old, path)
    load_pretrained(target, path)
    own = target.state_dict()
    for key, value in source.state_dict().items():
        if key.endswith("num_batches_tracked"):
            assert own[key].item() == 0, key
        else:
            assert torch.equal(own[key], value), key


def test_resnet101_state_round_trips_ignoring_fc(tmp_path) -> None:
    source, target = resnet101(), resnet101()
    randomize(source, 5)
    state = {k: v for k, v in source.state_dict().items() if not k.endswith("num_batches_tracked")}
    state["fc.weight"] = torch.zeros(1000, 2048)
    state["fc.bias"] = torch.zeros(1000)
    path = tmp_path / "resnet101.pth"
    torch.save(state, path)
    load_pretrained(target, path)
    own = target.state_dict()
    for key, value in state.items():
        if not key.startswith("fc."):
            assert torch.equal(own[key], value), key


def test_wrong_shape_is_refused_naming_key_and_file(tmp_path) -> None:
    state = densenet121().state_dict()
    state["denseblock2.denselayer3.conv1.weight"] = torch.zeros(7, 7, 1, 1)
    path = tmp_path / "bad.pt"
    torch.save(state, path)
    target = densenet121()
    before = target.state_dict()["conv0.weight"].clone()
    with pytest.raises(PretrainedError, match=r"bad\.pt.*denseblock2\.denselayer3\.conv1\.weight"):
        load_pretrained(target, path)
    assert torch.equal(target.state_dict()["conv0.weight"], before), "partial load"


def test_missing_key_is_refused_naming_it(tmp_path) -> None:
    state = densenet121().state_dict()
    del state["norm5.weight"]
    path = tmp_path / "partial.pt"
    torch.save(state, path)
    with pytest.raises(PretrainedError, match=r"partial\.pt.*norm5\.weight"):
        load_pretrained(densenet121(), path)


def test_a_resnet_file_does_not_load_into_a_densenet(tmp_path) -> None:
    path = tmp_path / "resnet_lite.pt"
    torch.save(res_lite(4).state_dict(), path)
    with pytest.raises(PretrainedError, match="missing key 'conv0.weight'"):
        load_pretrained(dense_lite(4), path)


def test_unreadable_files_are_refused_naming_them(tmp_path) -> None:
    missing = tmp_path / "nowhere.pt"
    with pytest.raises(PretrainedError, match="nowhere.pt"):
        load_pretrained(dense_lite(4), missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(PretrainedError, match="garbage.pt"):
        load_pretrained(dense_lite(4), garbage)
    not_a_state = tmp_path / "list.pt"
    torch.save([1, 2, 3], not_a_state)
    with pytest.raises(PretrainedError, match="list.pt"):
        load_pretrained(dense_lite(4), not_a_state)


# --- memory-efficient DenseNet -----------------------------------------------------------------


def run_train_step(trunk: torch.nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.clone().requires_grad_(True)
    y = trunk(x)
    (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
    return y.detach(), x.grad


def test_memory_efficient_densenet121_matches_standard() -> None:
    torch.manual_seed(0)
    standard = densenet121(memory_efficient=False)
    efficient = densenet121(memory_efficient=True)
    efficient.load_state_dict(standard.state_dict())
    x = torch.randn(1, 3, 64, 64)
    standard.train()
    efficient.train()
    y_std, gx_std = run_train_step(standard, x)
    y_eff, gx_eff = run_train_step(efficient, x)
    torch.testing.assert_close(y_eff, y_std, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(gx_eff, gx_std, atol=1e-5, rtol=1e-5)
    params_std = dict(standard.named_parameters())
    for name, p in efficient.named_parameters():
        torch.testing.assert_close(p.grad, params_std[name].grad, atol=1e-5, rtol=1e-4, msg=name)
    # The backward-time recomputation must not update the running statistics again.
    buffers_std = dict(standard.named_buffers())
    for name, b in efficient.named_buffers():
        torch.testing.assert_close(b, buffers_std[name], atol=1e-6, rtol=1e-6, msg=name)
    standard.eval()
    efficient.eval()
    with torch.no_grad():
        torch.testing.assert_close(efficient(x), standard(x), atol=1e-5, rtol=1e-5)


def test_memory_efficient_checkpoints_only_when_gradients_are_needed(monkeypatch) -> None:
    calls = []
    real = backbones.checkpoint

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(backbones, "checkpoint", counting)
    trunk = dense_lite(4, memory_efficient=True)
    x = torch.randn(1, 3, 32, 32)
    with torch.no_grad():
        trunk(x)
    assert not calls
    trunk(x).sum().backward()
    assert len(calls) == sum(backbones.LITE_BLOCKS)
    calls.clear()
    dense_lite(4, memory_efficient=False)(x).sum().backward()
    assert not calls
