"""A run folder (`edgs train --out RUN`): the names of its files and how they are read back.

    config.yaml          every value of the run (TrainConfig)
    checkpoints/         ckpt_<step>.pt (see edgs.io.checkpoint)
    convergence.csv      step, seconds, loss, psnr, ssim, num_gaussians at each evaluation step
    psnr_over_time.png   test PSNR against wall time
    point_cloud.ply      the trained Gaussians, world frame, 3DGS layout
    test/renders, test/gt  8-bit PNGs the final metrics are computed from
    metrics.json         final metrics: test {psnr, ssim, lpips}, per_view, num_test_views, test_reason
                         (only when there are no test views), lpips_reason (only when LPIPS is null),
                         counts, per-stage seconds

metrics.json has one layout, written by the trainer and updated by `edgs eval`; run folders written
before it was unified carry `num_views` / `reason` (from `edgs eval`): `read_metrics` renames them.
"""
from __future__ import annotations

from pathlib import Path

from edgs.errors import EdgsError
from edgs.io.files import write_json

CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.json"
PLY_FILE = "point_cloud.ply"
CONVERGENCE_FILE = "convergence.csv"
CHECKPOINT_DIR = "checkpoints"

# old metrics.json key -> the key written today
RENAMED_METRICS_KEYS = {"num_views": "num_test_views", "reason": "test_reason"}


def load_world_scene(config):
    """The scene a TrainConfig names (config.scene at config.data_factor), in its world frame."""
    if not config.scene:
        raise EdgsError("no scene given")
    from edgs.scene import load_scene

    edgs = config.init.edgs if config.init.method == "edgs" else {}
    # an init on Dask workers: they load the images themselves, from the scene's absolute path
    path = Path(config.scene).resolve() if edgs.get("workers") or edgs.get("cluster") else config.scene
    return load_scene(path, format=config.scene_format or None, data_factor=config.data_factor)


def upgrade_metrics(metrics: dict) -> dict:
    """`metrics` with the old keys renamed (in place; returned). A value under an old key was written by
    `edgs eval` after the trainer's, so it wins."""
    for old, new in RENAMED_METRICS_KEYS.items():
        if old in metrics:
            metrics[new] = metrics.pop(old)
    return metrics


def read_metrics(run_dir: str | Path) -> dict:
    """RUN/metrics.json in today's layout; {} when the run has none yet."""
    import json

    path = Path(run_dir) / METRICS_FILE
    if not path.is_file():
        return {}
    return upgrade_metrics(json.loads(path.read_text()))


def write_metrics(run_dir: str | Path, metrics: dict) -> Path:
    """Write RUN/metrics.json atomically."""
    return write_json(Path(run_dir) / METRICS_FILE, metrics)


def read_run_config(run_dir: str | Path):
    """The TrainConfig of a run folder (EdgsError when it is not one)."""
    from edgs.train.config import load_config

    path = Path(run_dir) / CONFIG_FILE
    if not path.is_file():
        raise EdgsError(f"{run_dir}: not a run folder (no {CONFIG_FILE})")
    return load_config(path)


def read_run_gaussians(run_dir: str | Path):
    """The trained Gaussians of a finished run (world frame; EdgsError when the run did not finish)."""
    from edgs.io.ply import read_ply

    path = Path(run_dir) / PLY_FILE
    if not path.is_file():
        raise EdgsError(f"{run_dir}: no {PLY_FILE} (the run did not finish; resume it with --resume)")
    try:
        return read_ply(path)
    except ValueError as exc:
        raise EdgsError(str(exc)) from exc
