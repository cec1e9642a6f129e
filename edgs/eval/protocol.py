"""The 3DGS evaluation protocol: render the test views, save 8-bit PNGs, score those files.

Layout written under OUT (a run folder):
    test/renders/<name>.png   the render, quantised like an 8-bit PNG writer does
    test/gt/<name>.png        the ground truth the metrics compare against (also 8-bit)
and `evaluate_views` returns the metrics.json entries {"test": {"psnr","ssim","lpips"}, "per_view": [...],
"num_test_views", "lpips_reason" (LPIPS null), "test_reason" (no test views)} plus "seconds".
"""
from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Mapping

import imageio.v3 as iio
import numpy as np
import torch

from edgs.eval import metrics
from edgs.io.files import write_image
from edgs.scene.cameras import Camera


def _safe_name(name: str) -> str:
    stem = Path(name).stem if Path(name).suffix else Path(name).name
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in stem)


def read_png(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a PNG (an alpha channel is dropped)."""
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
                "num_test_views": 0, "test_reason": "scene has no test views", "seconds": 0.0}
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
            write_image(out / "renders" / name, render)
            write_image(out / "gt" / name, gt8)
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
        "num_test_views": len(per_view),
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

    Renders in the world frame of the scene; rewrites test/ and updates metrics.json (the training
    timings already there are kept; old key names are brought to today's layout). Returns metrics.json.
    """
    from edgs.device import pick_device
    from edgs.eval.lpips import build_lpips
    from edgs.io import run_folder
    from edgs.scene.scene import resolve_background
    from edgs.train.rendering import gaussians_to_params

    config = run_folder.read_run_config(run_dir)
    gaussians = run_folder.read_run_gaussians(run_dir)
    scene = run_folder.load_world_scene(config)
    device = pick_device(device if device != "auto" else config.device)
    params = gaussians_to_params(gaussians, device)
    lpips, reason = build_lpips(lpips_weights or config.eval.lpips_weights, config.eval.lpips_input_range, device)
    images = [scene.image(i) for i in scene.test_ids]
    result = evaluate_views(params, scene.test_cameras, images, gaussians.sh_degree,
                            resolve_background(config.background, scene), run_dir, lpips, reason, progress)
    metrics_json = run_folder.read_metrics(run_dir)
    metrics_json.update({k: v for k, v in result.items() if k != "seconds"})
    metrics_json["num_gaussians"] = len(gaussians)
    metrics_json["eval_seconds"] = result["seconds"]
    if lpips is not None:
        metrics_json.pop("lpips_reason", None)
    run_folder.write_metrics(run_dir, metrics_json)
    return metrics_json
