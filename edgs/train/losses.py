"""Photometric losses: L1 and D-SSIM (1 - SSIM, the 3DGS SSIM of edgs.ssim).

Images are (H, W, 3) or (B, H, W, 3) float tensors in [0, 1] (channels last, the rasteriser's layout).
"""
from __future__ import annotations

import torch

from edgs.render.ssim import fused_l1_dssim, fused_ssim
from edgs.ssim import ssim_map


def _to_bchw(img: torch.Tensor) -> torch.Tensor:
    """(H, W, C) or (B, H, W, C) -> (B, C, H, W) (a view)."""
    if img.ndim == 3:
        img = img[None]
    return img.permute(0, 3, 1, 2)


def ssim(img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of channels-last images (H, W, 3) or (B, H, W, 3)."""
    return ssim_map(_to_bchw(img1), _to_bchw(img2)).mean()


def d_ssim(render: torch.Tensor, target: torch.Tensor, use_fused: bool = False) -> torch.Tensor:
    """1 - SSIM (differentiable in `render`); use_fused: the fused CPU kernel (edgs.render.ssim)."""
    if use_fused:
        return 1.0 - fused_ssim(_to_bchw(render), _to_bchw(target))
    return 1.0 - ssim(render, target)


def photometric_loss(render: torch.Tensor, target: torch.Tensor, ssim_lambda: float = 0.2,
                     use_fused: bool = False) -> tuple[torch.Tensor, dict]:
    """(1 - ssim_lambda) L1 + ssim_lambda D-SSIM; returns (loss, parts) with floats for logging.
    use_fused with the CPU kernels: the loss and its gradient in one autograd node (the same values)."""
    fused = fused_l1_dssim(render, target, ssim_lambda) if use_fused and ssim_lambda > 0 else None
    if fused is not None:
        loss, l1, dssim = fused
        return loss, {"l1": float(l1), "dssim": float(dssim)}
    l1 = (render - target).abs().mean()
    if ssim_lambda > 0:
        dssim = d_ssim(render, target, use_fused)
        loss = (1.0 - ssim_lambda) * l1 + ssim_lambda * dssim
    else:
        dssim = torch.zeros((), device=render.device)
        loss = l1
    return loss, {"l1": float(l1.detach()), "dssim": float(dssim.detach())}
