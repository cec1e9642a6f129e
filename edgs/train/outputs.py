"""What a run measures and writes: the convergence curve and checkpoints during training, the exported
model and metrics.json at the end (file names: edgs.io.run_folder)."""
from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import torch

from edgs.gaussians import Gaussians, num_sh_bases
from edgs.io.files import atomic_path
from edgs.train.config import TrainConfig
from edgs.train.rendering import params_to_gaussians, render_image

CONVERGENCE_COLUMNS = ["step", "seconds", "loss", "psnr", "ssim", "num_gaussians"]


# -- the convergence curve ------------------------------------------------------------
def eval_steps(config: TrainConfig) -> set[int]:
    """Steps after which the curve gets a row: config.eval.steps (exact, never scaled), every
    config.eval.every steps (-1: steps // 20, or steps // 10 under a time budget, whose evaluations
    come out of the training time) and the last step."""
    steps = {int(s) for s in config.eval.steps if 0 < s <= config.steps}
    points = 10 if config.time_budget else 20
    every = config.eval.every if config.eval.every >= 0 else max(1, config.steps // points)
    if every > 0:
        steps |= set(range(every, config.steps + 1, every))
    steps.add(config.steps)
    return steps


def convergence_views(test_ids: list[int], count: int) -> list[int]:
    """Up to `count` test view indices spread evenly over `test_ids` (all of them when count <= 0)."""
    if count <= 0 or len(test_ids) <= count:
        return list(test_ids)
    return [test_ids[int(i)] for i in np.linspace(0, len(test_ids) - 1, count).round().astype(int)]


@torch.no_grad()
def quick_eval(params, scene, view_ids: list[int], sh_degree: int, background_rgb) -> dict:
    """Mean PSNR (dB) / SSIM over the views `view_ids` of `scene`, rendered in memory and quantised to
    8 bit like a PNG; None for both when there are no views."""
    from edgs.eval import metrics

    if not view_ids:
        return {"psnr": None, "ssim": None}
    psnrs, ssims = [], []
    for i in view_ids:
        render8 = metrics.quantize(render_image(params, scene.cameras[i], sh_degree, background_rgb))
        gt8 = metrics.quantize(torch.from_numpy(scene.image(i)))
        psnrs.append(metrics.psnr(render8, gt8))
        ssims.append(metrics.ssim(render8, gt8))
    return {"psnr": float(np.mean(psnrs)), "ssim": float(np.mean(ssims))}


def write_convergence(path: str | Path, history: list[dict]) -> None:
    """convergence.csv (CONVERGENCE_COLUMNS; None as an empty cell), atomically."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=CONVERGENCE_COLUMNS)
        writer.writeheader()
        for row in history:
            writer.writerow({k: ("" if row[k] is None else row[k]) for k in CONVERGENCE_COLUMNS})


# -- checkpoints ----------------------------------------------------------------------
def write_checkpoint(folder: Path, step: int, payload: dict, keep: int) -> Path:
    """FOLDER/ckpt_<step>.pt (atomic, edgs.io.checkpoint), then drop the oldest beyond the newest `keep`
    (at least 1); returns the new checkpoint's path."""
    from edgs.io.checkpoint import save_checkpoint

    path = save_checkpoint(Path(folder) / f"ckpt_{step:07d}.pt", payload)
    old = sorted(Path(folder).glob("ckpt_*.pt"))
    for stale in old[: max(0, len(old) - max(1, keep))]:
        if stale != path:
            stale.unlink(missing_ok=True)
    return path


# -- the end of a run -----------------------------------------------------------------
def export_gaussians(params, sh_degree: int) -> Gaussians:
    """The live Gaussians (CPU) with the SH bands above `sh_degree` zeroed, so that any viewer (which
    renders all bands of the .ply) shows exactly the evaluated model."""
    g = params_to_gaussians(params).to("cpu")
    keep = num_sh_bases(sh_degree) - 1
    shN = g.shN.clone()
    shN[:, keep:] = 0
    return dataclasses.replace(g, shN=shN)


def convergence_note(num_views: int) -> str:
    return ("convergence.csv: seconds = init + optimisation wall time (evaluation and checkpoint writes "
            "excluded); loss = mean training loss since the previous row; "
            f"psnr/ssim on {num_views} test view(s) quantised to 8 bit")


def run_metrics(result: dict, counts: dict, seconds: dict, labels: dict, init_info: dict, note: str) -> dict:
    """metrics.json of a finished run (the layout edgs.io.run_folder documents).

    result: evaluate_views' output; counts: num_gaussians, initial_gaussians, steps, sh_degree;
    seconds: init, train, total, stages; labels: init, strategy, device."""
    metrics = {"test": result["test"], "num_test_views": result["num_test_views"], **counts, **labels,
               "seconds": seconds, "convergence_note": note, "per_view": result["per_view"],
               "init_quality": {"matching": init_info.get("matching", {}),
                                "step0_train": init_info.get("step0_train", {})}}
    if "ran_on" in init_info:  # the EDGS init: serial, or the Dask cluster of init.edgs.workers / cluster
        metrics["init_quality"]["ran_on"] = init_info["ran_on"]
    for key in ("lpips_reason", "test_reason"):
        if key in result:
            metrics[key] = result[key]
    return metrics
