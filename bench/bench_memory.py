"""Peak memory of a training step and of the EDGS initialisation, one subprocess per size.

    python bench/bench_memory.py train --sizes 1e6,2e6,3.6e6 --width 1216 --height 832
    python bench/bench_memory.py init --refs 50,100,180 --samples 20000 --width 1216 --height 832 \
        --scene /tmp/edgs_mem_scene --views 206

train: N random Gaussians (SH degree 3, in front of the camera, 1-5 px on screen) and the trainer's step: the
CPU rasteriser, 0.8 L1 + 0.2 D-SSIM, backward and one Adam per parameter group, 3 steps (Adam's state exists
from the first). init: edgs.init.initialize on a generated scene (written once to --scene), all training
images cached as the trainer does. Each size runs alone in a fresh interpreter; its peak is the kernel's
high-water mark VmHWM (/proc/self/status), the interpreter with torch and edgs imported (baseline) included.
Prints one row per size with the estimate of edgs.memory next to it, and writes --json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's edgs, in the children too
GIB = 1024 ** 3


def proc_status_bytes(key: str) -> int:
    """A kB value of /proc/self/status (VmHWM: peak resident set, VmRSS: current) in bytes."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(key)


def random_gaussians(n: int, width: int, height: int, sh_degree: int = 3, seed: int = 0):
    """N Gaussians uniformly in the view frustum of `camera_for(width, height)` at depth 2-6, isotropic
    sigma 0.002-0.008 (about 1-5 px at focal = width), random SH of `sh_degree`, opacity 0.1-0.9."""
    import torch

    from edgs.gaussians import Gaussians

    gen = torch.Generator().manual_seed(seed)
    z = 2.0 + 4.0 * torch.rand(n, generator=gen)
    x = (torch.rand(n, generator=gen) - 0.5) * z
    y = (torch.rand(n, generator=gen) - 0.5) * z * height / width
    means = torch.stack([x, y, z], 1)
    g = Gaussians.create(means, torch.rand(n, 3, generator=gen), 0.002 + 0.006 * torch.rand(n, generator=gen),
                         opacity=0.5, sh_degree=sh_degree,
                         shN=0.1 * torch.randn(n, (sh_degree + 1) ** 2 - 1, 3, generator=gen))
    g.opacity_logits = torch.logit(0.1 + 0.8 * torch.rand(n, generator=gen))
    return g


def camera_for(width: int, height: int):
    """A pinhole at the origin looking down +z, focal = width px."""
    import numpy as np

    from edgs.scene.cameras import Camera

    return Camera("bench", width, height, float(width), float(width), width / 2, height / 2, np.eye(4))


def child_train(args) -> dict:
    import torch

    from edgs.train.config import TrainConfig
    from edgs.train.losses import photometric_loss
    from edgs.train.rendering import gaussians_to_params, render

    cfg = TrainConfig()
    camera = camera_for(args.width, args.height)
    degree = args.sh_degree
    render(gaussians_to_params(random_gaussians(64, 64, 48, degree), "cpu"), camera_for(64, 48), degree,
           torch.zeros(3))  # kernels built and loaded before the baseline
    baseline = proc_status_bytes("VmRSS")
    params = gaussians_to_params(random_gaussians(args.size, args.width, args.height, degree), "cpu")
    optimizers = [torch.optim.Adam([{"params": [p], "lr": 1e-3}], eps=cfg.optim.eps, fused=cfg.optim.fused_adam)
                  for p in params.values()]
    target = torch.rand(args.height, args.width, 3, generator=torch.Generator().manual_seed(1))
    cached = [torch.rand(args.height, args.width, 3) for _ in range(args.cached_images)]
    seconds = []
    for _ in range(args.steps):
        t0 = time.perf_counter()
        image, _, info = render(params, camera, degree, torch.zeros(3))
        loss, _ = photometric_loss(image, target, cfg.loss.ssim_lambda, cfg.loss.fused_ssim)
        loss.backward()
        for opt in optimizers:
            opt.step()
            opt.zero_grad(set_to_none=True)
        seconds.append(time.perf_counter() - t0)
        visible = int((info["radii"] > 0).all(-1).sum())
        del image, info, loss
    return {"what": "train", "size": args.size, "width": args.width, "height": args.height, "sh_degree": degree,
            "cached_images": len(cached), "visible": visible, "step_seconds": sorted(seconds)[len(seconds) // 2],
            "baseline_bytes": baseline, "peak_bytes": proc_status_bytes("VmHWM")}


def ensure_scene(path: Path, views: int, width: int, height: int) -> Path:
    """The generated COLMAP scene at `path` (written when missing; ~3 s per 1 MP view here)."""
    from edgs.scene.synthetic import write_scene

    if not (path / "colmap" / "sparse" / "0").is_dir():
        write_scene(path, n_views=views, width=width, height=height, seed=0, formats=("colmap",), supersample=1)
    return path / "colmap"


def child_init(args) -> dict:
    from edgs.init.config import InitConfig
    from edgs.init.pipeline import initialize
    from edgs.scene.loaders import load_scene

    scene = load_scene(args.scene_dir).normalized()
    baseline = proc_status_bytes("VmRSS")
    t0 = time.perf_counter()
    config = InitConfig(num_references=int(args.refs), samples_per_reference=args.samples)
    result = initialize(scene, config, progress=False, background=(0.0, 0.0, 0.0))
    cam = scene.train_cameras[0]
    return {"what": "init", "refs": int(args.refs), "samples": args.samples, "size": len(result.gaussians),
            "fill_holes": config.fill_holes, "fill_gate_views": config.fill_gate_views,
            "width": cam.width, "height": cam.height, "train_images": len(scene.train_ids),
            "cached_images": len(scene._cache), "seconds": time.perf_counter() - t0,
            "baseline_bytes": baseline, "peak_bytes": proc_status_bytes("VmHWM")}


def init_row_estimate(row: dict):
    """edgs.memory's estimate for an init row (the InitConfig defaults apart from refs and samples)."""
    from edgs import memory
    from edgs.init.config import InitConfig

    config = InitConfig(num_references=row["refs"], samples_per_reference=row["samples"])
    return memory.init_config_estimate(config, row["width"], row["height"], row["train_images"])


def estimate(row: dict) -> int:
    from edgs import memory

    if row["what"] == "train":
        est = memory.estimate_training(row["size"], row["width"], row["height"], row["sh_degree"], row["cached_images"])
    else:
        est = init_row_estimate(row)
    return est.total


def run_child(argv: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", *argv], capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"child {' '.join(argv)} failed ({out.returncode}):\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("what", choices=["train", "init"])
    p.add_argument("--sizes", default="1e6,2e6,3.6e6", help="train: Gaussian counts")
    p.add_argument("--refs", default="50,100,180", help="init: reference-view budgets")
    p.add_argument("--samples", type=int, default=20_000, help="init: samples per reference")
    p.add_argument("--width", type=int, default=1216)
    p.add_argument("--height", type=int, default=832)
    p.add_argument("--steps", type=int, default=3, help="train: steps per size")
    p.add_argument("--sh-degree", type=int, default=3, help="train: SH degree of the Gaussians")
    p.add_argument("--cached-images", type=int, default=0, help="train: extra (H, W, 3) float32 images held")
    p.add_argument("--scene", default="/tmp/edgs_mem_scene", help="init: generated scene folder (made if missing)")
    p.add_argument("--views", type=int, default=206, help="init: views of the generated scene (7/8 train)")
    p.add_argument("--json", default=None, help="also write the rows here")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--size", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--scene-dir", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        import edgs  # noqa: F401  (OMP_WAIT_POLICY before torch)

        print(json.dumps(child_train(args) if args.what == "train" else child_init(args)))
        return
    common = ["--width", str(args.width), "--height", str(args.height)]
    if args.what == "train":
        jobs = [[*common, "--size", str(int(float(s))), "--steps", str(args.steps), "--sh-degree", str(args.sh_degree),
                 "--cached-images", str(args.cached_images)] for s in args.sizes.split(",")]
    else:
        scene_dir = ensure_scene(Path(args.scene), args.views, args.width, args.height)
        jobs = [[*common, "--scene-dir", str(scene_dir), "--refs", r, "--samples", str(args.samples)]
                for r in args.refs.split(",")]
    rows = []
    print(f"{'what':5} {'gaussians':>10} {'image':>10} {'peak GiB':>9} {'baseline':>9} {'estimate':>9} {'est/peak':>8}")
    for job in jobs:
        row = run_child([args.what, *job])
        row["estimate_bytes"] = estimate(row)
        rows.append(row)
        print(f"{row['what']:5} {row['size']:>10} {row['width']:>5}x{row['height']:<4} {row['peak_bytes'] / GIB:>9.2f} "
              f"{row['baseline_bytes'] / GIB:>9.2f} {row['estimate_bytes'] / GIB:>9.2f} "
              f"{row['estimate_bytes'] / row['peak_bytes']:>8.2f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
