"""The float projection + SH 8 Gaussians at a time (csrc/project_lanes.h) against the scalar float path
(built with _build.SCALAR_PROJECTION) and the float64 path: every output and gradient on random scenes
full of edge cases (opacity under 1/255, z outside near/far, det <= 0, radius_clip, off-screen and
guard-band-clamped means, antialiasing, zero quaternions, colours clamped at 0, SH degrees 0..3 with
K > nb, split and per-camera SH, 1 to 3 cameras, N with and without a tail of N % 8), and
bit-identical from run to run and across thread counts. On a CPU without AVX2 both builds are the
scalar path and the comparisons are trivial."""
from __future__ import annotations

import contextlib
import math

import pytest
import torch

from edgs.render import _build, cpu

pytestmark = pytest.mark.skipif(not cpu.available(), reason=f"CPU kernels unavailable: {cpu.unavailable_reason()}")

WIDTH, HEIGHT = 80, 60
NAMES = ("radii", "means2d", "depths", "conics", "opacities", "colors",
         "v_means", "v_quats", "v_scales", "v_opacities", "v_sh", "v_sh_rest")


@pytest.fixture(scope="module")
def scalar_library():
    return _build.build_library(_build.source_dir(), defines=_build.SCALAR_PROJECTION)


def test_the_lanes_are_built_where_the_cpu_has_avx2():
    flags = _build._cpu_flags().split()
    if all(f in flags for f in ("avx2", "fma")) and not _build._env_defines():
        assert _build.projection_path() == "lanes"
    assert _build.projection_path(_build.SCALAR_PROJECTION) == "scalar"


def cameras(C):
    """C world-to-camera matrices (camera 0 at z = -4 looking down +z, the others moved and turned about
    y) and pinhole intrinsics for WIDTH x HEIGHT, float64."""
    viewmats = torch.eye(4, dtype=torch.float64)[None].repeat(C, 1, 1)
    for c in range(C):
        a = 0.15 * c
        viewmats[c, :3, :3] = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        viewmats[c, :3, 3] = torch.tensor([0.3 * c, -0.1 * c, 4.0])
    Ks = torch.tensor([[100.0, 0, 40], [0, 95.0, 30], [0, 0, 1]], dtype=torch.float64)[None].repeat(C, 1, 1)
    return viewmats, Ks


def edge_scene(n, seed, K, zero_scales=False):
    """Random Gaussians in float64: dict of means [n,3], quats [n,4], scales [n,3], opacities [n], sh [n,K,3]."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) * 1.2
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    scales = torch.exp(torch.randn(n, 3, generator=g, dtype=torch.float64) - 2.5)
    opac = torch.rand(n, generator=g, dtype=torch.float64)
    sh = torch.randn(n, K, 3, generator=g, dtype=torch.float64) * 0.4
    sh[:, 0] *= 2.5  # many colours below 0: clamped, and their gradients masked
    i = torch.arange(n)
    quats[i % 17 == 3] = 0.0  # degenerate quaternion norm
    opac[i % 13 == 1] = 0.5 / 255  # under 1/255
    opac[i % 29 == 2] = 1 / 255  # at it (the float rounding of it)
    means[i % 11 == 4, 2] = -9.0  # behind the camera
    means[i % 23 == 5, 2] = 150.0  # beyond the far plane
    wide = i % 7 == 6  # outside the guard band (tx, ty clamped), some still on screen through their size
    means[wide, 0] = torch.where(i[wide] % 2 == 0, 9.0, -9.0).double()
    means[wide & (i % 3 == 0), 1] = 8.0
    scales[wide] *= 12.0
    far_out = i % 19 == 7  # off-screen
    means[far_out, 0] = 30.0
    if zero_scales:
        scales[i % 9 == 8] = 0.0  # S0 = 0: det <= 0 without the blur
    return {"means": means, "quats": quats, "scales": scales, "opacities": opac, "sh": sh}


def loss_weights(C, n, seed=7, skip=0):
    """Random weights [C, n, ...] of the outputs means2d, depths, conics, opacities, colors (float64); the
    first `skip` Gaussians' are 0 and the others' those of loss_weights(C, n - skip, seed)."""
    gen = torch.Generator().manual_seed(seed)
    shapes = ((C, n - skip, 2), (C, n - skip), (C, n - skip, 3), (C, n - skip), (C, n - skip, 3))
    return [torch.cat([torch.zeros(C, skip, *sh[2:], dtype=torch.float64),
                       torch.randn(sh, generator=gen, dtype=torch.float64)], 1) for sh in shapes]


def run(s, C, settings, layout, dtype, library=None, skip=0, views=None):
    """Outputs of cpu.project and the gradients of a fixed random linear loss of them (loss_weights), in
    NAMES order (absent ones as None), with the kernels of `library` (default: the package's), seen by
    cameras(C) at WIDTH x HEIGHT or by views = (viewmats [C,4,4], Ks [C,3,3], width, height)."""
    eps2d, radius_clip, antialiased, degree = settings
    viewmats, Ks, width, height = views or (*cameras(C), WIDTH, HEIGHT)
    leaves = {k: v.to(dtype).clone().requires_grad_(True) for k, v in s.items()}
    sh, rest = leaves["sh"], None
    if layout == "split":
        sh, rest = leaves["sh"][:, :1], leaves["sh"][:, 1:]
    elif layout == "per_camera":
        sh = leaves["sh"][None].expand(C, -1, -1, -1)
    elif layout == "none":
        sh = None
    with cpu.use_library(library) if library else contextlib.nullcontext():
        out = cpu.project(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"], sh,
                          viewmats.to(dtype), Ks.to(dtype), width, height, eps2d, 0.01, 100.0, radius_clip,
                          antialiased, degree, sh_rest=rest)
        n = s["means"].shape[0]
        loss = sum((o * w.to(dtype)).sum() for o, w in zip(out[1:], loss_weights(C, n, skip=skip)) if o is not None)
        wrt = [leaves[k] for k in ("means", "quats", "scales", "opacities")] + ([leaves["sh"]] if layout != "none" else [])
        grads = list(torch.autograd.grad(loss, wrt))
    if layout == "none":
        grads.append(None)
    g_sh = grads[4]
    split = [g_sh, None] if layout != "split" else [g_sh[:, :1], g_sh[:, 1:]]
    return [out[0]] + [o.detach() if o is not None else None for o in out[1:]] + grads[:4] + split


CASES = {  # name: (N, C, (eps2d, radius_clip, antialiased, sh_degree), layout, K, zero_scales)
    "three_bands_one_camera": (1003, 1, (0.3, 0.0, False, 3), "concat", 16, False),
    "split_antialiased_two_cameras": (1001, 2, (0.3, 0.0, True, 3), "split", 16, False),
    "degree1_K16_clip_no_blur": (517, 3, (0.0, 2.5, False, 1), "concat", 16, True),
    "per_camera_degree2": (203, 2, (0.3, 0.0, True, 2), "per_camera", 9, False),
    "per_camera_no_tail": (64, 3, (0.3, 0.0, False, 3), "per_camera", 16, False),
    "degree0_small": (13, 2, (0.3, 0.0, False, 0), "concat", 1, False),
    "tail_only": (5, 1, (0.1, 1.0, True, 3), "split", 16, False),
    "no_sh": (301, 2, (0.3, 0.0, True, None), "none", 1, False),
}


def _visible_pattern(radii):
    """[C, N] bool: the entry is drawn."""
    return (radii > 0).any(-1)


@pytest.mark.parametrize("name", list(CASES))
def test_lanes_match_the_scalar_float_path_and_float64(name, scalar_library):
    n, C, settings, layout, K, zero_scales = CASES[name]
    s = edge_scene(n, seed=len(name), K=K, zero_scales=zero_scales)
    lanes = run(s, C, settings, layout, torch.float32)
    scalar = run(s, C, settings, layout, torch.float32, scalar_library)
    exact = run(s, C, settings, layout, torch.float64, scalar_library)
    assert torch.equal(lanes[0], scalar[0])  # radii: the same culling and sizes
    vis_l, vis_x = _visible_pattern(lanes[0]), _visible_pattern(exact[0])
    assert 0 < int(vis_x.sum()) and (n < 100 or 0.2 < vis_x.float().mean() < 0.9)  # drawn and culled entries
    assert (vis_l != vis_x).float().mean() < 0.01
    same_entry = vis_l == vis_x  # [C, N]
    same_gaussian = same_entry.all(0)  # [N]
    for i, key in enumerate(NAMES[1:], start=1):
        a, b, x = lanes[i], scalar[i], exact[i]
        if x is None:
            assert a is None and b is None, key
            continue
        keep = same_entry if i <= 5 else same_gaussian
        a, b, x = a.double()[keep], b.double()[keep], x[keep]
        err_lanes, err_scalar = (a - x).abs(), (b - x).abs()
        # as accurate as the scalar float code: element by element up to 1e-5 of the value and of the
        # array's largest (the roundings of sums that cancel, as large as that without the blur), and in
        # the root mean square
        scale = x.abs().max()
        bound = 4 * err_scalar + 1e-5 * (x.abs() + scale)
        worst = (err_lanes - bound).argmax()
        assert bool((err_lanes <= bound).all()), (key, a.flatten()[worst], b.flatten()[worst], x.flatten()[worst])
        rms_lanes, rms_scalar = err_lanes.square().mean().sqrt(), err_scalar.square().mean().sqrt()
        assert rms_lanes <= 2 * rms_scalar + 1e-7 * scale, (key, rms_lanes, rms_scalar)


def test_the_double_path_is_the_scalar_code(scalar_library):
    s = edge_scene(203, seed=3, K=16)
    ours = run(s, 2, (0.3, 0.0, True, 3), "split", torch.float64)
    theirs = run(s, 2, (0.3, 0.0, True, 3), "split", torch.float64, scalar_library)
    for key, a, b in zip(NAMES, ours, theirs):
        assert (a is None and b is None) or torch.equal(a, b), key


def test_near_zero_view_direction_matches_the_scalar_path(scalar_library):
    """A Gaussian 1e-13 from the camera centre (near plane 0): the view direction's zero-length branch;
    float overflows there, so only the two float paths are compared (NaN where both give NaN)."""
    s = edge_scene(21, seed=5, K=16)
    s["means"][3] = torch.tensor([1e-14, -2e-14, 1e-13], dtype=torch.float64)
    s["means"][11] = torch.tensor([0.0, 0.0, 1e-13], dtype=torch.float64)
    s["scales"][[3, 11]] = 1e-20  # a finite radius at 1 / z = 1e13
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[100.0, 0, 40], [0, 95.0, 30], [0, 0, 1]])[None]
    results = []
    for library in (None, scalar_library):
        with cpu.use_library(library) if library else contextlib.nullcontext():
            leaves = {k: v.float().requires_grad_(True) for k, v in s.items()}
            out = cpu.project(leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"], leaves["sh"],
                              viewmats, Ks, WIDTH, HEIGHT, 0.3, 0.0, 100.0, 0.0, False, 3)
            loss = sum(o.nan_to_num(0, 0, 0).sum() for o in out[1:])
            results.append(list(out) + list(torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)))
    assert int(results[0][0][0, 3].max()) > 0 and int(results[0][0][0, 11].max()) > 0  # drawn
    for key, a, b in zip(NAMES, *results):
        if a is None:
            continue
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, equal_nan=True, msg=key)


def test_lanes_are_bit_identical_run_to_run_and_across_thread_counts(monkeypatch):
    s = edge_scene(1003, seed=11, K=16)
    first = run(s, 2, (0.3, 0.0, True, 3), "split", torch.float32)
    for threads in ("1", "2", "2"):
        monkeypatch.setenv("EDGS_NUM_THREADS", threads)
        again = run(s, 2, (0.3, 0.0, True, 3), "split", torch.float32)
        for key, a, b in zip(NAMES, first, again):
            assert (a is None and b is None) or torch.equal(a, b), (key, threads)


def test_a_gaussians_results_do_not_depend_on_its_index_or_on_n():
    """Lazy pruning (edgs.train.inert) compares runs with culled rows in between against the compacted
    arrays bit for bit: the block of 8 and the N % 8 tail must give a Gaussian the same bits."""
    s = edge_scene(203, seed=13, K=16)
    extra = edge_scene(5, seed=14, K=16)
    extra["opacities"][:] = 0.0  # culled rows, as lazy pruning's inert ones
    shifted = {k: torch.cat([extra[k], v]) for k, v in s.items()}
    for layout in ("split", "per_camera"):
        base = run(s, 2, (0.3, 0.0, True, 3), layout, torch.float32)
        moved = run(shifted, 2, (0.3, 0.0, True, 3), layout, torch.float32, skip=5)
        for i, (key, a, b) in enumerate(zip(NAMES, base, moved)):
            if a is None:
                continue
            b = b[:, 5:] if i <= 5 else b[5:]
            assert torch.equal(a, b), (layout, key)
