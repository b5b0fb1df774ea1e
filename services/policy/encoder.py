"""Per-camera image encoder: small ResNet with GroupNorm, spatial-softmax keypoint pooling.

Trained from scratch. Crops: random in training (augmentation), center at eval. Input images are
``(N, H, W, 3)`` uint8 (0..255) or float (0..1); internally NCHW in channels_last memory format
(faster convolutions on CPU).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with 8 channels per group (at least one group)."""
    return nn.GroupNorm(max(1, channels // 8), channels)


class ResBlock2d(nn.Module):
    """Two 3×3 convs with GroupNorm + ReLU and a residual path; ``stride`` 2 halves H and W."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.norm1 = group_norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.norm2 = group_norm(c_out)
        self.skip: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.skip = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), group_norm(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, c_in, H, W) → (N, c_out, H/stride, W/stride)."""
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.skip(x))


class SpatialSoftmax(nn.Module):
    """Keypoint pooling (Levine et al. 2016): 1×1 conv to K heat maps, softmax over space,
    expected (x, y) in [-1, 1]. (N, C, H, W) → (N, 2K), ordered [x_0, y_0, x_1, y_1, ...]."""

    def __init__(self, channels: int, num_keypoints: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, num_keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.num_keypoints = num_keypoints

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _, h, w = x.shape
        logits = self.proj(x).reshape(n, self.num_keypoints, h * w) / self.log_temperature.exp()
        attn = logits.softmax(dim=-1)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        grid = torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=-1)  # (HW, 2)
        return (attn @ grid).reshape(n, 2 * self.num_keypoints)


class ImageEncoder(nn.Module):
    """(N, 3, h, w) float in [0, 1] (already cropped) → (N, feature_dim).

    Stem: 5×5 conv stride 2 + 3×3 max-pool stride 2 (÷4), then one residual block per entry of
    ``widths`` (÷2 after the first), spatial softmax with ``num_keypoints``, linear to
    ``feature_dim``. For an 84×84 crop and 3 stages the keypoint map is 6×6.
    """

    def __init__(
        self, stem_width: int, widths: tuple[int, ...], num_keypoints: int, feature_dim: int
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            nn.Conv2d(3, stem_width, 5, 2, 2, bias=False),
            group_norm(stem_width),
            nn.ReLU(),
            nn.MaxPool2d(3, 2, 1),
        ]
        c = stem_width
        for i, w in enumerate(widths):
            layers.append(ResBlock2d(c, w, stride=1 if i == 0 else 2))
            c = w
        self.backbone = nn.Sequential(*layers)
        self.pool = SpatialSoftmax(c, num_keypoints)
        self.head = nn.Linear(2 * num_keypoints, feature_dim)
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x * 2.0 - 1.0).contiguous(memory_format=torch.channels_last)
        return self.head(self.pool(self.backbone(x)))


def to_float_nchw(images: torch.Tensor) -> torch.Tensor:
    """(N, H, W, 3) uint8 0..255 or float 0..1 → (N, 3, H, W) float32 0..1 (a channels_last view)."""
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be (N, H, W, 3), got {tuple(images.shape)}")
    x = images.permute(0, 3, 1, 2)
    if x.dtype == torch.uint8:
        return x.float().div_(255.0)
    return x.float()


def center_crop(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, C, H, W) → (N, C, h, w), centred."""
    h, w = size
    top = (x.shape[-2] - h) // 2
    left = (x.shape[-1] - w) // 2
    return x[..., top : top + h, left : left + w]


def random_crop(
    x: torch.Tensor, size: tuple[int, int], generator: torch.Generator | None = None
) -> torch.Tensor:
    """(N, C, H, W) → (N, C, h, w), an independent uniformly random offset per image."""
    n, _, hh, ww = x.shape
    h, w = size
    top = torch.randint(0, hh - h + 1, (n,), generator=generator)
    left = torch.randint(0, ww - w + 1, (n,), generator=generator)
    rows = (top[:, None] + torch.arange(h)).to(x.device)  # (N, h)
    cols = (left[:, None] + torch.arange(w)).to(x.device)  # (N, w)
    idx = torch.arange(n, device=x.device)[:, None, None]
    # Advanced indexing on dims 0, 2, 3 puts the index dims first: (N, h, w, C).
    out = x.permute(0, 2, 3, 1)[idx, rows[:, :, None], cols[:, None, :]]
    return out.permute(0, 3, 1, 2)
