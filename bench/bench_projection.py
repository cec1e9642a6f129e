"""The projection + SH kernels alone (edgs_project_fwd_f32 / edgs_project_bwd_f32 through ctypes, buffers
allocated once): this tree's kernels against the same sources built with -DEDGS_SCALAR_PROJECTION (the
scalar float path), alternating run by run in one process; process CPU-time medians (all threads).

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_projection.py [--n 100000] [--degree 3] [--repeats 21]
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_projection.py --baseline main

--baseline REV adds git revision REV's kernels, both builds, to the rotation and prints REV / current.

Scene: bench_rasterize.random_scene (SH degree 3 coefficients, one camera, 512x384); the loss gradients
fed to the backward are all ones.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))
from bench_rasterize import random_scene, revision_sources  # noqa: E402

from edgs.render import _build, cpu  # noqa: E402

WIDTH, HEIGHT = 512, 384


def kernel_timer(n: int, degree: int):
    """A function that runs the forward then the backward kernel once and returns their CPU ms."""
    params, viewmats, Ks = random_scene(n, WIDTH, HEIGHT)
    means, quats = params["means"].detach().contiguous(), params["quats"].detach().contiguous()
    scales = torch.exp(params["log_scales"]).detach().contiguous()
    opacities = torch.sigmoid(params["opacity_logits"]).detach().contiguous()
    sh = params["sh"].detach().contiguous()
    keep = [means, quats, scales, opacities, sh, viewmats.contiguous(), Ks.contiguous()]
    outs = [torch.zeros(1, n, 2, dtype=torch.int32), torch.zeros(1, n, 2), torch.zeros(1, n), torch.zeros(1, n, 3),
            torch.zeros(1, n), torch.zeros(1, n, 3)]
    v_outs = [torch.ones(1, n, 2), torch.ones(1, n), torch.ones(1, n, 3), torch.ones(1, n), torch.ones(1, n, 3)]
    grads = [torch.zeros(n, 3), torch.zeros(n, 4), torch.zeros(n, 3), torch.zeros(n), torch.zeros_like(sh)]
    p = cpu.ptr
    args = (n, 1, p(means), p(quats), p(scales), p(opacities), p(sh), sh.shape[1], degree, 0, p(keep[5]), p(keep[6]),
            WIDTH, HEIGHT, 0.3, 0.01, 1e10, 0.0, 0, cpu.n_threads())

    def once():
        c0 = time.process_time()
        cpu.kernel("project_fwd", torch.float32)(*args, *[p(t) for t in outs])
        c1 = time.process_time()
        cpu.kernel("project_bwd", torch.float32)(*args, p(outs[0]), *[p(t) for t in v_outs], *[p(t) for t in grads])
        c2 = time.process_time()
        return 1e3 * (c1 - c0), 1e3 * (c2 - c1)

    once.keep = (keep, outs, v_outs, grads)
    return once


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--degree", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--baseline", metavar="REV", help="also time git revision REV's kernels (both builds)")
    args = ap.parse_args(argv)
    libraries = {"current": _build.build_library(_build.source_dir()),
                 "scalar": _build.build_library(_build.source_dir(), defines=_build.SCALAR_PROJECTION)}
    if args.baseline:
        folder = revision_sources(args.baseline)
        libraries[args.baseline] = _build.build_library(folder)
        libraries[f"{args.baseline} scalar"] = _build.build_library(folder, defines=_build.SCALAR_PROJECTION)
    once = kernel_timer(args.n, args.degree)
    times = {k: [] for k in libraries}
    for _ in range(args.repeats + 1):
        for name, library in libraries.items():
            with cpu.use_library(library):
                times[name].append(once())
    med = {k: [statistics.median(t[i] for t in v[1:]) for i in (0, 1)] for k, v in times.items()}
    print(f"torch {torch.__version__}, threads {cpu.n_threads()}, projection path {_build.projection_path()}, "
          f"load avg {os.getloadavg()}, N {args.n}, SH degree {args.degree}, {args.repeats} repeats")
    print("| kernels | forward CPU ms | backward CPU ms | forward+backward |")
    print("|---|---|---|---|")
    for name, (f, b) in med.items():
        print(f"| {name} | {f:.2f} | {b:.2f} | {f + b:.2f} |")
    (sf, sb), (cf, cb) = med["scalar"], med["current"]
    print(f"scalar / current: forward {sf / cf:.2f}x, backward {sb / cb:.2f}x, forward+backward "
          f"{(sf + sb) / (cf + cb):.2f}x")
    if args.baseline:
        for mine, theirs in (("current", args.baseline), ("scalar", f"{args.baseline} scalar")):
            (tf, tb), (mf, mb) = med[theirs], med[mine]
            print(f"{theirs} / {mine}: forward {tf / mf:.3f}x, backward {tb / mb:.3f}x, forward+backward "
                  f"{(tf + tb) / (mf + mb):.3f}x")


if __name__ == "__main__":
    main()
