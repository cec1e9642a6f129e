"""edgs.render.rasterize: the CPU kernels against independent references.

Oracles: (1) the "reference" backend (gsplat 1.5.3's pure-torch projection and SH, a
dense per-tile torch compositor, autograd gradients), itself checked against (2) a
brute-force per-pixel sequential blending loop and (3) float64 finite differences.
"""
from __future__ import annotations

import math

import pytest
import torch

gsplat = pytest.importorskip("gsplat")

from edgs.render import rasterize  # noqa: E402
from edgs.render import cpu  # noqa: E402

pytestmark = pytest.mark.skipif(not cpu.available(), reason=f"CPU kernels unavailable: {cpu.unavailable_reason()}")


def test_gsplat_version_pinned():
    assert gsplat.__version__ == "1.5.3", "the reference calls gsplat 1.5.3's private _torch_impl"


def make_scene(n, width, height, n_cameras=1, dtype=torch.float64, seed=0, sh_degree=3, spread=0.6, scale=0.08):
    g = torch.Generator().manual_seed(seed)
    means = (torch.randn(n, 3, generator=g) * spread + torch.tensor([0.0, 0.0, 3.0])).to(dtype)
    quats = torch.randn(n, 4, generator=g).to(dtype)
    scales = (torch.rand(n, 3, generator=g) * scale + 0.005).to(dtype)
    opacities = torch.rand(n, generator=g).to(dtype)
    K = (sh_degree + 1) ** 2
    sh = (torch.randn(n, K, 3, generator=g) * 0.3).to(dtype)
    viewmats = torch.eye(4, dtype=dtype).repeat(n_cameras, 1, 1)
    for c in range(1, n_cameras):
        angle = 0.15 * c
        viewmats[c, 0, 0] = viewmats[c, 2, 2] = math.cos(angle)
        viewmats[c, 0, 2], viewmats[c, 2, 0] = math.sin(angle), -math.sin(angle)
        viewmats[c, :3, 3] = torch.tensor([0.1 * c, -0.05 * c, 0.2], dtype=dtype)
    f = 0.9 * width
    Ks = torch.tensor([[f, 0.0, width / 2 + 0.3], [0.0, f * 1.05, height / 2 - 0.2], [0.0, 0.0, 1.0]],
                      dtype=dtype).repeat(n_cameras, 1, 1)
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, colors=sh, viewmats=viewmats, Ks=Ks)


PARAMS = ("means", "quats", "scales", "opacities", "colors")


def run(scene, width, height, backend, weights_seed=7, **kw):
    """Render, backprop a fixed random linear loss of colours and alphas; returns outputs and grads."""
    leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
    kw.setdefault("sh_degree", 3)
    colors, alphas, info = rasterize(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"],
                                     leaves["colors"], scene["viewmats"], scene["Ks"], width, height,
                                     backend=backend, **kw)
    info["means2d"].retain_grad()
    g = torch.Generator().manual_seed(weights_seed)
    w_c = torch.randn(colors.shape, generator=g, dtype=torch.float64).to(colors.dtype)
    w_a = torch.randn(alphas.shape, generator=g, dtype=torch.float64).to(colors.dtype)
    ((colors * w_c).sum() + (alphas * w_a).sum()).backward()
    grads = {k: (v.grad if v.grad is not None else torch.zeros_like(v)) for k, v in leaves.items()}
    return colors.detach(), alphas.detach(), info, grads


def rel_err(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-12))


def assert_same(out_a, out_b, img_tol, grad_tol):
    ca, aa, ia, ga = out_a
    cb, ab, ib, gb = out_b
    assert ca.shape == cb.shape and aa.shape == ab.shape
    assert float((ca - cb).abs().max()) <= img_tol
    assert float((aa - ab).abs().max()) <= img_tol
    for k in PARAMS:
        assert rel_err(ga[k], gb[k]) <= grad_tol, (k, rel_err(ga[k], gb[k]))
    assert rel_err(ia["means2d"].grad, ib["means2d"].grad) <= grad_tol
    assert torch.equal((ia["radii"] > 0).all(-1), (ib["radii"] > 0).all(-1))
    assert int((ia["radii"] - ib["radii"]).abs().max()) <= 1 if ia["radii"].numel() else True


def test_cpu_matches_reference_float64_two_cameras_rgb_ed():
    scene = make_scene(400, 64, 48, n_cameras=2)
    bgs = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]], dtype=torch.float64)
    ref = run(scene, 64, 48, "reference", render_mode="RGB+ED", backgrounds=bgs)
    out = run(scene, 64, 48, "cpu", render_mode="RGB+ED", backgrounds=bgs)
    assert out[0].shape == (2, 48, 64, 4)
    assert_same(out, ref, 1e-10, 1e-8)
    assert float(ref[1].max()) > 0.5  # the scene is not empty


def test_cpu_float32_matches_reference_3k_160x120():
    scene = make_scene(3000, 160, 120, dtype=torch.float32, seed=1, spread=0.8, scale=0.05)
    scene64 = {k: v.double() for k, v in scene.items()}
    ref = run(scene64, 160, 120, "reference")
    out = run(scene, 160, 120, "cpu")
    ca, aa, _, ga = out
    cr, ar, _, gr = ref
    assert float((ca.double() - cr).abs().max()) <= 1e-5
    assert float((aa.double() - ar).abs().max()) <= 1e-5
    for k in PARAMS:
        assert rel_err(ga[k].double(), gr[k]) <= 1e-4, k


@pytest.mark.parametrize("mode", ["RGB", "D", "ED", "RGB+D"])
def test_render_modes(mode):
    scene = make_scene(150, 40, 32, seed=2)
    assert_same(run(scene, 40, 32, "cpu", render_mode=mode), run(scene, 40, 32, "reference", render_mode=mode),
                1e-10, 1e-8)


def test_depth_channel_is_weighted_depth():
    scene = make_scene(150, 40, 32, seed=3)
    d, a, info, _ = run(scene, 40, 32, "cpu", render_mode="D")
    ed, _, _, _ = run(scene, 40, 32, "cpu", render_mode="ED")
    torch.testing.assert_close(ed, d / a.clamp_min(1e-10))
    # expected depth lies within the depth range of the visible Gaussians
    vis = (info["radii"][0] > 0).all(-1)
    dep = info["depths"][0][vis]
    covered = a[..., 0] > 0.5
    assert bool((ed[..., 0][covered] >= dep.min() - 1e-9).all()) and bool((ed[..., 0][covered] <= dep.max() + 1e-9).all())


def test_antialiased_mode_and_post_activation_colours():
    scene = make_scene(200, 48, 40, n_cameras=2, seed=4)
    g = torch.Generator().manual_seed(0)
    scene["colors"] = torch.rand(2, 200, 5, generator=g, dtype=torch.float64)  # per-camera 5-channel features
    ref = run(scene, 48, 40, "reference", sh_degree=None, rasterize_mode="antialiased")
    out = run(scene, 48, 40, "cpu", sh_degree=None, rasterize_mode="antialiased")
    assert out[0].shape == (2, 40, 48, 5)
    assert_same(out, ref, 1e-10, 1e-8)


def test_per_camera_sh_coefficients():
    scene = make_scene(150, 40, 32, n_cameras=2, seed=16)
    g = torch.Generator().manual_seed(1)
    scene["colors"] = torch.randn(2, 150, 16, 3, generator=g, dtype=torch.float64) * 0.3
    assert_same(run(scene, 40, 32, "cpu"), run(scene, 40, 32, "reference"), 1e-10, 1e-8)


def test_many_feature_channels_are_chunked():
    scene = make_scene(80, 24, 20, seed=17)
    g = torch.Generator().manual_seed(2)
    scene["colors"] = torch.rand(80, 70, generator=g, dtype=torch.float64)  # > 64 channels
    assert_same(run(scene, 24, 20, "cpu", sh_degree=None), run(scene, 24, 20, "reference", sh_degree=None),
                1e-10, 1e-8)


@pytest.mark.parametrize("degree", [0, 1, 2])
def test_lower_sh_degrees_with_extra_coefficients(degree):
    scene = make_scene(120, 32, 32, seed=5)  # K = 16 coefficients, fewer used
    assert_same(run(scene, 32, 32, "cpu", sh_degree=degree), run(scene, 32, 32, "reference", sh_degree=degree),
                1e-10, 1e-8)
    _, _, _, g = run(scene, 32, 32, "cpu", sh_degree=degree)
    assert float(g["colors"][:, (degree + 1) ** 2:].abs().max()) == 0.0


def test_edge_cases_behind_near_offscreen_huge_degenerate_transparent():
    scene = make_scene(60, 40, 30, seed=6)
    m, s, o, q = scene["means"], scene["scales"], scene["opacities"], scene["quats"]
    m[0] = torch.tensor([0.0, 0.0, -2.0])      # behind the camera
    m[1] = torch.tensor([0.0, 0.0, 0.005])     # in front of the near plane (0.01)
    m[2] = torch.tensor([0.0, 0.0, 0.0101])    # just beyond it
    m[3] = torch.tensor([50.0, 0.0, 3.0])      # far off-screen
    m[4] = torch.tensor([1.7, 0.0, 3.0])       # just off-screen, its footprint reaches the image
    s[5] = torch.tensor([30.0, 30.0, 30.0])    # huge
    s[6] = 0.0                                  # degenerate: zero scale (only the eps2d blur remains)
    s[7] = torch.tensor([0.3, 0.0, 0.0])       # degenerate: a line
    o[8] = 0.0                                  # fully transparent
    o[9] = 0.5 / 255                            # below the alpha threshold
    q[10] = torch.tensor([1e-3, 0.0, 0.0, 0.0])  # tiny (unnormalised) quaternion
    out = run(scene, 40, 30, "cpu")
    ref = run(scene, 40, 30, "reference")
    assert_same(out, ref, 1e-10, 1e-8)
    radii = out[2]["radii"][0]
    for i in (0, 1, 3, 8, 9):
        assert int(radii[i].max()) == 0, i
    for i in (2, 4, 5, 6, 7):
        assert int(radii[i].min()) > 0, i
    assert all(bool(torch.isfinite(g).all()) for g in out[3].values())


def test_empty_scene_tiny_images_and_backgrounds():
    scene = make_scene(0, 8, 8)
    bg = torch.tensor([[0.25, 0.5, 0.75]], dtype=torch.float64)
    colors, alphas, info, grads = run(scene, 8, 8, "cpu", backgrounds=bg)
    assert colors.shape == (1, 8, 8, 3) and float(alphas.abs().max()) == 0.0
    torch.testing.assert_close(colors, bg[:, None, None, :].expand(1, 8, 8, 3))
    assert info["radii"].shape == (1, 0, 2) and grads["means"].shape == (0, 3)
    one = make_scene(30, 1, 1, seed=8, spread=0.2)
    assert_same(run(one, 1, 1, "cpu", backgrounds=bg), run(one, 1, 1, "reference", backgrounds=bg), 1e-10, 1e-8)
    odd = make_scene(80, 17, 33, seed=9)  # partial tiles on both axes
    assert_same(run(odd, 17, 33, "cpu"), run(odd, 17, 33, "reference"), 1e-10, 1e-8)


def test_background_gradient():
    scene = make_scene(50, 24, 20, seed=10)
    for backend in ("cpu", "reference"):
        bg = torch.tensor([[0.3, 0.6, 0.1]], dtype=torch.float64, requires_grad=True)
        colors, alphas, _ = rasterize(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                                      scene["colors"], scene["viewmats"], scene["Ks"], 24, 20, sh_degree=3,
                                      backgrounds=bg, backend=backend)
        colors.sum().backward()
        torch.testing.assert_close(bg.grad[0], (1 - alphas[0, ..., 0]).sum().expand(3))


def test_packed_mode_equals_dense():
    scene = make_scene(300, 48, 40, n_cameras=2, seed=11)
    dense = run(scene, 48, 40, "cpu")
    packed = run(scene, 48, 40, "cpu", packed=True)
    torch.testing.assert_close(packed[0], dense[0], rtol=0, atol=1e-12)
    for k in PARAMS:
        torch.testing.assert_close(packed[3][k], dense[3][k], rtol=1e-10, atol=1e-12)
    info = packed[2]
    nnz = int((dense[2]["radii"] > 0).all(-1).sum())
    assert info["means2d"].shape == (nnz, 2) and info["radii"].shape == (nnz, 2)
    assert info["camera_ids"].shape == (nnz,) and info["gaussian_ids"].shape == (nnz,)
    sel = (dense[2]["radii"] > 0).all(-1)
    torch.testing.assert_close(info["means2d"].grad, dense[2]["means2d"].grad[sel])


def test_reference_compositor_matches_bruteforce_pixel_loop():
    """Sequential per-pixel blending, written independently of the tile logic."""
    from edgs.render import reference

    scene = make_scene(25, 20, 14, seed=12, spread=0.3, scale=0.15)
    with torch.no_grad():
        colors, alphas, info = rasterize(scene["means"], scene["quats"], scene["scales"], scene["opacities"],
                                         scene["colors"], scene["viewmats"], scene["Ks"], 20, 14, sh_degree=3,
                                         backend="reference")
        rgb = reference.sh_colors_reference(scene["means"], scene["colors"], scene["viewmats"], 3)[0]
    m2d, con, opac = info["means2d"][0], info["conics"][0], info["opacities"][0]
    vis = (info["radii"][0] > 0).all(-1)
    order = torch.argsort(info["depths"][0])
    expected = torch.zeros(14, 20, 3, dtype=torch.float64)
    expected_a = torch.zeros(14, 20, dtype=torch.float64)
    for py in range(14):
        for px in range(20):
            T, acc = 1.0, torch.zeros(3, dtype=torch.float64)
            for i in order.tolist():
                if not vis[i]:
                    continue
                dx, dy = float(m2d[i, 0]) - (px + 0.5), float(m2d[i, 1]) - (py + 0.5)
                a, b, c = (float(v) for v in con[i])
                sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
                alpha = min(0.999, float(opac[i]) * math.exp(-sigma))
                if sigma < 0 or alpha < 1 / 255:
                    continue
                if T * (1 - alpha) <= 1e-4:
                    break
                acc += alpha * T * rgb[i]
                T *= 1 - alpha
            expected[py, px], expected_a[py, px] = acc, 1 - T
    torch.testing.assert_close(colors[0], expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(alphas[0, ..., 0], expected_a, rtol=0, atol=1e-12)
    assert float(expected_a.max()) > 0.9


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_gradients_match_finite_differences_float64(backend):
    scene = make_scene(6, 12, 10, seed=13, spread=0.15, scale=0.12)
    scene["opacities"] = scene["opacities"] * 0.6 + 0.2
    bg = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    g = torch.Generator().manual_seed(3)
    w_c = torch.randn(1, 10, 12, 3, generator=g, dtype=torch.float64)
    w_a = torch.randn(1, 10, 12, 1, generator=g, dtype=torch.float64)

    def loss(**override):
        p = {k: override.get(k, scene[k]) for k in PARAMS}
        c, a, _ = rasterize(p["means"], p["quats"], p["scales"], p["opacities"], p["colors"], scene["viewmats"],
                            scene["Ks"], 12, 10, sh_degree=3, backgrounds=bg, render_mode="RGB+D",
                            rasterize_mode="antialiased", backend=backend)
        return (c[..., :3] * w_c).sum() + (a * w_a).sum() + 0.1 * c[..., 3].sum()

    leaves = {k: scene[k].clone().requires_grad_(True) for k in PARAMS}
    loss(**leaves).backward()
    eps = 1e-6
    gen = torch.Generator().manual_seed(4)
    for k in PARAMS:
        flat = scene[k].reshape(-1)
        for idx in torch.randperm(flat.numel(), generator=gen)[:6].tolist():
            plus, minus = flat.clone(), flat.clone()
            plus[idx] += eps
            minus[idx] -= eps
            fd = (loss(**{k: plus.reshape(scene[k].shape)}) - loss(**{k: minus.reshape(scene[k].shape)})) / (2 * eps)
            an = leaves[k].grad.reshape(-1)[idx]
            assert abs(float(fd - an)) <= 1e-5 * max(1.0, abs(float(fd))), (k, idx, float(fd), float(an))


def test_deterministic_bit_identical_float32():
    scene = {k: v.float() for k, v in make_scene(2000, 96, 80, seed=14, spread=0.8).items()}
    a = run(scene, 96, 80, "cpu", absgrad=True)
    b = run(scene, 96, 80, "cpu", absgrad=True)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    for k in PARAMS:
        assert torch.equal(a[3][k], b[3][k]), k
    assert torch.equal(a[2]["means2d"].absgrad, b[2]["means2d"].absgrad)
    assert bool((a[2]["means2d"].absgrad >= a[2]["means2d"].grad.abs() - 1e-6).all())
    # the thread count does not change a bit either
    import os

    for threads in ("1", "3"):
        os.environ["EDGS_NUM_THREADS"] = threads
        try:
            c = run(scene, 96, 80, "cpu", absgrad=True)
        finally:
            del os.environ["EDGS_NUM_THREADS"]
        assert torch.equal(a[0], c[0]) and all(torch.equal(a[3][k], c[3][k]) for k in PARAMS)


def test_backward_without_absgrad_matches_per_pixel_sums():
    """The plain backward forms the conic and mean gradients from per-lane sums of u, u dy, u dy^2; the
    absgrad backward sums the per-pixel gradients: the same values (float64), and bit-identical on repeat."""
    scene = make_scene(1500, 96, 80, seed=15, spread=0.8)
    plain, per_pixel = run(scene, 96, 80, "cpu"), run(scene, 96, 80, "cpu", absgrad=True)
    assert_same(plain, per_pixel, 0.0, 1e-11)
    assert rel_err(plain[2]["means2d"].grad, per_pixel[2]["means2d"].grad) <= 1e-11
    scene32 = {k: v.float() for k, v in scene.items()}
    a, b = run(scene32, 96, 80, "cpu"), run(scene32, 96, 80, "cpu")
    assert all(torch.equal(a[3][k], b[3][k]) for k in PARAMS)
    assert torch.equal(a[2]["means2d"].grad, b[2]["means2d"].grad)


def split_sh_run(scene, degree, split, monkeypatch=None):
    """Render with sh0 = band 0 and shN = bands 1.. apart (sh_rest) or concatenated; outputs and gradients."""
    leaves = {k: scene[k].clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities")}
    sh0 = scene["colors"][:, :1].clone().requires_grad_(True)
    sh_n = scene["colors"][:, 1:].clone().requires_grad_(True)
    k = (degree + 1) ** 2
    colors, extra = (sh0, {"sh_rest": sh_n}) if split else (torch.cat([sh0, sh_n[:, : k - 1]], 1), {})
    c, a, _ = rasterize(*leaves.values(), colors, scene["viewmats"], scene["Ks"], 64, 48, sh_degree=degree,
                        backend="cpu", **extra)
    (0.3 * c.sum() + (c**2).sum() + a.sum()).backward()
    return [c, a, *(v.grad for v in leaves.values()), sh0.grad,
            sh_n.grad if sh_n.grad is not None else torch.zeros_like(sh_n)]


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_sh_bands_apart_equal_the_concatenation_bit_for_bit(degree, monkeypatch):
    """sh_rest (the trainer's shN read in place) gives the concatenation's render and gradients exactly, also
    through the fallback used with kernels that lack the split entry point (an earlier revision's library)."""
    from edgs.render import cpu

    scene = {k: v.float() for k, v in make_scene(800, 64, 48, seed=3).items()}
    together = split_sh_run(scene, degree, split=False)
    apart = split_sh_run(scene, degree, split=True)
    assert all(torch.equal(x, y) for x, y in zip(together, apart))
    assert float(together[0].detach().abs().max()) > 0.1  # the scene is not empty
    monkeypatch.setattr(cpu, "has_kernel", lambda name, dtype: False)
    assert all(torch.equal(x, y) for x, y in zip(together, split_sh_run(scene, degree, split=True)))


def test_radii_match_gsplat_torch_projection_for_opaque_gaussians():
    """With opacity 1 the opacity-aware extent sqrt(2 ln 255) ~ 3.329 is gsplat's 3.33 sigma."""
    from gsplat.cuda import _torch_impl

    scene = make_scene(500, 64, 48, seed=15)
    ones = torch.ones(500, dtype=torch.float64)
    radii, *_ = cpu.project(scene["means"], scene["quats"], scene["scales"], ones, None, scene["viewmats"],
                            scene["Ks"], 64, 48, 0.3, 0.01, 1e10, 0.0, False, None)
    covars, _ = _torch_impl._quat_scale_to_covar_preci(scene["quats"], scene["scales"], compute_preci=False)
    radii_t, *_ = _torch_impl._fully_fused_projection(scene["means"], covars, scene["viewmats"], scene["Ks"], 64, 48)
    assert int((radii - radii_t).abs().max()) <= 1
    assert float((radii != radii_t).float().mean()) < 0.02


def test_bad_inputs_raise_edgs_error():
    from edgs.errors import EdgsError

    scene = make_scene(10, 8, 8)
    with pytest.raises(EdgsError):
        rasterize(scene["means"], scene["quats"][:5], scene["scales"], scene["opacities"], scene["colors"],
                  scene["viewmats"], scene["Ks"], 8, 8, sh_degree=3)
    with pytest.raises(EdgsError):
        rasterize(scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["colors"],
                  scene["viewmats"], scene["Ks"], 8, 8, sh_degree=3, render_mode="RGBD")
    with pytest.raises(EdgsError):
        rasterize(scene["means"], scene["quats"], scene["scales"], scene["opacities"], scene["colors"],
                  scene["viewmats"], scene["Ks"], 8, 8, sh_degree=3, backend="gsplat")


def test_fallback_without_compiled_kernels_uses_reference(tmp_path):
    """No compiler (simulated): backend='auto'/'cpu' warns and renders with the torch reference."""
    import subprocess
    import sys

    code = (
        "import warnings, torch\n"
        "from edgs.render import rasterize, cpu\n"
        "assert not cpu.available()\n"
        "m = torch.tensor([[0.0, 0.0, 2.0]]); q = torch.tensor([[1.0, 0, 0, 0]]); s = torch.full((1, 3), 0.1)\n"
        "K = torch.tensor([[[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]]])\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    c, a, _ = rasterize(m, q, s, torch.tensor([0.9]), torch.ones(1, 3), torch.eye(4)[None], K, 16, 16)\n"
        "assert any('reference' in str(x.message) for x in w)\n"
        "assert float(a.max()) > 0.5\n"
        "print('ok')\n"
    )
    env = dict(__import__("os").environ, EDGS_DISABLE_KERNELS="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr[-2000:]
