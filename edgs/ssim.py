"""SSIM as 3DGS defines it, the one reference implementation (training loss, evaluation metric, and the
fallback and test oracle of the fused CPU kernel in edgs.render.ssim, whose C++ code uses the same
constants).

Window: 11 x 11 Gaussian, sigma 1.5 pixels, applied separably (a 1-D pass along W, then along H) with
zero padding, so the map has the image's size ('same'). Constants C1 = 0.01^2, C2 = 0.03^2 (for values
in [0, 1], i.e. (K * L)^2 with L = 1). Images are (B, C, H, W) tensors of any float dtype; every
channel is filtered on its own.
"""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

WINDOW_SIZE = 11  # pixels per side of the Gaussian window
SIGMA = 1.5  # pixels
C1 = 0.01**2
C2 = 0.03**2


@functools.lru_cache(maxsize=8)
def _window_1d(dtype: torch.dtype, device: str) -> torch.Tensor:
    offsets = torch.arange(WINDOW_SIZE, dtype=torch.float64) - (WINDOW_SIZE - 1) / 2.0
    weights = torch.exp(-(offsets**2) / (2 * SIGMA**2))
    return (weights / weights.sum()).to(dtype=dtype, device=device)


def gaussian_window(dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """The normalised 1-D window, shape (WINDOW_SIZE,) (computed in float64, then cast)."""
    return _window_1d(dtype, _device_name(device)).clone()


def _device_name(device) -> str:
    return str(torch.device("cpu") if device is None else torch.device(device))


def blur(x: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of (B, C, H, W) with zero padding ('same' size); window: (K,)."""
    channels = x.shape[1]
    size = window.numel()
    pad = size // 2
    along_w = window.view(1, 1, 1, size).expand(channels, 1, 1, size)
    along_h = window.view(1, 1, size, 1).expand(channels, 1, size, 1)
    x = F.conv2d(F.pad(x, (pad, pad, 0, 0)), along_w, groups=channels)
    return F.conv2d(F.pad(x, (0, 0, pad, pad)), along_h, groups=channels)


def ssim_map(img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM of two (B, C, H, W) images in [0, 1]; returns (B, C, H, W). Differentiable in both."""
    window = _window_1d(img1.dtype, str(img1.device))
    # one blur call over the five stacked maps
    stacked = torch.cat([img1, img2, img1 * img1, img2 * img2, img1 * img2], dim=1)
    mu1, mu2, e11, e22, e12 = blur(stacked, window).chunk(5, dim=1)
    var1 = e11 - mu1 * mu1
    var2 = e22 - mu2 * mu2
    cov = e12 - mu1 * mu2
    num = (2 * mu1 * mu2 + C1) * (2 * cov + C2)
    den = (mu1 * mu1 + mu2 * mu2 + C1) * (var1 + var2 + C2)
    return num / den


def ssim(img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
    """Mean SSIM (scalar tensor) of two (B, C, H, W) images, over every pixel and channel."""
    return ssim_map(img1, img2).mean()
