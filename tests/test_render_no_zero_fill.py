"""The projection kernels write every row of their outputs (radii, every gradient), so the bindings pass
uninitialised buffers (edgs.render.cpu._alloc): the results equal those of zero-filled buffers even when
the memory handed out was full of NaN (culled Gaussians, SH bands past the degree, per-camera SH)."""
from __future__ import annotations

import pytest
import torch

from edgs.render import cpu
from edgs.render.rasterize import rasterize

pytestmark = pytest.mark.skipif(not cpu.available(), reason="no C++ compiler for the CPU kernels")


def _scene(n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * 0.6
    means[: n // 5, 2] = -3.0  # behind the camera: culled
    viewmats = torch.eye(4)[None].repeat(2, 1, 1)
    viewmats[:, 2, 3] = 2.5
    viewmats[1, 0, 3] = 0.3
    Ks = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])[None].repeat(2, 1, 1)
    opacities = torch.rand(n, generator=g)
    opacities[n // 5: n // 4] = 0.001  # under 1/255: culled
    return {"means": means, "quats": torch.randn(n, 4, generator=g), "scales": torch.rand(n, 3, generator=g) * 0.1,
            "opacities": opacities, "sh": torch.randn(n, 16, 3, generator=g) * 0.3, "viewmats": viewmats, "Ks": Ks}


def _gradients(s, split: bool, per_camera: bool):
    leaves = {k: v.clone().requires_grad_(True) for k, v in s.items() if k not in ("viewmats", "Ks")}
    sh = leaves["sh"]
    if per_camera:
        colors, rest = sh[None].expand(2, -1, -1, -1).contiguous(), None
    elif split:
        colors, rest = sh[:, :1], sh[:, 1:]
    else:
        colors, rest = sh, None
    for _ in range(4):  # hand the allocator NaN-filled blocks of the buffers' sizes
        junk = [torch.full(shape, float("nan")) for shape in ((300, 3), (300, 4), (300,), (300, 16, 3), (300, 15, 3),
                                                              (2, 300, 16, 3), (2, 300, 2))]
        del junk
    rgb, alpha, info = rasterize(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"], colors,
                                 s["viewmats"], s["Ks"], 64, 48, sh_degree=1, sh_rest=rest, backend="cpu")
    (rgb.square().sum() + alpha.sum()).backward()
    return info["radii"], {k: v.grad for k, v in leaves.items()}


@pytest.mark.parametrize("split,per_camera", [(True, False), (False, False), (False, True)])
def test_uninitialised_buffers_give_the_zero_filled_results(monkeypatch, split, per_camera):
    s = _scene()
    radii, grads = _gradients(s, split, per_camera)
    monkeypatch.setitem(cpu._fns, "features", 0)  # as with an earlier revision's kernels: zero-filled buffers
    radii_ref, grads_ref = _gradients(s, split, per_camera)
    assert torch.equal(radii, radii_ref)
    assert bool((radii[:, : 60] == 0).all())  # the culled ones
    for name in grads:
        assert torch.equal(grads[name], grads_ref[name]), name
    assert bool((grads["sh"][:, 4:] == 0).all())  # bands past degree 1
    assert bool((grads["means"][: 60] == 0).all())
