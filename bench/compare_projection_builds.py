"""Bit-for-bit comparison of the projection + SH kernels of this tree against those of another revision.

Builds the kernels (edgs/render/csrc) of this tree and of git revision --base (default main) side by side,
each twice: as load() builds them (float through the 8-lane path of project_lanes.h where the compiler
targets AVX2 + FMA) and with -DEDGS_SCALAR_PROJECTION (the scalar float path). Then runs, through
edgs.render.cpu.project and autograd, every path on both revisions' kernels and compares every output
(radii, means2d, depths, conics, opacities, colours) and every gradient (means, quats, scales, opacities,
SH, split-off SH bands) bit for bit (NaN payloads included):

    float lanes   : both default builds, float32
    float scalar  : both scalar builds, float32
    double        : both default builds and both scalar builds, float64

on the scenes of tests/test_render_projection_simd.py (CASES, with their edge cases) and on random scenes:
a grid over SH degree (none, 0-3, K > nb), cameras (1-3), antialiasing (on / off), SH layout
(concatenated, split sh0 / shN, per camera) with N in 1, 7, 8, 13, 203, 1003, 4099 (N % 8 = 0 and not),
eps2d 0.3 / 0 with zero scales / radius_clip 0 / 2.5, plus bench_rasterize.random_scene (20k Gaussians,
SH degree 3, 512x384). The loss is a fixed random linear function of the outputs, so the backward's
inputs are the same on both sides. Prints one line per path and the first differing case; exits 1 on
any difference.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/compare_projection_builds.py [--base main] [--quick]

Bit identity of gcc's output depends on the compiler and on -march=native: run it on the machine (and
compiler) whose results matter.
"""
from __future__ import annotations

import argparse
import contextlib
import itertools
import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "tests"))
from bench_rasterize import random_scene, revision_sources  # noqa: E402
from test_render_projection_simd import CASES, NAMES, cameras, edge_scene, run  # noqa: E402

from edgs.render import _build, cpu  # noqa: E402


def outputs(scene, views, settings, layout, dtype, library):
    """The projection's outputs and gradients (test_render_projection_simd.run: NAMES order, absent ones None)
    on the kernels of `library`. scene: float64 dict (edge_scene's keys); views: (viewmats [C,4,4], Ks [C,3,3],
    width, height); settings: (eps2d, radius_clip, antialiased, sh_degree)."""
    return run(scene, views[0].shape[0], settings, layout, dtype, library, views=views)


def bits(t):
    """The tensor's bits as integers (floats reinterpreted), so that NaN == NaN and -0 != +0."""
    return t.contiguous().view({torch.float32: torch.int32, torch.float64: torch.int64}.get(t.dtype, t.dtype))


def first_difference(a_list, b_list):
    """The name of the first output whose bits differ (with how many elements), or None."""
    for name, a, b in zip(NAMES, a_list, b_list):
        if (a is None) != (b is None):
            return f"{name}: present on one side only"
        if a is not None and (a.shape != b.shape or not torch.equal(bits(a), bits(b))):
            count = int((bits(a) != bits(b)).sum()) if a.shape == b.shape else -1
            return f"{name}: {count} of {a.numel()} elements differ"
    return None


def test_scenes():
    """(label, scene, views, settings, layout) of tests/test_render_projection_simd.py's CASES."""
    for name, (n, C, settings, layout, K, zero_scales) in CASES.items():
        viewmats, Ks = cameras(C)
        yield f"test case {name}", edge_scene(n, seed=len(name), K=K, zero_scales=zero_scales), \
            (viewmats, Ks, 80, 60), settings, layout


def random_scenes(quick: bool):
    """The grid of random edge scenes (see the module docstring) and bench_rasterize.random_scene."""
    sizes = (1, 7, 8, 13, 203, 1003, 4099)
    grid = itertools.product((None, 0, 1, 2, 3), (1, 2, 3), (False, True), ("concat", "split", "per_camera"))
    for i, (degree, C, antialiased, layout) in enumerate(grid):
        if quick and i % 4:
            continue
        if degree is None and layout != "concat":
            continue
        n = sizes[i % len(sizes)]
        K = 16 if degree is None or i % 3 else (degree + 1) ** 2
        zero_scales = i % 5 == 0
        settings = (0.0 if zero_scales else 0.3, 2.5 if i % 7 == 3 else 0.0, antialiased, degree)
        viewmats, Ks = cameras(C)
        yield (f"random n={n} C={C} degree={degree} K={K} aa={antialiased} {layout} zero_scales={zero_scales}",
               edge_scene(n, seed=100 + i, K=K, zero_scales=zero_scales), (viewmats, Ks, 80, 60), settings,
               "none" if degree is None else layout)
    params, viewmats, Ks = random_scene(4000 if quick else 20_000, 512, 384)
    scene = {"means": params["means"], "quats": params["quats"], "scales": params["log_scales"].exp(),
             "opacities": params["opacity_logits"].sigmoid(), "sh": params["sh"]}
    scene = {k: v.detach().double() for k, v in scene.items()}
    for antialiased, layout in ((False, "concat"), (True, "split")):
        yield f"bench random_scene aa={antialiased} {layout}", scene, (viewmats, Ks, 512, 384), \
            (0.3, 0.0, antialiased, 3), layout


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="main", help="git revision to compare against (default main)")
    ap.add_argument("--quick", action="store_true", help="a quarter of the random grid, a 4k bench scene")
    args = ap.parse_args(argv)
    base_dir = revision_sources(args.base)
    builds = {(side, kind): str(_build.build_library(src, defines=defines))
              for side, src in (("this tree", _build.source_dir()), (args.base, base_dir))
              for kind, defines in (("default", ()), ("scalar", _build.SCALAR_PROJECTION))}
    paths = {f"float {_build.projection_path(())}": ("default", torch.float32),
             "float scalar": ("scalar", torch.float32),
             "double (default build)": ("default", torch.float64),
             "double (scalar build)": ("scalar", torch.float64)}
    print(f"this tree against {args.base}; default float path: {_build.projection_path(())}; "
          f"threads {cpu.n_threads()}")
    failures = 0
    for path, (kind, dtype) in paths.items():
        cases = differing = 0
        first = None
        for label, scene, views, settings, layout in itertools.chain(test_scenes(), random_scenes(args.quick)):
            ours = outputs(scene, views, settings, layout, dtype, builds[("this tree", kind)])
            theirs = outputs(scene, views, settings, layout, dtype, builds[(args.base, kind)])
            diff = first_difference(ours, theirs)
            cases += 1
            if diff:
                differing += 1
                first = first or f"{label}: {diff}"
        failures += differing
        verdict = "bit-identical" if not differing else f"DIFFERENT in {differing}; first: {first}"
        print(f"{path}: {cases} cases, {verdict}")
    return 1 if failures else 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
