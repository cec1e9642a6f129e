"""The compositing kernels alone (raster_fwd, raster_bwd: no projection, binning or torch around them) on a
real saved state, this tree's against a baseline library, alternating call by call in one process.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_composite.py --scene ../shared/scenes/fern --data-factor 8 \\
        --ply runs/bench2/runs/main/fern/edgs/train/point_cloud.ply --baseline portable [--repeats 9] [--threads 1]

--baseline REV as in bench_rasterize.py (a git revision, or `portable`: this tree with the portable loops).
The first 4 training views are projected once with SH degree 3 and binned once; each repeat runs the
forward then the backward (a fixed random output gradient) of every view with both libraries, the order of
the two alternating repeat by repeat. Prints the per-view sums of the median and of the minimum process
CPU ms, their ratios, and whether the outputs and gradients of the two libraries are bit-identical.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import statistics
import tempfile
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from bench_rasterize import baseline_library  # noqa: E402


def view_calls(scene: str, ply: str, data_factor: int | None, views: int = 4):
    """Per view: (forward, backward, outputs) closures over projected and binned inputs; each takes the
    bound kernels of a library (cpu.bind)."""
    from edgs.render import cpu
    from edgs.train.config import TrainConfig
    from edgs.train.rendering import camera_tensors
    from edgs.train.trainer import Trainer

    factor = {"data_factor": data_factor} if data_factor else {}
    config = TrainConfig(scene=scene, steps=30_000, out=tempfile.mkdtemp(prefix="edgs-bench-comp-"), **factor)
    config.init.method, config.init.ply_path = "ply", ply
    trainer = Trainer(config, progress=False, log=lambda *a, **k: None)
    trainer.setup()
    p = {k: v.detach() for k, v in trainer.params.items()}
    gen = torch.Generator().manual_seed(0)
    calls = []
    for view in trainer.scene.train_ids[:views]:
        cam = trainer.scene.cameras[view]
        viewmats, Ks = camera_tensors([cam], "cpu")
        W, H = cam.width, cam.height
        with torch.no_grad():
            radii, m2d, dep, con, opa, col = cpu.project(
                p["means"], p["quats"], torch.exp(p["scales"]), torch.sigmoid(p["opacities"]),
                torch.cat([p["sh0"], p["shN"]], 1), viewmats, Ks, W, H, 0.3, 0.01, 1e10, 0.0, False, 3)
        ins = [t.reshape(-1, k).contiguous() for t, k in ((m2d, 2), (con, 3), (col, 3))] + [opa.reshape(-1).contiguous()]
        rad = radii.to(torch.int32).reshape(-1, 2).contiguous()
        bg = trainer.background.reshape(1, 3).float().contiguous()
        offsets, tile_list = cpu.bin_tiles(ins[0], rad, dep.reshape(-1).contiguous(), None, 1, ins[0].shape[0], W, H,
                                           ins[1], ins[3])
        calls.append(_closures(W, H, offsets, tile_list, ins, rad, bg, gen))
    return calls


def _closures(W, H, offsets, tile_list, ins, rad, bg, gen):
    from edgs.render.cpu import ptr

    M, n_isect = ins[0].shape[0], tile_list.numel()
    outs = [torch.empty(1, H, W, 3), torch.empty(1, H, W, 1), torch.empty(1, H, W), torch.empty(1, H, W, dtype=torch.int32)]
    v_colors, v_alphas = torch.randn(1, H, W, 3, generator=gen) * 1e-3, torch.randn(1, H, W, 1, generator=gen) * 1e-3
    grads = [torch.empty(n_isect * 9), torch.zeros(M, 2), torch.zeros(M, 3), torch.zeros(M), torch.zeros(M, 3)]
    common = [W, H, ptr(offsets), ptr(tile_list), *[ptr(t) for t in ins], ptr(rad), ptr(bg), 1]
    inputs = (offsets, tile_list, ins, rad, bg)  # the closures hold them: common has only their pointers

    def forward(fns):
        assert inputs
        fns[("raster_fwd", "f32")](1, 3, *common, *[ptr(t) for t in outs])

    def backward(fns):
        for t in grads[1:]:
            t.zero_()
        fns[("raster_bwd", "f32")](1, 3, *common, n_isect, ptr(v_colors), ptr(v_alphas), ptr(outs[2]), ptr(outs[3]), 0,
                                   *[ptr(t) for t in grads], None)

    return forward, backward, lambda: [t.clone() for t in outs + grads[1:]]


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", required=True)
    ap.add_argument("--ply", required=True)
    ap.add_argument("--data-factor", type=int, default=None)
    ap.add_argument("--baseline", default="portable")
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--threads", type=int, default=1, help="kernel threads (EDGS_NUM_THREADS)")
    args = ap.parse_args(argv)
    os.environ["EDGS_NUM_THREADS"] = str(args.threads)
    from edgs.render import _build, cpu

    libraries = {"current": cpu.bind(ctypes.CDLL(str(_build.build_library(_build.source_dir())))),
                 args.baseline: cpu.bind(ctypes.CDLL(baseline_library(args.baseline)))}
    print(f"current ({_build.compositing_path()} compositing) against {args.baseline}; threads {args.threads}, "
          f"load avg {os.getloadavg()}")
    calls = view_calls(args.scene, args.ply, args.data_factor)
    times: dict = {}
    same = True
    for repeat in range(args.repeats + 1):
        sides = list(libraries) if repeat % 2 == 0 else list(libraries)[::-1]
        for view, (forward, backward, outputs) in enumerate(calls):
            results = {}
            for side in sides:
                for kind, fn in (("forward", forward), ("backward", backward)):
                    c0 = time.process_time()
                    fn(libraries[side])
                    times.setdefault((side, kind, view), []).append(1e3 * (time.process_time() - c0))
                results[side] = outputs()
            same = same and all(torch.equal(a, b) for a, b in zip(*results.values()))
        if repeat == 0:
            times.clear()  # warm-up
    for stat in (statistics.median, min):
        total: dict = {}
        for (side, kind, _), values in times.items():
            total[(side, kind)] = total.get((side, kind), 0.0) + stat(values)
        parts = [f"{kind} {total[('current', kind)]:.1f} / {total[(args.baseline, kind)]:.1f} CPU ms "
                 f"(speedup {total[(args.baseline, kind)] / total[('current', kind)]:.2f}x)" for kind in ("forward", "backward")]
        print(f"{stat.__name__} over {args.repeats}, sum of {len(calls)} views, current / {args.baseline}: " + "; ".join(parts))
    print(f"outputs and gradients bit-identical: {same}; load avg {os.getloadavg()}")


if __name__ == "__main__":
    main()
