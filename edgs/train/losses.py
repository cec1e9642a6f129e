"""Photometric losses: L1 and D-SSIM (1 - SSIM, 11x11 Gaussian window, sigma 1.5).

Images are (H, W, 3) or (B, H, W, 3) float tensors in [0, 1] (channels last, the
rasteriser's layout). The SSIM here is the 3DGS training SSIM: zero-padded 'same'
convolution, C1 = 0.01^2, C2 = 0.03^2, mean over all pixels and channels.
"""
from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


@functools.lru_cache(maxsize=8)
def _gaussian_1d(size: int, sigma: float, dtype: torch.dtype, device: str) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return (g / g.sum()).to(dtype=dtype, device=device)


def _blur(x: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur of (B, C, H, W) with zero padding ('same' size)."""
    c = x.shape[1]
    k = window.numel()
    pad = k // 2
    wx = window.view(1, 1, 1, k).expand(c, 1, 1, k)
    wy = window.view(1, 1, k, 1).expand(c, 1, k, 1)
    x = F.conv2d(F.pad(x, (pad, pad, 0, 0)), wx, groups=c)
    return F.conv2d(F.pad(x, (0, 0, pad, pad)), wy, groups=c)


def ssim_map(img1: torch.Tensor, img2: torch.Tensor, window_size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Per-pixel SSIM of two (B, C, H, W) images in [0, 1]."""
    window = _gaussian_1d(window_size, sigma, img1.dtype, str(img1.device))
    # one blur call over the five stacked maps
    stacked = torch.cat([img1, img2, img1 * img1, img2 * img2, img1 * img2], dim=1)
    blurred = _blur(stacked, window)
    mu1, mu2, e11, e22, e12 = blurred.chunk(5, dim=1)
    var1 = e11 - mu1 * mu1
    var2 = e22 - mu2 * mu2
    cov = e12 - mu1 * mu2
    num = (2 * mu1 * mu2 + SSIM_C1) * (2 * cov + SSIM_C2)
    den = (mu1 * mu1 + mu2 * mu2 + SSIM_C1) * (var1 + var2 + SSIM_C2)
    return num / den


def _to_bchw(img: torch.Tensor) -> torch.Tensor:
    if img.ndim == 3:
        img = img[None]
    return img.permute(0, 3, 1, 2)


def ssim(img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of channels-last images (H, W, 3) or (B, H, W, 3)."""
    return ssim_map(_to_bchw(img1), _to_bchw(img2)).mean()


def _fused_ssim():
    """The render team's fused SSIM if present (edgs.render.ssim.fused_ssim), else None."""
    try:
        from edgs.render.ssim import fused_ssim  # type: ignore
    except Exception:
        return None
    return fused_ssim


def d_ssim(render: torch.Tensor, target: torch.Tensor, use_fused: bool = False) -> torch.Tensor:
    """1 - SSIM (differentiable in `render`)."""
    if use_fused:
        fused = _fused_ssim()
        if fused is not None:
            return 1.0 - fused(_to_bchw(render), _to_bchw(target))
    return 1.0 - ssim(render, target)


def photometric_loss(render: torch.Tensor, target: torch.Tensor, ssim_lambda: float = 0.2,
                     use_fused: bool = False) -> tuple[torch.Tensor, dict]:
    """(1 - ssim_lambda) L1 + ssim_lambda D-SSIM; returns (loss, parts) with floats for logging."""
    l1 = (render - target).abs().mean()
    if ssim_lambda > 0:
        dssim = d_ssim(render, target, use_fused)
        loss = (1.0 - ssim_lambda) * l1 + ssim_lambda * dssim
    else:
        dssim = torch.zeros((), device=render.device)
        loss = l1
    return loss, {"l1": float(l1.detach()), "dssim": float(dssim.detach())}
