"""Feature trunks: DenseNet-121 (optionally memory-efficient), ResNet-101 and two small CPU trunks.

The paper-size trunks use torchvision's parameter names exactly (DenseNet-121's
`features` part; ResNet-101 without `avgpool`/`fc`), so a published ImageNet
state dict saved to a local file loads with `load_pretrained`. Nothing here
downloads anything.

Every trunk maps an image (N, 3, H, W) to features (N, out_channels, H / stride,
W / stride) and exposes `.out_channels` and `.stride` (its total down-sampling
factor; H and W must be multiples of it).
"""

from __future__ import annotations

import re
import threading
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from contextlib import contextmanager, nullcontext
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from gsctl.core.config import BACKBONES
from gsctl.core.errors import GsctlError

TRUNK_NAMES: tuple[str, ...] = BACKBONES
"""Names accepted by `build_trunk`."""

DENSENET121_GROWTH = 32
DENSENET121_BLOCKS = (6, 12, 24, 16)
DENSENET121_INIT_FEATURES = 64
DENSENET_BN_SIZE = 4
"""Bottleneck width of a dense layer, in multiples of the growth rate."""
DENSENET_COMPRESSION = 0.5
"""Channel reduction of a transition layer."""

RESNET101_BLOCKS = (3, 4, 23, 3)
RESNET_BASE_WIDTH = 64
BOTTLENECK_EXPANSION = 4

LITE_BLOCKS = (2, 8)
"""Dense layers per block of `dense_lite`: one block at stride 4, one at stride 8."""
LITE_RES_BLOCKS = (1, 2)
"""Basic residual blocks per stage of `res_lite`: one stage at stride 4, one at stride 8."""
LITE_BN_SIZE = 4
"""Bottleneck width of a `dense_lite` layer, in multiples of the growth rate."""
LITE_STEM_MULTIPLIER = 2
"""Stem channels of the lite trunks, in multiples of `width`."""

_OLD_DENSENET_KEY = re.compile(r"(denselayer\d+\.)(norm|relu|conv)\.([12])\.")
"""Published DenseNet files name `norm1` as `norm.1` (a Sequential of old torchvision)."""
_NUM_BATCHES = "num_batches_tracked"
HEAD_PREFIXES: tuple[str, ...] = ("classifier.", "fc.")
"""Keys of the classification heads of torchvision's DenseNet (`classifier`) and ResNet
(`fc`) files: not part of a trunk, ignored when a file is loaded into one."""


class PretrainedError(GsctlError):
    """A pretrained state-dict file that cannot be loaded; the message names the file and key."""


# --- memory-efficient dense layers -------------------------------------------------------------

_recompute_state = threading.local()


@contextmanager
def _recomputing() -> Iterator[None]:
    """Marks the backward-time recomputation of a checkpointed bottleneck (per thread)."""
    previous = getattr(_recompute_state, "active", False)
    _recompute_state.active = True
    try:
        yield
    finally:
        _recompute_state.active = previous


def _recompute_contexts() -> tuple[nullcontext, object]:
    return nullcontext(), _recomputing()


# --- batch norm folded into convolutions at inference ---------------------------------------


def conv_bn(conv: nn.Conv2d, norm: nn.BatchNorm2d, x: Tensor, fold: bool = True) -> Tensor:
    """`norm(conv(x))`; folded into one convolution when `fold` and `norm` is in eval mode.

    In eval mode batch norm is a fixed per-channel affine map, so it can be applied to the
    convolution's weights (a few thousand numbers) instead of to its output (millions):
    W' = W * s and b' = beta - mu * s (+ b * s), with s = gamma / sqrt(var + eps). The
    folded weights are recomputed on every call, so they always follow training.
    """
    if not fold or norm.training:
        return norm(conv(x))
    scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
    weight = conv.weight * scale.view(-1, 1, 1, 1)
    bias = norm.bias - norm.running_mean * scale
    if conv.bias is not None:
        bias = bias + conv.bias * scale
    return F.conv2d(x, weight, bias, conv.stride, conv.padding, conv.dilation, conv.groups)


def run_folded(modules: nn.Sequential, x: Tensor, fold: bool) -> Tensor:
    """Run a Sequential, each convolution directly followed by a batch norm through `conv_bn`."""
    layers = list(modules)
    i = 0
    while i < len(layers):
        layer = layers[i]
        following = layers[i + 1] if i + 1 < len(layers) else None
        if isinstance(layer, nn.Conv2d) and isinstance(following, nn.BatchNorm2d):
            x = conv_bn(layer, following, x, fold)
            i += 2
        else:
            x = layer(x)
            i += 1
    return x


def set_bn_folding(module: nn.Module, enabled: bool) -> None:
    """Turn inference-time batch-norm folding on or off in every part of `module`."""
    for m in module.modules():
        if hasattr(m, "fold_bn"):
            m.fold_bn = enabled


class _DenseLayer(nn.Module):
    """BN-ReLU-conv1x1 (bottleneck) then BN-ReLU-conv3x3 producing `growth` new channels."""

    def __init__(
        self, in_channels: int, growth: int, bn_size: int, memory_efficient: bool, dilation: int
    ) -> None:
        super().__init__()
        inner = bn_size * growth
        self.norm1 = nn.BatchNorm2d(in_channels)
        self.relu1 = nn.ReLU(inplace=True)
        self.conv1 = nn.Conv2d(in_channels, inner, kernel_size=1, bias=False)
        self.norm2 = nn.BatchNorm2d(inner)
        self.relu2 = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(
            inner, growth, kernel_size=3, padding=dilation, dilation=dilation, bias=False
        )
        self.memory_efficient = memory_efficient
        self.fold_bn = True

    def _normed(self, *features: Tensor) -> Tensor:
        """ReLU(norm1(concatenation)), the input of the 1x1 bottleneck convolution."""
        x = torch.cat(features, 1)
        if getattr(_recompute_state, "active", False) and self.norm1.training:
            # The recomputation must not count the batch in the running statistics a
            # second time: the same batch statistics normalise it, and the update goes to
            # throw-away copies (so the same tensors are saved for backward as before).
            norm = self.norm1
            x = F.batch_norm(
                x,
                norm.running_mean.clone(),
                norm.running_var.clone(),
                norm.weight,
                norm.bias,
                True,
                norm.momentum or 0.0,
                norm.eps,
            )
        else:
            x = self.norm1(x)
        return self.relu1(x)

    def _bottleneck(self, *features: Tensor) -> Tensor:
        return self.conv1(self._normed(*features))

    def forward(self, features: list[Tensor]) -> Tensor:
        """New features (N, growth, H, W) from all previous ones (a list of (N, c_i, H, W))."""
        needs_grad = torch.is_grad_enabled() and any(f.requires_grad for f in features)
        if self.memory_efficient and needs_grad:
            # Pleiss et al. 2017: keep only the bottleneck output; the concatenation, BN and
            # ReLU (the memory that grows quadratically with depth) are recomputed in backward.
            bottleneck = checkpoint(
                self._bottleneck,
                *features,
                use_reentrant=False,
                context_fn=_recompute_contexts,
                preserve_rng_state=False,
            )
            y = self.norm2(bottleneck)
        else:
            y = conv_bn(self.conv1, self.norm2, self._normed(*features), self.fold_bn)
        return self.conv2(self.relu2(y))


class _DenseBlock(nn.ModuleDict):
    """`layers` dense layers; output is the concatenation of the input and every layer's growth."""

    def __init__(
        self,
        layers: int,
        in_channels: int,
        growth: int,
        bn_size: int,
        memory_efficient: bool,
        dilation: int = 1,
    ) -> None:
        super().__init__()
        for i in range(layers):
            self[f"denselayer{i + 1}"] = _DenseLayer(
                in_channels + i * growth, growth, bn_size, memory_efficient, dilation
            )
        self.out_channels = in_channels + layers * growth

    def forward(self, x: Tensor) -> Tensor:
        """(N, in_channels, H, W) -> (N, out_channels, H, W)."""
        features = [x]
        for layer in self.values():
            features.append(layer(features))
        return torch.cat(features, 1)


class _Transition(nn.Sequential):
    """BN-ReLU-conv1x1 channel compression, then 2x2 average pooling."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(
            OrderedDict(
                norm=nn.BatchNorm2d(in_channels),
                relu=nn.ReLU(inplace=True),
                conv=nn.Conv2d(in_channels, out_channels, kernel_size=1, bias=False),
                pool=nn.AvgPool2d(kernel_size=2, stride=2),
            )
        )


class DenseFeatures(nn.Sequential):
    """A DenseNet feature extractor: stem, dense blocks joined by transitions, final BN."""

    def __init__(
        self,
        stem: OrderedDict[str, nn.Module],
        stem_channels: int,
        stem_stride: int,
        blocks: tuple[int, ...],
        growth: int,
        bn_size: int,
        memory_efficient: bool,
        final_norm: str,
    ) -> None:
        modules = OrderedDict(stem)
        channels = stem_channels
        for i, layers in enumerate(blocks):
            block = _DenseBlock(layers, channels, growth, bn_size, memory_efficient)
            modules[f"denseblock{i + 1}"] = block
            channels = block.out_channels
            if i < len(blocks) - 1:
                reduced = int(channels * DENSENET_COMPRESSION)
                modules[f"transition{i + 1}"] = _Transition(channels, reduced)
                channels = reduced
        modules[final_norm] = nn.BatchNorm2d(channels)
        super().__init__(modules)
        self.out_channels = channels
        self.stride = stem_stride * 2 ** (len(blocks) - 1)
        self.fold_bn = True
        _init_weights(self)

    def forward(self, x: Tensor) -> Tensor:
        """(N, 3, H, W) -> (N, out_channels, H / stride, W / stride)."""
        return run_folded(self, x, self.fold_bn)


def _dense_trunk(
    stem_channels: int,
    stem_kernel: int,
    blocks: tuple[int, ...],
    growth: int,
    bn_size: int,
    memory_efficient: bool,
    final_norm: str,
) -> DenseFeatures:
    """A DenseNet trunk behind the usual stem: a stride-2 convolution of `stem_kernel`
    (padding keeps the size halved), BN, ReLU and a 3x3 stride-2 max-pool, output stride 4
    before the blocks."""
    stem = OrderedDict(
        conv0=nn.Conv2d(
            3, stem_channels, stem_kernel, stride=2, padding=stem_kernel // 2, bias=False
        ),
        norm0=nn.BatchNorm2d(stem_channels),
        relu0=nn.ReLU(inplace=True),
        pool0=nn.MaxPool2d(kernel_size=3, stride=2, padding=1),
    )
    return DenseFeatures(
        stem, stem_channels, 4, blocks, growth, bn_size, memory_efficient, final_norm
    )


def densenet121(memory_efficient: bool = False) -> DenseFeatures:
    """DenseNet-121's feature part (torchvision's `densenet121().features` names and shapes).

    Growth 32, blocks (6, 12, 24, 16), bottleneck 4 x growth, 64 initial features,
    compression 0.5, final `norm5` (no ReLU). 6,953,856 parameters.

    Args:
        memory_efficient: recompute each dense layer's concatenation, BN, ReLU and 1x1
            convolution in backward instead of storing them (only when gradients are needed).

    Returns:
        Trunk (N, 3, H, W) -> (N, 1024, H / 32, W / 32).
    """
    return _dense_trunk(
        DENSENET121_INIT_FEATURES,
        7,
        DENSENET121_BLOCKS,
        DENSENET121_GROWTH,
        DENSENET_BN_SIZE,
        memory_efficient,
        "norm5",
    )


def dense_lite(width: int = 16, memory_efficient: bool = False) -> DenseFeatures:
    """Small DenseNet-style trunk for CPUs: concatenating dense blocks, output stride 8.

    Stem: 3x3 conv stride 2 (3 -> 2 width) + BN + ReLU + 3x3 max-pool stride 2; a block of
    `LITE_BLOCKS[0]` dense layers at stride 4, a transition (compression 0.5, 2x2 pooling),
    a block of `LITE_BLOCKS[1]` dense layers at stride 8, final BN. Growth = `width`.

    Output stride 8 puts a feature every 32 mm at 4 mm pixels (half of VPG's 64 mm at the
    paper's scale); stride 4 would double each decision's cost, past the lite budget. The
    receptive field (155 pixels) covers a grasp's or a slide's whole neighbourhood.

    Args:
        width: growth rate (new channels per dense layer).
        memory_efficient: as for `densenet121`.

    Returns:
        Trunk (N, 3, H, W) -> (N, out_channels, H / 8, W / 8).
    """
    return _dense_trunk(
        LITE_STEM_MULTIPLIER * width,
        3,
        LITE_BLOCKS,
        width,
        LITE_BN_SIZE,
        memory_efficient,
        "norm_out",
    )


# --- residual networks -------------------------------------------------------------------------


def _downsample(in_channels: int, out_channels: int, stride: int) -> nn.Sequential | None:
    if stride == 1 and in_channels == out_channels:
        return None
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size=1, stride=stride, bias=False),
        nn.BatchNorm2d(out_channels),
    )


class _ResidualBlock(nn.Module):
    """Convolution-BN pairs with ReLUs between them, summed with the shortcut, then ReLU."""

    def _add_shortcut(self, in_channels: int, out_channels: int, stride: int) -> None:
        """The ReLU and the shortcut, registered after the convolutions (the order of
        `parameters()`, which optimizer states and seeded initialisation follow)."""
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _downsample(in_channels, out_channels, stride)
        self.fold_bn = True

    def pairs(self) -> tuple[tuple[nn.Conv2d, nn.BatchNorm2d], ...]:
        """The block's (convolution, BN) pairs in order."""
        raise NotImplementedError

    def forward(self, x: Tensor) -> Tensor:
        """(N, in, H, W) -> (N, out, H / stride, W / stride)."""
        fold = self.fold_bn
        shortcut = x if self.downsample is None else run_folded(self.downsample, x, fold)
        *inner, (conv, bn) = self.pairs()
        for inner_conv, inner_bn in inner:
            x = self.relu(conv_bn(inner_conv, inner_bn, x, fold))
        return self.relu(conv_bn(conv, bn, x, fold) + shortcut)


class _Bottleneck(_ResidualBlock):
    """ResNet v1.5 bottleneck: 1x1 -> 3x3 (carries the stride) -> 1x1 x4, plus the shortcut."""

    def __init__(self, in_channels: int, planes: int, stride: int) -> None:
        super().__init__()
        out_channels = planes * BOTTLENECK_EXPANSION
        self.conv1 = nn.Conv2d(in_channels, planes, kernel_size=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, out_channels, kernel_size=1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self._add_shortcut(in_channels, out_channels, stride)

    def pairs(self) -> tuple[tuple[nn.Conv2d, nn.BatchNorm2d], ...]:
        return (self.conv1, self.bn1), (self.conv2, self.bn2), (self.conv3, self.bn3)


class _BasicBlock(_ResidualBlock):
    """Two 3x3 convolutions with a summed shortcut (ResNet-18 style)."""

    def __init__(self, in_channels: int, channels: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(
            in_channels, channels, kernel_size=3, stride=stride, padding=1, bias=False
        )
        self.bn1 = nn.BatchNorm2d(channels)
        self.conv2 = nn.Conv2d(channels, channels, kernel_size=3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self._add_shortcut(in_channels, channels, stride)

    def pairs(self) -> tuple[tuple[nn.Conv2d, nn.BatchNorm2d], ...]:
        return (self.conv1, self.bn1), (self.conv2, self.bn2)


class ResFeatures(nn.Module):
    """A ResNet feature extractor: stem (conv1, bn1, relu, maxpool) and stages layer1..layerK."""

    def __init__(
        self,
        stem_conv: nn.Conv2d,
        stages: list[nn.Sequential],
        out_channels: int,
        stride: int,
    ) -> None:
        super().__init__()
        self.conv1 = stem_conv
        self.bn1 = nn.BatchNorm2d(stem_conv.out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        for i, stage in enumerate(stages):
            self.add_module(f"layer{i + 1}", stage)
        self.num_stages = len(stages)
        self.out_channels = out_channels
        self.stride = stride
        self.fold_bn = True
        _init_weights(self)

    def forward(self, x: Tensor) -> Tensor:
        """(N, 3, H, W) -> (N, out_channels, H / stride, W / stride)."""
        x = self.maxpool(self.relu(conv_bn(self.conv1, self.bn1, x, self.fold_bn)))
        for i in range(self.num_stages):
            x = getattr(self, f"layer{i + 1}")(x)
        return x


def resnet101() -> ResFeatures:
    """ResNet-101 without `avgpool` and `fc` (torchvision's names): 42,500,160 parameters.

    Returns:
        Trunk (N, 3, H, W) -> (N, 2048, H / 32, W / 32).
    """
    stages = []
    in_channels = RESNET_BASE_WIDTH
    for i, count in enumerate(RESNET101_BLOCKS):
        planes = RESNET_BASE_WIDTH * 2**i
        stride = 1 if i == 0 else 2
        blocks = []
        for j in range(count):
            blocks.append(_Bottleneck(in_channels, planes, stride if j == 0 else 1))
            in_channels = planes * BOTTLENECK_EXPANSION
        stages.append(nn.Sequential(*blocks))
    stem = nn.Conv2d(3, RESNET_BASE_WIDTH, kernel_size=7, stride=2, padding=3, bias=False)
    return ResFeatures(stem, stages, in_channels, 32)


def res_lite(width: int = 16) -> ResFeatures:
    """Small ResNet-style trunk for CPUs: summing basic blocks, output stride 8.

    Stem: 3x3 conv stride 2 (3 -> 2 width) + BN + ReLU + 3x3 max-pool stride 2; a stage of
    `LITE_RES_BLOCKS[0]` basic blocks at 2 width channels (stride 4) and one of
    `LITE_RES_BLOCKS[1]` at 4 width channels (stride 8). Parameters and operations within a
    few percent of `dense_lite(width)` (151k vs 149k at width 16), for a fair comparison
    of summation against concatenation.

    Returns:
        Trunk (N, 3, H, W) -> (N, 4 width, H / 8, W / 8).
    """
    channels = LITE_STEM_MULTIPLIER * width
    stem = nn.Conv2d(3, channels, kernel_size=3, stride=2, padding=1, bias=False)
    stages = []
    in_channels = channels
    for i, count in enumerate(LITE_RES_BLOCKS):
        out_channels = channels * 2**i
        stride = 1 if i == 0 else 2
        blocks = [
            _BasicBlock(
                in_channels if j == 0 else out_channels, out_channels, stride if j == 0 else 1
            )
            for j in range(count)
        ]
        in_channels = out_channels
        stages.append(nn.Sequential(*blocks))
    return ResFeatures(stem, stages, in_channels, 4 * 2 ** (len(LITE_RES_BLOCKS) - 1))


def _init_weights(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def build_trunk(name: str, width: int = 16, memory_efficient: bool = False) -> nn.Module:
    """The named trunk.

    Args:
        name: one of `TRUNK_NAMES`.
        width: growth rate / base width of the lite trunks (ignored by the paper-size ones).
        memory_efficient: recomputing dense layers (DenseNet trunks only; ignored by ResNets).

    Returns:
        Module with `.out_channels` and `.stride`.

    Raises:
        ValueError: unknown name (the message lists the valid ones).
    """
    if name == "densenet121":
        return densenet121(memory_efficient)
    if name == "resnet101":
        return resnet101()
    if name == "dense_lite":
        return dense_lite(width, memory_efficient)
    if name == "res_lite":
        return res_lite(width)
    raise ValueError(f"unknown backbone {name!r}; expected one of {', '.join(TRUNK_NAMES)}")


# --- pretrained weights ------------------------------------------------------------------------


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Read a local state-dict file (torch.load, weights only) and normalise its key names.

    Drops a `features.` or `module.` prefix and renames the published DenseNet file's
    `denselayerK.norm.1` style keys to `denselayerK.norm1`.

    Raises:
        PretrainedError: the file is missing, unreadable or not a state dict.
    """
    try:
        data = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as error:  # any failure to unpickle means the same thing to the user
        raise PretrainedError(f"{path}: cannot read a pretrained state dict ({error})") from None
    if isinstance(data, Mapping) and isinstance(data.get("state_dict"), Mapping):
        data = data["state_dict"]
    if not isinstance(data, Mapping) or not all(isinstance(v, Tensor) for v in data.values()):
        raise PretrainedError(f"{path}: not a state dict (a mapping of names to tensors)")
    state = {}
    for key, value in data.items():
        name = str(key)
        for prefix in ("module.", "features."):
            if name.startswith(prefix):
                name = name[len(prefix) :]
        state[_OLD_DENSENET_KEY.sub(r"\1\2\3.", name)] = value
    return state


def apply_state_dict(module: nn.Module, state: Mapping[str, Tensor], source: str) -> None:
    """Copy a normalised pretrained state into `module`, all or nothing.

    Missing `num_batches_tracked` counters keep the module's own value. The keys of a
    published file's classification head (`HEAD_PREFIXES`) are ignored; any other key the
    module lacks is refused, as it means a file of another trunk, depth or width.

    Raises:
        PretrainedError: the first key of `module` that is missing from `state` or has
            another shape, else the first key of `state` that `module` lacks.
    """
    own = module.state_dict()
    merged = {}
    for key, target in own.items():
        if key not in state:
            if key.endswith(_NUM_BATCHES):
                merged[key] = target
                continue
            raise PretrainedError(f"{source}: missing key {key!r} (shape {tuple(target.shape)})")
        value = state[key]
        if value.shape != target.shape:
            raise PretrainedError(
                f"{source}: key {key!r} has shape {tuple(value.shape)}, "
                f"expected {tuple(target.shape)}"
            )
        merged[key] = value
    for key in state:
        if key not in own and not key.startswith(HEAD_PREFIXES):
            raise PretrainedError(
                f"{source}: unexpected key {key!r} (this trunk has no such parameter)"
            )
    module.load_state_dict(merged, strict=True)


def load_pretrained(module: nn.Module, path: str | Path) -> None:
    """Load a local ImageNet state-dict file into a trunk (densenet121 or resnet101).

    Accepts torchvision's full-model files (`features.` prefix, classifier / fc keys are
    ignored), the published DenseNet file's old layer names and files without
    `num_batches_tracked` entries.

    Raises:
        PretrainedError: unreadable file, or a missing / mis-shaped key (named with the file).
    """
    apply_state_dict(module, read_state_dict(path), str(path))
