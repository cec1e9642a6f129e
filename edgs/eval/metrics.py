"""Image metrics of the 3DGS evaluation protocol, computed in float64.

Inputs are (H, W, 3) arrays: uint8 (divided by 255) or floats in [0, 1].

* PSNR = 10 log10(1 / MSE) per image (the protocol averages per-view PSNR).
* SSIM (edgs.ssim): 11x11 Gaussian window, sigma 1.5, C1 = 0.01^2, C2 = 0.03^2, mean over channels.
  `mode="3dgs"` (the protocol): zero-padded 'same' filtering, mean over every pixel.
  `mode="valid"`: mean over pixels whose window lies inside the image (= scikit-image's
  structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False)).
"""
from __future__ import annotations

import math

import numpy as np
import torch

from edgs.ssim import WINDOW_SIZE, ssim_map


def to_float64(image) -> torch.Tensor:
    """uint8 or float image (H, W, C) -> float64 tensor in [0, 1]."""
    if isinstance(image, torch.Tensor):
        t = image.detach().cpu()
        return t.double() / 255.0 if t.dtype == torch.uint8 else t.double()
    a = np.asarray(image)
    if a.dtype == np.uint8:
        return torch.from_numpy(a.astype(np.float64) / 255.0)
    return torch.from_numpy(a.astype(np.float64))


def quantize(image: torch.Tensor) -> np.ndarray:
    """Float image in [0, 1] -> uint8 the way an 8-bit PNG stores it (round half up after clamp)."""
    a = image.detach().float().clamp(0, 1).cpu().numpy()
    return np.floor(a * 255.0 + 0.5).astype(np.uint8)


def psnr(image, reference) -> float:
    x, y = to_float64(image), to_float64(reference)
    mse = float(((x - y) ** 2).mean())
    return float("inf") if mse == 0 else 10.0 * math.log10(1.0 / mse)


def ssim(image, reference, mode: str = "3dgs") -> float:
    x = to_float64(image).permute(2, 0, 1)[None]
    y = to_float64(reference).permute(2, 0, 1)[None]
    s = ssim_map(x, y)
    if mode == "valid":
        pad = WINDOW_SIZE // 2
        s = s[..., pad:-pad, pad:-pad]
    elif mode != "3dgs":
        raise ValueError(f"unknown SSIM mode '{mode}' (3dgs or valid)")
    return float(s.mean())
