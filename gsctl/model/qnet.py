"""The Q-network: three FCNs (grasp, left_slide, right_slide) x R heightmap rotations.

Rotation convention (shared with the environment through `config.rotation_yaw_rad`):
rotation `i` of `R` has world yaw `theta_i = i * 360 / R` degrees, and the heightmap's
(col, row) axes are the workspace's (x, y) axes. For rotation `i` each FCN sees the
heightmap turned so that the workspace direction (cos theta_i, sin theta_i) - the jaw
axis of a grasp, the push direction of a right slide - points along the image's +col
axis. Every FCN therefore learns its primitive in one canonical direction; its output is
turned back by the inverse rotation, so Q[k, i, row, col] is the value of primitive k at
yaw theta_i applied at heightmap pixel (row, col).

Inputs are padded to a square that holds the heightmap's diagonal (a multiple of the
trunk's stride, so the FCN's output upsamples exactly), rotated with bilinear sampling
and all R rotations run as one batch through each FCN. Bilinear rather than nearest for
the input: off the multiples of 90 degrees nearest sampling drops some heightmap pixels
and duplicates others (a thin object can vanish from one rotation), while bilinear lets
every pixel contribute with sub-pixel accuracy; both are exact at the multiples of 90
degrees, and bilinear's price, a one-pixel blend at height edges, is far below the
trunks' stride. Outputs are turned back with bilinear sampling too (Q maps are smooth)
and cropped to the heightmap.
"""

from __future__ import annotations

import math
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gsctl.core.config import ACTION_NAMES, ModelConfig, rotation_yaw_rad
from gsctl.model.backbones import apply_state_dict, read_state_dict
from gsctl.model.fcn import ActionFCN

UINT8_MAX = 255.0
"""Colour heightmaps are uint8 in 0..255."""
PAD_MARGIN_PX = 1.0
"""Extra pixel on the padded side, so bilinear taps at the rotated corners stay inside."""


def _padded_size(pixels: int, stride: int) -> int:
    """Smallest multiple of `stride` that holds the heightmap's diagonal (plus a margin)."""
    return stride * math.ceil((pixels * math.sqrt(2.0) + PAD_MARGIN_PX) / stride)


def _rotation_theta(angles: Tensor, centre: float) -> Tensor:
    """affine_grid matrices (n, 2, 3) that sample input at centre + Rot(angle) (u - centre).

    Coordinates are affine_grid's normalised (x, y) = (col, row) of a square image, so a
    rotation there is the same rotation in pixels; `centre` is the rotation centre on both
    axes, normalised.
    """
    cos, sin = torch.cos(angles), torch.sin(angles)
    tx = centre - (cos * centre - sin * centre)
    ty = centre - (sin * centre + cos * centre)
    row0 = torch.stack([cos, -sin, tx], dim=-1)
    row1 = torch.stack([sin, cos, ty], dim=-1)
    return torch.stack([row0, row1], dim=-2)


class QNetwork(nn.Module):
    """Pixel-wise Q maps (3, R, H, W) of the three primitives at R yaws.

    Args:
        model: backbone, rotations, depth, widths and normalisation constants.
        pixels: heightmap side H = W, pixels.
    """

    def __init__(self, model: ModelConfig, pixels: int) -> None:
        super().__init__()
        if model.rotations < 1:
            raise ValueError(f"model.rotations must be at least 1, got {model.rotations}")
        self.config = model
        self.pixels = pixels
        self.rotations = model.rotations
        self.fcns = nn.ModuleDict({name: ActionFCN(model) for name in ACTION_NAMES})
        self.stride = self.fcns[ACTION_NAMES[0]].stride
        self.padded = _padded_size(pixels, self.stride)
        self.pad_before = (self.padded - pixels) // 2
        self.pad_after = self.padded - pixels - self.pad_before
        # Normalised coordinate of the heightmap's centre inside the padded square.
        self.centre = (2 * self.pad_before + pixels) / self.padded - 1.0
        yaws = [rotation_yaw_rad(i, self.rotations) for i in range(self.rotations)]
        self.register_buffer("yaws", torch.tensor(yaws, dtype=torch.float32), persistent=False)
        mean = torch.tensor(model.color_mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(model.color_std, dtype=torch.float32).view(1, 3, 1, 1)
        self.register_buffer("color_mean", mean, persistent=False)
        self.register_buffer("color_std", std, persistent=False)

    @property
    def device(self) -> torch.device:
        """Device of the parameters."""
        return next(self.parameters()).device

    def fcn(self, kind: int) -> ActionFCN:
        """The FCN of primitive `kind` (0 grasp, 1 left_slide, 2 right_slide)."""
        return self.fcns[ACTION_NAMES[kind]]

    def load_pretrained(self, path: str | Path) -> None:
        """Load a local trunk state-dict file (ImageNet, or `gsctl pretrain`) into every
        trunk of the three FCNs.

        Raises:
            PretrainedError: unreadable file or a missing, unexpected or mis-shaped key;
                the message names the file, the key and this network's trunk.
        """
        state = read_state_dict(path)
        trunk_name = f"{self.config.backbone}, width {self.config.width}"
        for fcn in self.fcns.values():
            for trunk in fcn.trunks():
                apply_state_dict(trunk, state, f"--pretrained {path} (trunk {trunk_name})")

    # --- inputs -----------------------------------------------------------------------------

    def preprocess(self, color: np.ndarray, height: np.ndarray) -> tuple[Tensor, Tensor]:
        """Normalised network inputs from heightmaps.

        Args:
            color: (H, W, 3) or (B, H, W, 3) uint8.
            height: (H, W) or (B, H, W) float, metres above the belt (non-finite -> 0).

        Returns:
            colour (B, 3, H, W) normalised with the ImageNet mean / std, and height
            (B, 1, H, W) as (h - height_mean) / height_std, float32 on the module's device.
        """
        color = np.asarray(color)
        height = np.asarray(height)
        if color.ndim == 3:
            color, height = color[None], height[None]
        side = self.pixels
        if color.shape[1:] != (side, side, 3) or color.dtype != np.uint8:
            raise ValueError(
                f"color must be (H, W, 3) or (B, H, W, 3) uint8 with H = W = {side}, "
                f"got {color.shape} {color.dtype}"
            )
        if height.shape != color.shape[:3]:
            raise ValueError(f"height must be {color.shape[:3]} to match color, got {height.shape}")
        height = np.nan_to_num(
            height.astype(np.float32, copy=False), nan=0.0, posinf=0.0, neginf=0.0
        )
        device = self.device
        c = torch.from_numpy(np.ascontiguousarray(color)).to(device).permute(0, 3, 1, 2).float()
        c = (c / UINT8_MAX - self.color_mean) / self.color_std
        h = torch.from_numpy(np.ascontiguousarray(height)).to(device).unsqueeze(1)
        h = (h - self.config.height_mean) / self.config.height_std
        return c.contiguous(), h

    def _pad_values(self, channels: int) -> Tensor:
        """Normalised value of an empty pixel (black, height 0) per channel, (1, C, 1, 1)."""
        if channels == 3:
            return -self.color_mean / self.color_std
        value = -self.config.height_mean / self.config.height_std
        return torch.full((1, 1, 1, 1), value, device=self.yaws.device)

    def _rotate_in(self, x: Tensor, angles: Tensor) -> Tensor:
        """Pad (n, C, H, W) to the padded square and turn each image by its angle (bilinear).

        Pixels outside the heightmap read as an empty belt (black, height 0).
        """
        empty = self._pad_values(x.shape[1]).to(x.dtype)
        pads = (self.pad_before, self.pad_after, self.pad_before, self.pad_after)
        x = F.pad(x - empty, pads)
        theta = _rotation_theta(angles.to(x.dtype), self.centre)
        grid = F.affine_grid(theta, list(x.shape), align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return x + empty

    def _rotate_out(self, q: Tensor, angles: Tensor) -> Tensor:
        """Turn (n, C, P, P) maps back by the inverse angles (bilinear) and crop to (n, C, H, W)."""
        theta = _rotation_theta(-angles.to(q.dtype), self.centre)
        grid = F.affine_grid(theta, list(q.shape), align_corners=False)
        q = F.grid_sample(q, grid, mode="bilinear", padding_mode="border", align_corners=False)
        lo, hi = self.pad_before, self.pad_before + self.pixels
        return q[..., lo:hi, lo:hi]

    def _inputs(
        self, color_n: Tensor, height_n: Tensor, angles: Tensor, repeat: int
    ) -> tuple[Tensor, Tensor | None]:
        color = self._rotate_in(color_n.repeat_interleave(repeat, 0), angles)
        if not self.config.depth:
            return color, None
        return color, self._rotate_in(height_n.repeat_interleave(repeat, 0), angles)

    # --- forward passes ---------------------------------------------------------------------

    def forward(self, color_n: Tensor, height_n: Tensor) -> Tensor:
        """All FCNs at all rotations, the rotations of each sample batched.

        Args:
            color_n: (B, 3, H, W) normalised colour (see `preprocess`).
            height_n: (B, 1, H, W) normalised height.

        Returns:
            Q maps (B, 3, R, H, W): primitive, rotation, row, col.
        """
        batch, rotations = color_n.shape[0], self.rotations
        angles = self.yaws.repeat(batch)
        color, height = self._inputs(color_n, height_n, angles, rotations)
        q = torch.cat([fcn(color, height) for fcn in self.fcns.values()], 1)
        q = self._rotate_out(q, angles)
        side = self.pixels
        return q.view(batch, rotations, len(ACTION_NAMES), side, side).transpose(1, 2)

    def kind_forward(self, color_n: Tensor, height_n: Tensor, kind: int) -> Tensor:
        """One FCN at all rotations: `forward`'s maps of primitive `kind` alone.

        A third of `forward`'s cost, for the value of one primitive everywhere (the best
        grasp of a state, as the slide-gain reward needs).

        Args:
            color_n: (B, 3, H, W) normalised colour.
            height_n: (B, 1, H, W) normalised height.
            kind: 0 grasp, 1 left_slide, 2 right_slide.

        Returns:
            Q maps (B, R, H, W) of that primitive: rotation, row, col.
        """
        batch, rotations = color_n.shape[0], self.rotations
        angles = self.yaws.repeat(batch)
        color, height = self._inputs(color_n, height_n, angles, rotations)
        q = self._rotate_out(self.fcn(kind)(color, height), angles)
        return q.view(batch, rotations, self.pixels, self.pixels)

    def rotation_batch_loop(self, color_n: Tensor, height_n: Tensor) -> Tensor:
        """Same as `forward`, one rotation of one sample at a time (batch 1, as VPG does).

        Equal to `forward` in eval mode (in train mode batch-norm statistics differ). For
        benchmarking the rotation batching.
        """
        maps = []
        for b in range(color_n.shape[0]):
            per_rotation = []
            for i in range(self.rotations):
                angle = self.yaws[i : i + 1]
                color, height = self._inputs(color_n[b : b + 1], height_n[b : b + 1], angle, 1)
                q = torch.cat([fcn(color, height) for fcn in self.fcns.values()], 1)
                per_rotation.append(self._rotate_out(q, angle)[0])
            maps.append(torch.stack(per_rotation, 1))
        return torch.stack(maps, 0)

    def q_at(self, color_n: Tensor, height_n: Tensor, kinds: Tensor, rotations: Tensor) -> Tensor:
        """Q maps of only the executed primitive at the executed rotation of each sample.

        Runs each FCN once, on the samples that executed it, so gradients reach only the
        executed FCNs.

        Args:
            color_n: (B, 3, H, W) normalised colour.
            height_n: (B, 1, H, W) normalised height.
            kinds: (B,) long, primitive of each sample (0 grasp, 1 left, 2 right slide).
            rotations: (B,) long, rotation index of each sample.

        Returns:
            (B, H, W) Q maps, with gradients.
        """
        kinds = torch.as_tensor(kinds, device=color_n.device).long().view(-1)
        rotations = torch.as_tensor(rotations, device=color_n.device).long().view(-1)
        batch = color_n.shape[0]
        if kinds.numel() != batch or rotations.numel() != batch:
            raise ValueError(f"kinds and rotations must have {batch} entries, one per sample")
        if kinds.min() < 0 or kinds.max() >= len(ACTION_NAMES):
            raise ValueError(f"kinds must be in 0..{len(ACTION_NAMES) - 1}, got {kinds.tolist()}")
        if rotations.min() < 0 or rotations.max() >= self.rotations:
            raise ValueError(
                f"rotations must be in 0..{self.rotations - 1}, got {rotations.tolist()}"
            )
        pieces, order = [], []
        for kind in range(len(ACTION_NAMES)):
            index = torch.nonzero(kinds == kind).flatten()
            if index.numel() == 0:
                continue
            angles = self.yaws[rotations[index]]
            color, height = self._inputs(color_n[index], height_n[index], angles, 1)
            q = self.fcn(kind)(color, height)
            pieces.append(self._rotate_out(q, angles)[:, 0])
            order.append(index)
        q = torch.cat(pieces, 0)
        inverse = torch.empty_like(kinds)
        inverse[torch.cat(order)] = torch.arange(batch, device=kinds.device)
        return q[inverse]

    def q_maps(self, color: np.ndarray, height: np.ndarray, kind: int | None = None) -> np.ndarray:
        """Q maps of one heightmap for a decision, in inference mode.

        Uses the module's current train / eval mode (decisions want `.eval()`) and bf16
        autocast when `ModelConfig.bf16` is set.

        Args:
            color: (H, W, 3) uint8 (or batched (B, H, W, 3)).
            height: (H, W) float32 metres (or batched (B, H, W)).
            kind: only this primitive's maps (`kind_forward`); None: all three.

        Returns:
            (3, R, H, W) float32 (or (B, 3, R, H, W) for batched input); with `kind`,
            (R, H, W) (or (B, R, H, W)).
        """
        single = np.ndim(color) == 3
        with torch.inference_mode(), self._autocast():
            color_n, height_n = self.preprocess(color, height)
            if kind is None:
                q = self.forward(color_n, height_n)
            else:
                q = self.kind_forward(color_n, height_n, kind)
            q = q.float().cpu().numpy()
        return q[0] if single else q

    def _autocast(self) -> torch.autocast | nullcontext:
        if not self.config.bf16:
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)


def argmax_action(q: np.ndarray) -> tuple[int, int, int, int, float]:
    """The best action of Q maps (3, R, H, W): (kind, rotation, row, col, q).

    Non-finite values never win; ties go to the first in C order.

    Raises:
        ValueError: wrong rank, or no finite value.
    """
    q = np.asarray(q)
    if q.ndim != 4:
        raise ValueError(f"Q maps must be (3, R, H, W), got shape {q.shape}")
    finite = np.where(np.isfinite(q), q, -np.inf)
    flat = int(np.argmax(finite))
    if not np.isfinite(finite.flat[flat]):
        raise ValueError("Q maps hold no finite value")
    kind, rotation, row, col = (int(i) for i in np.unravel_index(flat, q.shape))
    return kind, rotation, row, col, float(q[kind, rotation, row, col])
