"""The AVX-512 compositing loops (csrc/composite_avx512.h) against the portable ones and a brute-force
per-pixel compositor: outputs and every gradient on random splats and on edge cases (spans touching tile
borders and the 8-lane boundary, saturating pixels, partial tiles at the image border, alpha right at
1/255 and at the 0.999 clamp, tiles without entries), and bit-identical from run to run and across
thread counts. On a CPU without AVX-512 both builds are the portable loops and the comparison is trivial."""
from __future__ import annotations

import math
import os

import pytest
import torch

from edgs.render import _build, cpu

pytestmark = pytest.mark.skipif(not cpu.available(), reason=f"CPU kernels unavailable: {cpu.unavailable_reason()}")

ALPHA_MIN = 1.0 / 255.0


@pytest.fixture(scope="module")
def portable_library():
    return _build.build_library(_build.source_dir(), defines=_build.PORTABLE_COMPOSITING)


def test_the_avx512_loops_are_built_where_the_cpu_has_them():
    flags = _build._cpu_flags().split()
    if all(f in flags for f in ("avx512f", "avx512vl", "avx512bw")) and "EDGS_PORTABLE_COMPOSITING" not in os.environ:
        assert _build.compositing_path() == "avx512"
    assert _build.compositing_path(_build.PORTABLE_COMPOSITING) == "portable"


def splats(n, width, height, seed, channels=3, log_scale=(math.log(0.5), math.log(9.0)), opacity=(0.02, 0.98),
           centres=None):
    """Random 2D splats: dict of [1, n, ...] float32 tensors as cpu.composite takes them (means2d in pixels,
    conics of covariance + 0.3 I, radii 3.33 sigma, distinct depths)."""
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([width, height]) if centres is None \
        else centres.to(torch.float64)
    s = torch.exp(torch.empty(n, 2, dtype=torch.float64).uniform_(*log_scale, generator=g))
    theta = torch.rand(n, generator=g, dtype=torch.float64) * math.pi
    cos, sin = torch.cos(theta), torch.sin(theta)
    cxx = cos**2 * s[:, 0] ** 2 + sin**2 * s[:, 1] ** 2 + 0.3
    cyy = sin**2 * s[:, 0] ** 2 + cos**2 * s[:, 1] ** 2 + 0.3
    cxy = cos * sin * (s[:, 0] ** 2 - s[:, 1] ** 2)
    det = cxx * cyy - cxy**2
    conics = torch.stack([cyy / det, -cxy / det, cxx / det], -1)
    radii = torch.ceil(3.33 * torch.sqrt(torch.stack([cxx, cyy], -1))).to(torch.int32)
    opac = torch.empty(n, dtype=torch.float64).uniform_(*opacity, generator=g)
    depths = torch.randperm(n, generator=g).to(torch.float64) + 1.0
    colors = torch.rand(n, channels, generator=g, dtype=torch.float64)
    out = dict(means2d=means, conics=conics, colors=colors, opacities=opac, depths=depths, radii=radii)
    return {k: v.float()[None] if v.is_floating_point() else v[None] for k, v in out.items()}


def composite(scene, width, height, background, weights_seed=3):
    """Outputs and the gradients of a fixed random linear loss w.r.t. means2d, conics, colours, opacities."""
    leaves = {k: scene[k].clone().requires_grad_(True) for k in ("means2d", "conics", "colors", "opacities")}
    C, D = scene["colors"].shape[0], scene["colors"].shape[-1]
    bg = None if background is None else torch.full((C, D), background)
    colors, alphas = cpu.composite(leaves["means2d"], leaves["conics"], leaves["colors"], leaves["opacities"],
                                   scene["depths"], scene["radii"], width, height, backgrounds=bg)
    g = torch.Generator().manual_seed(weights_seed)
    loss = (colors * torch.randn(colors.shape, generator=g)).sum() + (alphas * torch.randn(alphas.shape, generator=g)).sum()
    grads = torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)
    return [colors.detach(), alphas.detach()] + [torch.zeros_like(v) if d is None else d for v, d in zip(leaves.values(), grads)]


def brute_force(scene, width, height, background):
    """Per-pixel front-to-back blending in float64 over every splat (the rasteriser's rules: skip sigma < 0
    and alpha < 1/255, alpha <= 0.999, stop before the splat that takes T to <= 1e-4), camera by camera."""
    outs = [brute_force_camera({k: v[c].double() for k, v in scene.items()}, width, height, background)
            for c in range(scene["colors"].shape[0])]
    return torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])


def brute_force_camera(s, width, height, background):
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64) + 0.5, torch.arange(width, dtype=torch.float64) + 0.5,
                            indexing="ij")
    T = torch.ones(height, width, dtype=torch.float64)
    open_ = torch.ones(height, width, dtype=torch.bool)
    C = torch.zeros(height, width, s["colors"].shape[-1], dtype=torch.float64)
    for i in torch.argsort(s["depths"]).tolist():
        if int(s["radii"][i].max()) <= 0:
            continue
        a, b, c = s["conics"][i].tolist()
        dx, dy = xs - s["means2d"][i, 0], ys - s["means2d"][i, 1]
        sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
        alpha = torch.clamp(s["opacities"][i] * torch.exp(-sigma), max=0.999)
        use = open_ & (sigma >= 0) & (alpha >= ALPHA_MIN)
        nxt = T * (1 - alpha)
        stop = use & (nxt <= 1e-4)
        use = use & ~stop
        C += torch.where(use, alpha * T, 0.0)[..., None] * s["colors"][i]
        T = torch.where(use, nxt, T)
        open_ = open_ & ~stop
    colors = C + (0.0 if background is None else background) * T[..., None]
    return colors[None].float(), (1 - T)[None, ..., None].float()


def edge_scenes():
    """(name, scene, width, height, background)."""
    out = [("random", splats(1500, 100, 70, seed=1), 100, 70, 0.3),
           ("random_partial_tiles", splats(400, 37, 23, seed=2, channels=4), 37, 23, None),
           ("one_channel", splats(300, 40, 40, seed=3, channels=1), 40, 40, 0.5),
           ("generic_channels", splats(300, 40, 40, seed=4, channels=2), 40, 40, None)]  # the portable loops
    # centres on tile borders and on the 8-lane boundary, thin and wide, rows from 1 to > 16 pixels
    grid = torch.tensor([[x, y] for x in (7.5, 8.0, 15.5, 16.0, 16.5, 24.0, 31.9, 32.0) for y in (0.0, 8.0, 15.5, 16.0)])
    out.append(("tile_borders", splats(len(grid), 48, 33, seed=5, centres=grid, log_scale=(math.log(0.3), math.log(12.0))),
                48, 33, 0.2))
    # saturation: opaque wide splats, T reaches 1e-4 after a few
    out.append(("saturating", splats(250, 64, 48, seed=6, opacity=(0.9, 0.99), log_scale=(math.log(3.0), math.log(15.0))),
                64, 48, 0.7))
    # alpha at the thresholds: splats centred on pixel centres with opacity (= alpha there) a few ulp
    # around 1/255, and above the 0.999 clamp
    centres = torch.tensor([[x + 0.5, y + 0.5] for y in range(2, 30, 4) for x in range(2, 30, 3)], dtype=torch.float64)
    near = splats(len(centres), 32, 32, seed=7, centres=centres, log_scale=(math.log(0.5), math.log(4.0)))
    k = torch.arange(len(centres)) % 9 - 4
    near["opacities"] = torch.where(k == 4, torch.tensor(0.9995), (ALPHA_MIN * (1 + k * 2.0**-22)).float())[None].float()
    out.append(("alpha_thresholds", near, 32, 32, 0.1))
    # two cameras (the tiles of the second one after the first one's)
    two = [splats(500, 50, 30, seed=s) for s in (13, 14)]
    out.append(("two_cameras", {k: torch.cat([two[0][k], two[1][k]]) for k in two[0]}, 50, 30, 0.6))
    # the right tiles have no entries; one splat has zero radii (not visible)
    sparse = splats(120, 96, 40, seed=8, centres=torch.rand(120, 2, generator=torch.Generator().manual_seed(9)) * torch.tensor([20.0, 40.0]))
    sparse["radii"][0, 0] = 0
    out.append(("empty_tiles", sparse, 96, 40, 0.4))
    return out


SCENES = edge_scenes()


@pytest.mark.parametrize("name,scene,width,height,background", SCENES, ids=[s[0] for s in SCENES])
def test_avx512_matches_the_portable_loops_and_a_brute_force_compositor(name, scene, width, height, background,
                                                                       portable_library):
    fast = composite(scene, width, height, background)
    with cpu.use_library(portable_library):
        portable = composite(scene, width, height, background)
    labels = ["colours", "alphas", "d means2d", "d conics", "d colours", "d opacities"]
    for label, a, b in zip(labels, fast, portable):
        scale = float(b.abs().max().clamp_min(1e-6))
        assert float((a - b).abs().max()) <= 1e-5 * scale + 1e-7, (name, label, float((a - b).abs().max()), scale)
    assert float(fast[5].abs().max()) > 0  # the gradients are not trivially zero
    colors, alphas = brute_force(scene, width, height, background)
    assert float((fast[0] - colors).abs().max()) <= 2e-4, name
    assert float((fast[1] - alphas).abs().max()) <= 2e-4, name
    if name == "saturating":
        assert float(alphas.max()) > 1 - 1e-3  # pixels did reach the stopping transmittance


def test_avx512_backward_gradients_match_float64_finite_differences():
    """The float32 AVX-512 gradients of a smooth loss against central differences of the float64 (portable)
    kernels: an oracle independent of both float32 code paths."""
    scene = splats(60, 40, 36, seed=11, opacity=(0.1, 0.6), log_scale=(math.log(1.5), math.log(6.0)))
    fast = composite(scene, 40, 36, 0.3)
    scene64 = {k: v.double() if v.is_floating_point() else v for k, v in scene.items()}

    def loss(s):
        colors, alphas = cpu.composite(s["means2d"], s["conics"], s["colors"], s["opacities"], s["depths"], s["radii"],
                                       40, 36, backgrounds=torch.full((1, 3), 0.3, dtype=torch.float64))
        g = torch.Generator().manual_seed(3)
        return float((colors * torch.randn(colors.shape, generator=g).double()).sum()
                     + (alphas * torch.randn(alphas.shape, generator=g).double()).sum())

    eps = 1e-5
    for key, grad in (("means2d", fast[2]), ("opacities", fast[5]), ("colors", fast[4])):
        flat = grad.reshape(-1)
        for index in torch.argsort(flat.abs(), descending=True)[:6].tolist():
            plus = {k: v.clone() for k, v in scene64.items()}
            minus = {k: v.clone() for k, v in scene64.items()}
            plus[key].view(-1)[index] += eps
            minus[key].view(-1)[index] -= eps
            numeric = (loss(plus) - loss(minus)) / (2 * eps)
            assert abs(float(flat[index]) - numeric) <= 2e-3 * abs(numeric) + 1e-4, (key, index, float(flat[index]), numeric)


def test_avx512_path_is_bit_identical_run_to_run_and_across_thread_counts():
    scene = splats(2500, 96, 80, seed=12)
    first = composite(scene, 96, 80, 0.2)
    for threads in (None, "1", "3"):
        if threads:
            os.environ["EDGS_NUM_THREADS"] = threads
        try:
            again = composite(scene, 96, 80, 0.2)
        finally:
            os.environ.pop("EDGS_NUM_THREADS", None)
        assert all(torch.equal(a, b) for a, b in zip(first, again)), threads
