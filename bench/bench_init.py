"""Benchmarks and measurements of the EDGS initialisation on generated scenes.

    python bench/bench_init.py speed      [--views 100 --size 400 --samples 20000]
    python bench/bench_init.py distances  [--views 40 --size 256 --refs 8]
    python bench/bench_init.py scale      [--views 24 --size 256 --refs 6 --steps 0]
    python bench/bench_init.py ablations  [--views 40 --size 256 --refs 8]

speed: time per stage and peak memory of a full init (images rendered beforehand, not timed).
distances: the paper's Frobenius camera distance vs the scale-aware one, with the scene
    expressed at several world scales: accuracy (fraction of points within 0.5 % of the
    world's extent of the true surface, and within 0.5 % of the 3DGS camera extent) and
    coverage of the visible true surface.
scale: sigma = k * depth / focal for several k: PSNR of the initial Gaussians rendered
    into the held-out views (and after --steps training steps when > 0).
ablations: multi-view refinement, SH mode, filters and sampling variants.
Results are printed as JSON lines; the machine is shared, so timings are noisy.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edgs.init.config import InitConfig  # noqa: E402
from edgs.init.pipeline import initialize  # noqa: E402


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2  # Linux: KiB


def make(views: int, size: int, seed: int = 0, height: int | None = None):
    from edgs.scene.synthetic import generate_scene

    scene, world = generate_scene(n_views=views, width=size, height=height or size, seed=seed)
    t0 = time.perf_counter()
    for i in range(len(scene.cameras)):
        scene.image(i)
    return scene, world, time.perf_counter() - t0


def make_scattered(views: int, size: int, seed: int = 0):
    """The generated world seen by cameras at random positions (radius 2.4-4) looking at random
    points of the objects' box: viewing direction and position vary independently, unlike
    the ring of make_cameras. Built from edgs.scene.synthetic's pieces (no new scene generator)."""
    import math
    from pathlib import Path as _P

    from edgs.scene.cameras import Camera, Normalization
    from edgs.scene.scene import Scene
    from edgs.scene.synthetic import every_nth_split, look_at, make_world

    world = make_world(seed)
    rng = np.random.default_rng(seed + 101)
    f = size / 2 / math.tan(math.radians(30))
    cams = []
    for i in range(views):
        az, el, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.1, 0.8), rng.uniform(2.4, 4.0)
        centre = r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = rng.uniform(-1.0, 1.0, 3) * np.array([1.0, 1.0, 0.5])
        cams.append(Camera(f"view_{i:03d}.png", size, size, f, f, size / 2 + 2, size / 2 - 3, look_at(centre, target)))
    train, test = every_nth_split(views, 8)
    scene = Scene(cameras=cams, train_ids=train, test_ids=test, format="generated", root=_P("<scattered>"),
                  background=np.ones(3), normalization=Normalization.from_cameras([cams[i] for i in train]),
                  image_loader=lambda cam: world.render(cam)[0])
    for i in range(views):
        scene.image(i)
    return scene, world


def scaled_scene(scene, factor: float):
    """The same scene with the world scaled by `factor` (images shared)."""
    cams = []
    for c in scene.cameras:
        w2c = c.world_to_camera.copy()
        w2c[:3, 3] *= factor
        cams.append(dataclasses.replace(c, world_to_camera=w2c))
    out = dataclasses.replace(scene, cameras=cams, points=None)
    out._cache = scene._cache
    return out


def quality(world, scene, means: np.ndarray, factor: float = 1.0, seed: int = 0) -> dict:
    """Accuracy against world.distance and coverage of the visible true surface.

    scene: the unscaled scene; means: points in a world scaled by `factor`."""
    from scipy.spatial import cKDTree

    X = means / factor
    lo, hi = world.bounds
    diag = float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))
    extent = scene.extent  # `scene` is the unscaled one
    d = np.abs(world.distance(X))
    surf, _ = world.sample_surface(20000, seed=seed + 11)
    seen = np.zeros(len(surf), bool)
    for cam in scene.train_cameras:  # `scene` is the unscaled one
        seen |= world.visible(cam, surf, tolerance=1e-3)
    nn, _ = cKDTree(X).query(surf[seen])
    return {
        "points": int(len(X)),
        "acc_world_0.5pct": float((d < 0.005 * diag).mean()),
        "acc_camera_extent_0.5pct": float((d < 0.005 * extent).mean()),
        "median_error": float(np.median(d)),
        "coverage_5pct_extent": float((nn < 0.05 * extent).mean()),
    }


def cmd_speed(args) -> None:
    scene, _, render_s = make(args.views, args.size)
    rss_before = peak_rss_gb()
    cfg = InitConfig(num_neighbours=2, samples_per_reference=args.samples)
    cpu0 = time.process_time()
    res = initialize(scene, cfg, progress=True)
    cpu = time.process_time() - cpu0
    load = open("/proc/loadavg").read().split()[:3]
    out = {"bench": "speed", "views": args.views, "size": args.size, "train_views": len(scene.train_ids),
           "references": len(res.info["references"]), "pairs_matched": res.info["pairs_matched"],
           "gaussians": len(res.gaussians), "seconds": {k: round(v, 2) for k, v in res.seconds.items()},
           "process_cpu_seconds": round(cpu, 1), "loadavg_1_5_15_after": load,
           "render_seconds_untimed": round(render_s, 1), "peak_rss_gb_before_init": round(rss_before, 2),
           "peak_rss_gb": round(peak_rss_gb(), 2)}
    print(json.dumps(out), flush=True)


def cmd_distances(args) -> None:
    if args.layout == "ring":
        scene, world, _ = make(args.views, args.size)
    else:
        scene, world = make_scattered(args.views, args.size)
    for factor in args.factors:
        s = scaled_scene(scene, factor)
        for distance in ("frobenius", "scale_aware"):
            cfg = InitConfig(num_references=args.refs, samples_per_reference=args.samples, neighbour_distance=distance)
            res = initialize(s, cfg, progress=False)
            q = quality(world, scene, res.gaussians.means.double().numpy(), factor)
            if args.psnr:
                q["init_psnr_test"] = round(render_psnr(res.gaussians, s, s.test_ids), 3)
            print(json.dumps({"bench": "distances", "layout": args.layout, "world_scale": factor, "distance": distance,
                              "references": res.info["references"], **q}), flush=True)


def render_psnr(gaussians, scene, ids) -> float:
    import torch

    from edgs.render import rasterize

    vals = []
    for i in ids:
        cam = scene.cameras[i]
        rgb, _, _ = rasterize(
            gaussians.means, gaussians.quats, torch.exp(gaussians.log_scales), torch.sigmoid(gaussians.opacity_logits),
            gaussians.colors, torch.from_numpy(cam.world_to_camera).float()[None], torch.from_numpy(cam.K).float()[None],
            cam.width, cam.height, sh_degree=3, backgrounds=torch.from_numpy(np.asarray(scene.background)).float()[None],
        )
        mse = float(((rgb[0].clamp(0, 1).numpy() - scene.image(i)) ** 2).mean())
        vals.append(-10 * np.log10(max(mse, 1e-12)))
    return float(np.mean(vals))


def cmd_scale(args) -> None:
    import torch

    scene, world, _ = make(args.views, args.size)
    cfg = InitConfig(num_references=args.refs, samples_per_reference=args.samples)
    base = initialize(scene, cfg, progress=False)
    for k in args.ks:
        g = dataclasses.replace(base.gaussians, log_scales=base.gaussians.log_scales + float(np.log(k / cfg.scale_k)))
        row = {"bench": "scale", "k": k, "gaussians": len(g), "init_psnr_test": round(render_psnr(g, scene, scene.test_ids), 3)}
        if args.steps > 0:
            row.update(short_training(scene, k, args))
        print(json.dumps(row), flush=True)


def short_training(scene, k: float, args) -> dict:
    import tempfile

    from edgs.train.config import EvalConfig, InitSpec, TrainConfig
    from edgs.train.trainer import train

    with tempfile.TemporaryDirectory() as tmp:
        init = InitSpec(method="edgs", edgs={"num_references": args.refs, "samples_per_reference": args.samples,
                                             "scale_k": k})
        cfg = TrainConfig(out=tmp, steps=args.steps, init=init, device="cpu", scale_schedule=True,
                          checkpoint_every=0, eval=EvalConfig(steps=[args.steps], convergence_views=4,
                                                              save_renders=False))
        t0 = time.perf_counter()
        metrics = train(cfg, scene=scene, progress=False, log=lambda *a, **kw: None)
        return {"steps": args.steps, "train_seconds": round(time.perf_counter() - t0, 1),
                "test": metrics.get("test"), "final_gaussians": metrics.get("num_gaussians")}


def cmd_ablations(args) -> None:
    scene, world, _ = make(args.views, args.size)
    variants = {
        "default": {}, "multiview_refine": {"multiview_refine": True}, "no_conf_filter": {"use_confidence_filter": False},
        "no_reproj_filter": {"use_reprojection_filter": False}, "confidence_sampling": {"sampling": "confidence"},
        "sh_paper_mode": {"sh_rest_mode": "paper"}, "no_sh_fit": {"fit_sh": False},
    }
    for name, kw in variants.items():
        cfg = InitConfig(num_references=args.refs, samples_per_reference=args.samples, **kw)
        t0 = time.perf_counter()
        res = initialize(scene, cfg, progress=False)
        q = quality(world, scene, res.gaussians.means.double().numpy())
        print(json.dumps({"bench": "ablations", "variant": name, "seconds": round(time.perf_counter() - t0, 1),
                          "init_psnr_test": round(render_psnr(res.gaussians, scene, scene.test_ids), 3), **q}), flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["speed", "distances", "scale", "ablations"])
    p.add_argument("--views", type=int, default=None)
    p.add_argument("--size", type=int, default=None)
    p.add_argument("--refs", type=int, default=8)
    p.add_argument("--samples", type=int, default=None)
    p.add_argument("--factors", type=float, nargs="+", default=[0.02, 1.0, 50.0])
    p.add_argument("--ks", type=float, nargs="+", default=[0.25, 0.5, 1.0, 2.0, 4.0])
    p.add_argument("--steps", type=int, default=0)
    p.add_argument("--psnr", action="store_true", help="distances: also render the init into the test views")
    p.add_argument("--layout", choices=["ring", "scattered"], default="ring", help="camera layout (distances)")
    args = p.parse_args()
    defaults = {"speed": (100, 400, 20000), "distances": (40, 256, 5000), "scale": (24, 256, 10000),
                "ablations": (40, 256, 5000)}[args.what]
    args.views = args.views or defaults[0]
    args.size = args.size or defaults[1]
    args.samples = args.samples or defaults[2]
    {"speed": cmd_speed, "distances": cmd_distances, "scale": cmd_scale, "ablations": cmd_ablations}[args.what](args)


if __name__ == "__main__":
    main()
