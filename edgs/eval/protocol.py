"""The 3DGS evaluation protocol: render the test views, save 8-bit PNGs, score those files.

Layout written under OUT (a run folder):
    test/renders/<name>.png   the render, quantised like an 8-bit PNG writer does
    test/gt/<name>.png        the ground truth the metrics compare against (also 8-bit)
and `evaluate_views` returns {"test": {"psnr","ssim","lpips"}, "per_view": [...], "lpips_reason"...}.
"""
from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Mapping

import imageio.v3 as iio
import numpy as np
import torch

from edgs.eval import metrics
from edgs.scene.cameras import Camera


def _safe_name(name: str) -> str:
    stem = Path(name).stem if Path(name).suffix else Path(name).name
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem)


def write_png(path: Path, image_uint8: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    iio.imwrite(tmp, image_uint8)
    os.replace(tmp, path)


def read_png(path: Path) -> np.ndarray:
    image = iio.imread(path)
    return image[..., :3]


def evaluate_views(
    params: Mapping[str, torch.Tensor],
    cameras: list[Camera],
    images: list[np.ndarray],
    sh_degree: int,
    background,
    out_dir: str | Path | None,
    lpips=None,
    lpips_reason: str = "",
    progress: bool = False,
) -> dict:
    """Render `cameras`, save PNGs under out_dir/test (when out_dir), score the 8-bit images.

    images: float (H, W, 3) ground truths in [0, 1] (or uint8), one per camera.
    lpips: an edgs.eval.lpips.LpipsMetric or None (then lpips is null and `lpips_reason` is kept).
    """
    from edgs.train.rendering import render_image

    if not cameras:
        return {"test": {"psnr": None, "ssim": None, "lpips": None}, "per_view": [],
                "num_views": 0, "reason": "scene has no test views"}
    out = Path(out_dir) / "test" if out_dir is not None else None
    per_view = []
    t0 = time.perf_counter()
    iterator = zip(cameras, images)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(list(iterator), desc="eval", leave=False)
    for camera, gt in iterator:
        render = metrics.quantize(render_image(params, camera, sh_degree, background))
        gt8 = gt if np.asarray(gt).dtype == np.uint8 else metrics.quantize(torch.from_numpy(np.asarray(gt)))
        if out is not None:
            name = _safe_name(camera.name) + ".png"
            write_png(out / "renders" / name, render)
            write_png(out / "gt" / name, gt8)
            render, gt8 = read_png(out / "renders" / name), read_png(out / "gt" / name)
        row = {"name": camera.name, "psnr": metrics.psnr(render, gt8), "ssim": metrics.ssim(render, gt8)}
        row["lpips"] = lpips(render, gt8) if lpips is not None else None
        per_view.append(row)
    result = {
        "test": {
            "psnr": _mean([r["psnr"] for r in per_view]),
            "ssim": _mean([r["ssim"] for r in per_view]),
            "lpips": _mean([r["lpips"] for r in per_view]) if lpips is not None else None,
        },
        "per_view": per_view,
        "num_views": len(per_view),
        "seconds": time.perf_counter() - t0,
    }
    if lpips is None:
        result["lpips_reason"] = lpips_reason or "LPIPS not computed"
    return result


def _mean(values):
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def evaluate_run_dir(run_dir: str | Path, lpips_weights: str = "", device: str = "auto",
                     progress: bool = True) -> dict:
    """Re-evaluate a finished run: its config.yaml, point_cloud.ply and the scene it names.

    Renders in the world frame of the scene; rewrites test/ and updates metrics.json
    (the training timings already there are kept).
    """
    import json

    from edgs.errors import EdgsError
    from edgs.io.ply import read_ply
    from edgs.train.config import load_config
    from edgs.train.rendering import gaussians_to_params
    from edgs.train.trainer import load_world_scene, pick_device, resolve_background, write_json

    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise EdgsError(f"{run_dir}: not a run folder (no config.yaml)")
    ply = run_dir / "point_cloud.ply"
    if not ply.is_file():
        raise EdgsError(f"{run_dir}: no point_cloud.ply (the run did not finish; resume it with --resume)")
    config = load_config(run_dir / "config.yaml")
    scene = load_world_scene(config)
    device = pick_device(device if device != "auto" else config.device)
    try:
        gaussians = read_ply(ply)
    except ValueError as exc:
        raise EdgsError(str(exc)) from exc
    params = gaussians_to_params(gaussians, device)
    from edgs.eval.lpips import build_lpips

    lpips, reason = build_lpips(lpips_weights or config.eval.lpips_weights, config.eval.lpips_input_range, device)
    cameras = scene.test_cameras
    images = [scene.image(i) for i in scene.test_ids]
    result = evaluate_views(params, cameras, images, gaussians.sh_degree, resolve_background(config.background, scene),
                            run_dir,
                            lpips, reason, progress)
    metrics_path = run_dir / "metrics.json"
    previous = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    previous.update({k: v for k, v in result.items() if k != "seconds"})
    previous["num_gaussians"] = len(gaussians)
    previous["eval_seconds"] = result["seconds"]
    if lpips is not None:
        previous.pop("lpips_reason", None)
    write_json(metrics_path, previous)
    return previous
