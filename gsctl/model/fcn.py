"""One action's fully convolutional network: RGB trunk + DDD trunk -> 1x1 head -> Q map."""

from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsctl.core.config import ModelConfig
from gsctl.model.backbones import (
    apply_state_dict,
    build_trunk,
    read_state_dict,
    run_folded,
    set_bn_folding,
)

DEPTH_CLONES = 3
"""The height channel is cloned to three (DDD) so the depth trunk has an RGB-shaped input."""
_LOW_PRECISION = (torch.bfloat16, torch.float16)


class ActionFCN(nn.Module):
    """Pixel-wise Q map of one primitive at one (canonical) orientation.

    colour (N, 3, H, W) -> colour trunk; height (N, 1, H, W) cloned to DDD -> depth trunk;
    the two feature maps are concatenated, passed through the head
    BN-ReLU-conv1x1(C -> head_channels)-BN-ReLU-conv1x1(head_channels -> 1) and upsampled
    bilinearly back to (H, W). H and W must be multiples of `.stride`. No sigmoid.
    """

    def __init__(self, model: ModelConfig) -> None:
        super().__init__()
        self.color_trunk = build_trunk(model.backbone, model.width, model.memory_efficient)
        self.depth_trunk = (
            build_trunk(model.backbone, model.width, model.memory_efficient)
            if model.depth
            else None
        )
        features = self.color_trunk.out_channels * (2 if model.depth else 1)
        self.head = nn.Sequential(
            OrderedDict(
                norm0=nn.BatchNorm2d(features),
                relu0=nn.ReLU(inplace=True),
                conv0=nn.Conv2d(features, model.head_channels, kernel_size=1, bias=False),
                norm1=nn.BatchNorm2d(model.head_channels),
                relu1=nn.ReLU(inplace=True),
                conv1=nn.Conv2d(model.head_channels, 1, kernel_size=1, bias=True),
            )
        )
        for m in self.head.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.zeros_(self.head.conv1.bias)
        self.stride: int = self.color_trunk.stride
        self.memory_format = torch.channels_last if model.channels_last else torch.contiguous_format
        self.fold_bn = True
        set_bn_folding(self, model.fold_bn)

    @property
    def depth(self) -> bool:
        """Whether the DDD trunk is used."""
        return self.depth_trunk is not None

    def trunks(self) -> list[nn.Module]:
        """The feature trunks (colour, then depth when used)."""
        return [self.color_trunk] + ([self.depth_trunk] if self.depth_trunk is not None else [])

    def forward(self, color: Tensor, height: Tensor | None) -> Tensor:
        """Q map (N, 1, H, W) from normalised colour (N, 3, H, W) and height (N, 1, H, W).

        `height` is ignored (and may be None) when the FCN has no depth trunk.
        """
        features = self.color_trunk(color.contiguous(memory_format=self.memory_format))
        if self.depth_trunk is not None:
            if height is None:
                raise ValueError("this FCN has a depth trunk: a height input is required")
            ddd = height.expand(-1, DEPTH_CLONES, -1, -1)
            ddd = ddd.contiguous(memory_format=self.memory_format)
            features = torch.cat([features, self.depth_trunk(ddd)], 1)
        q = run_folded(self.head, features, self.fold_bn)
        if q.dtype in _LOW_PRECISION:
            # Upsampling and the inverse rotation need full-precision coordinates.
            q = q.float()
        return F.interpolate(q, size=color.shape[-2:], mode="bilinear", align_corners=False)

    def load_pretrained(self, path: str | Path) -> None:
        """Load a local ImageNet state-dict file into both trunks (as `load_pretrained`)."""
        state = read_state_dict(path)
        for trunk in self.trunks():
            apply_state_dict(trunk, state, str(path))
