"""The fused L1 + D-SSIM loss (edgs.render.ssim.fused_l1_dssim) equals, bit for bit, the loss that autograd
builds from `(render - target).abs().mean()` and the fused SSIM, and its gradient, for one view and a batch."""
from __future__ import annotations

import pytest
import torch

from edgs.render import cpu
from edgs.render.ssim import fused_l1_dssim, fused_ssim
from edgs.train.losses import _to_bchw, photometric_loss

pytestmark = pytest.mark.skipif(not cpu.available(), reason="no C++ compiler for the CPU kernels")


def _autograd_loss(render, target, lam):
    """The loss as written before the fusion: torch ops + the fused SSIM, autograd's backward."""
    l1 = (render - target).abs().mean()
    dssim = 1.0 - fused_ssim(_to_bchw(render), _to_bchw(target))
    return (1.0 - lam) * l1 + lam * dssim, l1, dssim


def _images(shape, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    target = torch.rand(shape, generator=g, dtype=torch.float64).to(dtype)
    render = (target + 0.3 * torch.randn(shape, generator=g, dtype=torch.float64).to(dtype)).clamp(-0.1, 1.1)
    render.view(-1)[::7] = target.view(-1)[::7]  # sgn 0 at some pixels
    return render, target


@pytest.mark.parametrize("shape", [(48, 64, 3), (37, 53, 3), (2, 40, 30, 3), (120, 90, 4)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_loss_equals_the_autograd_loss_bit_for_bit(shape, dtype):
    render, target = _images(shape, dtype, seed=shape[0])
    for lam in (0.2, 0.7):
        a = render.clone().requires_grad_(True)
        b = render.clone().requires_grad_(True)
        ref_loss, ref_l1, ref_dssim = _autograd_loss(a, target, lam)
        loss, l1, dssim = fused_l1_dssim(b, target, lam)
        assert torch.equal(loss, ref_loss) and torch.equal(l1, ref_l1) and torch.equal(dssim, ref_dssim.detach())
        (ref_loss * 0.37).backward()  # an upstream gradient other than 1 (a batch's mean)
        (loss * 0.37).backward()
        assert torch.equal(a.grad, b.grad), float((a.grad - b.grad).abs().max())
        assert b.grad.is_contiguous() and b.grad.shape == render.shape


def test_photometric_loss_takes_the_fused_path_and_a_batch_mean_is_unchanged():
    views = [_images((30, 40, 3), torch.float32, seed) for seed in range(3)]
    grads = {}
    for fused in (True, False):
        leaves = [r.clone().requires_grad_(True) for r, _ in views]
        losses, parts = zip(*(photometric_loss(r, t, 0.2, use_fused=True) if fused else
                              (_autograd_loss(r, t, 0.2)[0], None) for r, (_, t) in zip(leaves, views)))
        torch.stack(losses).mean().backward()
        grads[fused] = [leaf.grad for leaf in leaves]
        if fused:
            assert set(parts[0]) == {"l1", "dssim"} and losses[0].grad_fn.name().endswith("FusedL1DSSIMBackward")
    for a, b in zip(grads[True], grads[False]):
        assert torch.equal(a, b)
