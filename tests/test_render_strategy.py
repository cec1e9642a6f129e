"""gsplat's DefaultStrategy runs unchanged on the CPU with edgs.render.rasterize's info."""
from __future__ import annotations

import pytest
import torch

pytest.importorskip("gsplat")
from gsplat.strategy import DefaultStrategy  # noqa: E402

from edgs.render import cpu, rasterize  # noqa: E402

pytestmark = pytest.mark.skipif(not cpu.available(), reason="CPU kernels unavailable")


def make_params(n=400, seed=0):
    g = torch.Generator().manual_seed(seed)
    params = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(torch.randn(n, 3, generator=g) * 0.5 + torch.tensor([0.0, 0.0, 3.0])),
        "scales": torch.nn.Parameter(torch.log(torch.rand(n, 3, generator=g) * 0.05 + 0.01)),
        "quats": torch.nn.Parameter(torch.randn(n, 4, generator=g)),
        "opacities": torch.nn.Parameter(torch.randn(n, generator=g)),
        "sh0": torch.nn.Parameter(torch.randn(n, 1, 3, generator=g) * 0.5),
        "shN": torch.nn.Parameter(torch.zeros(n, 15, 3)),
    })
    optimizers = {k: torch.optim.Adam([p], lr=1e-3) for k, p in params.items()}
    return params, optimizers


@pytest.mark.parametrize("packed,absgrad", [(False, False), (True, False), (False, True)])
def test_default_strategy_steps_on_cpu(packed, absgrad):
    params, optimizers = make_params()
    strategy = DefaultStrategy(refine_start_iter=1, refine_every=3, grow_grad2d=1e-7, reset_every=1000,
                               refine_scale2d_stop_iter=100, absgrad=absgrad, verbose=False)
    strategy.check_sanity(params, optimizers)
    state = strategy.initialize_state(scene_scale=1.0)
    viewmats = torch.eye(4)[None].repeat(2, 1, 1)
    viewmats[1, :3, 3] = torch.tensor([0.2, 0.0, 0.1])
    Ks = torch.tensor([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])[None].repeat(2, 1, 1)
    target = torch.rand(2, 48, 64, 3, generator=torch.Generator().manual_seed(1))
    n_start = len(params["means"])
    for step in range(4):
        colors = torch.cat([params["sh0"], params["shN"]], dim=1)
        render, _, info = rasterize(params["means"], params["quats"], torch.exp(params["scales"]),
                                    torch.sigmoid(params["opacities"]), colors, viewmats, Ks, 64, 48, sh_degree=3,
                                    packed=packed, absgrad=absgrad)
        strategy.step_pre_backward(params, optimizers, state, step, info)
        (render - target).abs().mean().backward()
        assert info["means2d"].grad is not None and float(info["means2d"].grad.abs().sum()) > 0
        if absgrad:
            assert info["means2d"].absgrad.shape == info["means2d"].shape
        n_before = len(params["means"])
        strategy.step_post_backward(params, optimizers, state, step, info, packed=packed)
        if step == 0:
            assert float(state["grad2d"].sum()) > 0 and int(state["count"].max()) == 2  # seen by both cameras
            assert float(state["radii"].max()) > 0
        for opt in optimizers.values():
            opt.step()
            opt.zero_grad(set_to_none=True)
        if step == 3:  # refine step: tiny grow threshold -> every visible Gaussian duplicated or split
            assert len(params["means"]) > n_before
    assert len(params["means"]) > n_start
    assert all(len(p) == len(params["means"]) for p in params.values())
