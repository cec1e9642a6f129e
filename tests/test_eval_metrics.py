"""PSNR / SSIM of the evaluation protocol against independent implementations (scikit-image)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from edgs.eval import metrics
from edgs.train import losses


def _pair(seed=0, h=37, w=53):
    rng = np.random.default_rng(seed)
    # smooth structure + noise so that SSIM is far from 0 and 1
    y, x = np.mgrid[0:h, 0:w]
    base = 0.5 + 0.4 * np.sin(x[..., None] / 5.0 + np.arange(3)) * np.cos(y[..., None] / 7.0)
    a = np.clip(base + 0.05 * rng.standard_normal((h, w, 3)), 0, 1)
    b = np.clip(base + 0.15 * rng.standard_normal((h, w, 3)), 0, 1)
    return (a * 255).round().astype(np.uint8), (b * 255).round().astype(np.uint8)


def _skimage_ssim(a, b):
    return structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                 data_range=1.0, channel_axis=2)


@pytest.mark.parametrize("seed", [0, 1])
def test_psnr_matches_skimage(seed):
    a, b = _pair(seed)
    ref = peak_signal_noise_ratio(b.astype(np.float64) / 255, a.astype(np.float64) / 255, data_range=1.0)
    assert abs(metrics.psnr(a, b) - ref) < 1e-4
    assert metrics.psnr(a, a) == float("inf")


@pytest.mark.parametrize("seed", [0, 1])
def test_ssim_valid_mode_matches_skimage(seed):
    a, b = _pair(seed)
    ref = _skimage_ssim(a.astype(np.float64) / 255, b.astype(np.float64) / 255)
    assert 0.1 < ref < 0.95
    assert abs(metrics.ssim(a, b, mode="valid") - ref) < 1e-4


def test_ssim_3dgs_mode_is_zero_padded_ssim_over_all_pixels():
    """skimage on images zero-padded by 5 px, its 5 px crop then covers exactly the original
    pixels, with windows that see zeros outside: the 3DGS zero-padded 'same' SSIM."""
    a, b = _pair(2)
    af, bf = a.astype(np.float64) / 255, b.astype(np.float64) / 255
    pad = ((5, 5), (5, 5), (0, 0))
    ref = _skimage_ssim(np.pad(af, pad), np.pad(bf, pad))
    assert abs(metrics.ssim(a, b, mode="3dgs") - ref) < 1e-4
    # and it is a different number from the valid-mode one (the borders count)
    assert abs(metrics.ssim(a, b, mode="3dgs") - metrics.ssim(a, b, mode="valid")) > 1e-3


def test_training_ssim_equals_protocol_ssim_and_is_differentiable():
    a, b = _pair(3)
    ta = torch.from_numpy(a.astype(np.float32) / 255).requires_grad_(True)
    tb = torch.from_numpy(b.astype(np.float32) / 255)
    s = losses.ssim(ta, tb)
    assert abs(float(s.detach()) - metrics.ssim(a, b)) < 1e-5
    (1 - s).backward()
    assert ta.grad is not None and torch.isfinite(ta.grad).all() and ta.grad.abs().sum() > 0
    # D-SSIM gradient against float64 central differences at one pixel
    x = torch.from_numpy(a.astype(np.float64) / 255)
    y = torch.from_numpy(b.astype(np.float64) / 255)
    x.requires_grad_(True)
    losses.d_ssim(x, y).backward()
    h = 1e-6
    e = torch.zeros_like(x)
    e[10, 20, 1] = h
    numeric = (float(losses.d_ssim(x.detach() + e, y)) - float(losses.d_ssim(x.detach() - e, y))) / (2 * h)
    assert abs(numeric - float(x.grad[10, 20, 1])) < 1e-6 * max(1.0, abs(numeric)) + 1e-9


def test_quantize_is_png_rounding():
    v = torch.tensor([[[0.0, 0.5 / 255, 1.49 / 255], [0.999, 1.2, -0.1]]])
    assert metrics.quantize(v).tolist() == [[[0, 1, 1], [255, 255, 0]]]


def test_fused_ssim_loss_equals_the_reference():
    """The fused D-SSIM kernel (the trainer's default) against the reference one (edgs.ssim)."""
    a, b = _pair(4)
    x = torch.from_numpy(a.astype(np.float32) / 255).requires_grad_(True)
    y = torch.from_numpy(b.astype(np.float32) / 255)
    ours = losses.d_ssim(x, y, use_fused=False)
    (g_ours,) = torch.autograd.grad(ours, x)
    fused = losses.d_ssim(x, y, use_fused=True)
    (g_fused,) = torch.autograd.grad(fused, x)
    assert abs(float(ours.detach()) - float(fused.detach())) < 1e-5
    assert torch.allclose(g_ours, g_fused, atol=1e-7)
