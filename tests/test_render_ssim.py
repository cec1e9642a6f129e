"""Fused SSIM against the reference SSIM (edgs.ssim), an independent numpy SSIM and float64 finite differences."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from edgs.render import cpu
from edgs.render import ssim as render_ssim
from edgs.render.ssim import dssim, fused_ssim, reference_ssim

pytestmark = pytest.mark.skipif(not cpu.available(), reason="CPU kernels unavailable")


def images(shape, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(shape, generator=g, dtype=torch.float64)
    b = (a + 0.15 * torch.randn(shape, generator=g, dtype=torch.float64)).clamp(0, 1)
    return a.to(dtype), b.to(dtype)


def numpy_ssim(x, y):
    """Direct windowed sums with explicit zero padding (independent of torch conv)."""
    xs = np.arange(11) - 5
    w1 = np.exp(-(xs**2) / (2 * 1.5**2))
    w = np.outer(w1, w1) / w1.sum() ** 2
    H, W = x.shape

    def filt(img):
        pad = np.pad(img, 5)
        out = np.zeros_like(img)
        for i in range(11):
            for j in range(11):
                out += w[i, j] * pad[i:i + H, j:j + W]
        return out

    mu1, mu2 = filt(x), filt(y)
    s11, s22, s12 = filt(x * x) - mu1**2, filt(y * y) - mu2**2, filt(x * y) - mu1 * mu2
    c1, c2 = 0.01**2, 0.03**2
    return (((2 * mu1 * mu2 + c1) * (2 * s12 + c2)) / ((mu1**2 + mu2**2 + c1) * (s11 + s22 + c2))).mean()


# widths: one 32-column block of the vertical filter plus a tail, a tail only, blocks only (64), two blocks and a
# tail under a window taller than the image (7 rows)
@pytest.mark.parametrize("shape", [(1, 3, 37, 50), (2, 1, 16, 9), (3, 40, 64), (1, 1, 7, 70)])
def test_fused_ssim_matches_the_reference_and_numpy(shape):
    a, b = images(shape, torch.float64)
    x1 = a.clone().requires_grad_(True)
    x2 = a.clone().requires_grad_(True)
    s1 = fused_ssim(x1, b)
    s2 = reference_ssim(x2, b)
    s1.backward()
    s2.backward()
    assert abs(float((s1 - s2).detach())) < 1e-12
    torch.testing.assert_close(x1.grad, x2.grad, rtol=1e-9, atol=1e-14)
    planes_a = a.reshape(-1, shape[-2], shape[-1]).numpy()
    planes_b = b.reshape(-1, shape[-2], shape[-1]).numpy()
    ref = np.mean([numpy_ssim(pa, pb) for pa, pb in zip(planes_a, planes_b)])
    assert abs(s1.item() - ref) < 1e-12
    assert abs(s2.item() - ref) < 1e-12


def test_fused_ssim_without_the_kernels_is_the_reference(monkeypatch):
    """CPUs without the compiled kernels (and CUDA tensors) get edgs.ssim's values and gradient, and no
    gradient reaches the target."""
    a, b = images((2, 3, 21, 19), torch.float32, seed=4)
    x1, x2 = a.clone().requires_grad_(True), a.clone().requires_grad_(True)
    target = b.clone().requires_grad_(True)
    expected = reference_ssim(x2, b)
    expected.backward()
    monkeypatch.setattr(render_ssim.cpu, "available", lambda: False)
    got = fused_ssim(x1, target)
    got.backward()
    assert torch.equal(got.detach(), expected.detach()) and torch.equal(x1.grad, x2.grad)
    assert target.grad is None


def test_fused_ssim_float32_and_identity():
    a, b = images((1, 3, 96, 128), torch.float32, seed=1)
    x1 = a.clone().requires_grad_(True)
    x2 = a.double().clone().requires_grad_(True)
    dssim(x1, b).backward()
    dssim(x2, b.double()).backward()
    assert abs(float(fused_ssim(a, b)) - float(reference_ssim(a.double(), b.double()))) < 1e-5
    assert float((x1.grad.double() - x2.grad).abs().max() / x2.grad.abs().max()) < 1e-4
    assert abs(float(fused_ssim(a, a)) - 1.0) < 1e-5


def test_fused_ssim_finite_differences_float64():
    a, b = images((1, 2, 14, 17), torch.float64, seed=2)
    x = a.clone().requires_grad_(True)
    fused_ssim(x, b).backward()
    eps = 1e-6
    gen = torch.Generator().manual_seed(0)
    for idx in torch.randperm(a.numel(), generator=gen)[:15].tolist():
        plus, minus = a.clone().reshape(-1), a.clone().reshape(-1)
        plus[idx] += eps
        minus[idx] -= eps
        fd = (fused_ssim(plus.reshape(a.shape), b) - fused_ssim(minus.reshape(a.shape), b)) / (2 * eps)
        assert abs(float(fd) - float(x.grad.reshape(-1)[idx])) < 1e-8


def test_fused_ssim_deterministic():
    a, b = images((1, 3, 70, 90), torch.float32, seed=3)
    g = []
    for _ in range(2):
        x = a.clone().requires_grad_(True)
        s = fused_ssim(x, b)
        s.backward()
        g.append((s.detach(), x.grad))
    assert torch.equal(g[0][0], g[1][0]) and torch.equal(g[0][1], g[1][1])
