"""Fused SSIM / D-SSIM for training losses (CPU kernel with a hand-written backward).

The SSIM of edgs.ssim (11x11 Gaussian window, sigma 1.5, zero "same" padding, C1 = 0.01^2,
C2 = 0.03^2, averaged over every pixel and channel), computed by csrc's kernels in one pass.
Images are [B,C,H,W] or [C,H,W] (any leading shape; the last two axes are H, W), values
nominally in [0, 1]. The gradient flows to img1 only (img2 is the target). CUDA tensors,
other dtypes and CPUs without the compiled kernels use edgs.ssim (`reference_ssim`).
"""
from __future__ import annotations

import math

import torch

from edgs.render import cpu
from edgs.ssim import ssim


def reference_ssim(img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of [..., H, W] images by edgs.ssim (autograd; gradient to img1 only, as the kernel)."""
    height, width = img1.shape[-2], img1.shape[-1]
    return ssim(img1.reshape(-1, 1, height, width), img2.detach().reshape(-1, 1, height, width))


PARALLEL_MIN_VALUES = 4_000_000  # below this, one thread: waking a second OpenMP thread (PASSIVE
# wait policy) costs more than it saves on a shared machine (measured: 512x384x3 took 30 ms on one
# thread, 100 ms on two under load)


def _threads(n_values: int) -> int:
    return cpu.n_threads() if n_values >= PARALLEL_MIN_VALUES else 1


class _FusedSSIM(torch.autograd.Function):
    @staticmethod
    def forward(ctx, img1, img2):
        dtype = img1.dtype
        H, W = img1.shape[-2], img1.shape[-1]
        P = max(1, math.prod(img1.shape[:-2]))
        x = img1.detach().contiguous()
        y = img2.detach().to(dtype).contiguous()
        n = P * H * W
        partials = torch.empty(3 * n, dtype=dtype)
        scratch = torch.empty(5 * n, dtype=dtype)
        total = cpu.kernel("ssim_fwd", dtype)(P, H, W, cpu.ptr(x), cpu.ptr(y), cpu.ptr(partials), cpu.ptr(scratch),
                                              _threads(n))
        ctx.save_for_backward(x, y, partials)
        ctx.dims = (P, H, W)
        return torch.tensor(total / n, dtype=dtype)

    @staticmethod
    def backward(ctx, grad_out):
        x, y, partials = ctx.saved_tensors
        P, H, W = ctx.dims
        n = P * H * W
        scratch = torch.empty(3 * n, dtype=x.dtype)
        grad = torch.empty_like(x)
        scale = float(grad_out) / n
        cpu.kernel("ssim_bwd", x.dtype)(P, H, W, cpu.ptr(x), cpu.ptr(y), cpu.ptr(partials), scale, cpu.ptr(scratch),
                                        cpu.ptr(grad), _threads(n))
        return grad, None


class _FusedL1DSSIM(torch.autograd.Function):
    """(1 - lam) L1 + lam (1 - SSIM) of channels-last images, forward and gradient as autograd forms them from
    `(render - target).abs().mean()` and `_FusedSSIM` (the same torch ops on the same values, so the loss and
    the gradient are those bit for bit), with the L1 term's backward (expand / numel, sgn, mul) and autograd's
    sum of the two gradients done in one pass of the kernel that also writes channels-last."""

    @staticmethod
    def forward(ctx, render, target, lam):
        l1 = (render.detach() - target).abs().mean()
        planes = (render.detach()[None] if render.dim() == 3 else render.detach()).permute(0, 3, 1, 2)
        ref = (target[None] if target.dim() == 3 else target).permute(0, 3, 1, 2)
        ssim_value = _FusedSSIM.forward(ctx, planes, ref)  # saves the planes and the partials in ctx
        dssim = 1.0 - ssim_value
        ctx.lam, ctx.render_shape = lam, render.shape
        ctx.mark_non_differentiable(l1, dssim)
        return (1.0 - lam) * l1 + lam * dssim, l1, dssim

    @staticmethod
    def backward(ctx, grad_loss, _grad_l1, _grad_dssim):
        x, y, partials = ctx.saved_tensors
        P, H, W = ctx.dims
        n = P * H * W
        l1_coef = grad_loss * (1.0 - ctx.lam) / n  # MulBackward, then MeanBackward's expand(grad) / numel
        grad_ssim = -(grad_loss * ctx.lam)  # MulBackward, then RsubBackward of 1 - ssim
        planar = torch.empty_like(x)
        scratch = torch.empty(3 * n, dtype=x.dtype)
        cpu.kernel("ssim_bwd", x.dtype)(P, H, W, cpu.ptr(x), cpu.ptr(y), cpu.ptr(partials), float(grad_ssim) / n,
                                        cpu.ptr(scratch), cpu.ptr(planar), _threads(n))
        out = torch.empty(ctx.render_shape, dtype=x.dtype)
        channels = ctx.render_shape[-1]
        cpu.kernel("l1_grad_add_hwc", x.dtype)(P, channels, H, W, cpu.ptr(x), cpu.ptr(y), cpu.ptr(planar),
                                               float(l1_coef), cpu.ptr(out), _threads(n))
        return out, None, None


def fused_l1_dssim(render: torch.Tensor, target: torch.Tensor, lam: float):
    """(loss, l1, dssim): the 3DGS photometric loss (1 - lam) mean |render - target| + lam (1 - SSIM) of
    channels-last images (H, W, C) or (B, H, W, C) and its parts (0-dim tensors), gradient to `render` only;
    bit for bit what edgs.train.losses computes with autograd and fused_ssim, in fewer passes. None where the
    compiled kernels are missing (older ones included), for CUDA tensors and other dtypes: use those then."""
    if (render.is_cuda or render.dtype not in (torch.float32, torch.float64) or render.shape != target.shape
            or render.dim() not in (3, 4) or not cpu.has_kernel("l1_grad_add_hwc", render.dtype)):
        return None
    return _FusedL1DSSIM.apply(render, target.to(render.dtype), lam)


def fused_ssim(img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of img1 against img2 (scalar tensor; loss = 1 - fused_ssim). Gradient to img1 only."""
    if img1.shape != img2.shape:
        raise ValueError(f"fused_ssim: shapes differ: {tuple(img1.shape)} vs {tuple(img2.shape)}")
    if img1.dim() < 2:
        raise ValueError(f"fused_ssim: need images [..., H, W], got {tuple(img1.shape)}")
    if img1.is_cuda or img1.dtype not in (torch.float32, torch.float64) or not cpu.available():
        return reference_ssim(img1, img2)
    return _FusedSSIM.apply(img1, img2)


def dssim(img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
    """D-SSIM loss 1 - SSIM (what the 3DGS loss weights by lambda = 0.2)."""
    return 1.0 - fused_ssim(img1, img2)
