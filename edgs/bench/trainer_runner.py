"""The real runner: one bench job = one `edgs.train.trainer.Trainer` run.

What the harness adds around the trainer:
* step thresholds of the authors' 30k schedule scaled to the budget (`scale_schedule`,
  SH degree interval scaled the same way), curve evaluation every `budget.eval_every` steps;
* init post-processing (noise, duplication): the init is built here in the trainer's
  normalised frame with the trainer's own `initial_gaussians`, perturbed, mapped to the world
  frame and handed to the trainer (`Trainer(initial=...)`, the path of an --init ply:PATH file
  without the file); its time is added to the trainer's;
* sparse views: the scene is loaded here and its train split thinned uniformly;
* Gaussian motion: a `MotionTracker` fed by the trainer's per-step callback.
"""
from __future__ import annotations

import dataclasses
import math
import shutil
import time
from pathlib import Path

import numpy as np

from edgs.bench.curves import read_convergence_csv
from edgs.bench.initpost import add_noise, duplicate
from edgs.bench.motion import MotionTracker
from edgs.bench.runner import Job
from edgs.errors import EdgsError

# harness option -> edgs.init.config.InitConfig field
INIT_OPTION_NAMES = {
    "num_refs": "num_references",
    "neighbours": "num_neighbours",
    "matches_per_ref": "samples_per_reference",
    "matcher": "matcher",
    "confidence_filter": "use_confidence_filter",
    "reprojection_filter": "use_reprojection_filter",
    "sh_init": "fit_sh",
    "sampling": "sampling",
}


def init_config_overrides(edgs_recipe: dict) -> dict:
    """Harness EDGS options -> InitConfig keyword arguments ("default" matcher = InitConfig's)."""
    out = {}
    for key, value in edgs_recipe.items():
        if key not in INIT_OPTION_NAMES:
            raise EdgsError(f"bench: unknown EDGS init option '{key}'")
        if key == "matcher" and value == "default":
            continue
        out[INIT_OPTION_NAMES[key]] = value
    return out


def uniform_subset(ids: list[int], n: int) -> list[int]:
    """n indices spread uniformly over `ids` (all of them when n >= len(ids))."""
    if n <= 0 or n >= len(ids):
        return list(ids)
    picks = np.linspace(0, len(ids) - 1, n).round().astype(int)
    return [ids[i] for i in sorted(set(picks.tolist()))]


class TrainerRunner:
    """Runs bench jobs with the package's trainer (Python API)."""

    def __init__(self, device: str = "auto", progress: bool = False, log=None) -> None:
        self.device = device
        self.progress = progress
        self.log = log or (lambda *a, **k: None)

    def capabilities(self) -> dict:
        caps = {}
        try:
            from edgs.init.matchers.roma import resolve_weights

            resolve_weights()
            caps["roma"] = (True, "")
        except EdgsError as exc:
            caps["roma"] = (False, str(exc))
        except ImportError as exc:
            caps["roma"] = (False, f"RoMa matcher not available in this build ({exc})")
        return caps

    # -- config -----------------------------------------------------------------------
    def train_config(self, job: Job):
        from edgs.train.config import EvalConfig, InitSpec, StrategyConfig, TrainConfig

        recipe, budget = job.recipe(), job.budget
        init = InitSpec(method=recipe["init"], num_random=recipe.get("random_points", budget.random_points),
                        edgs=init_config_overrides(recipe["edgs"]) if "edgs" in recipe else {})
        if init.edgs and self.device not in ("", "auto", "cpu"):
            init.edgs["device"] = self.device
        cfg = TrainConfig(
            scene=job.scene.path, out=str(job.run_dir / "train"), data_factor=job.scene.data_factor,
            steps=budget.steps, seed=budget.seed, device=self.device, scale_schedule=True,
            checkpoint_every=0, init=init, strategy=StrategyConfig(name=recipe["strategy"]),
            eval=EvalConfig(steps=[], every=budget.eval_every, convergence_views=budget.convergence_views,
                            save_renders=False),
        )
        return cfg  # scale_schedule also scales the SH-degree interval (1000 -> 1000 x steps / 30000)

    # -- the job ----------------------------------------------------------------------
    def __call__(self, job: Job) -> dict:
        from edgs.io.run_folder import load_world_scene
        from edgs.train.trainer import Trainer

        recipe = job.recipe()
        if job.run_dir.exists():  # a stale, unfinished run: start clean
            shutil.rmtree(job.run_dir)
        job.run_dir.mkdir(parents=True)
        cfg = self.train_config(job)
        notes = []
        scene = load_world_scene(cfg)
        if recipe["init"] == "sfm" and (scene.points is None or len(scene.points) == 0):
            return {"skipped": f"{job.scene.name} has no SfM points for an SfM init"}
        if recipe["train_views"]:
            if len(scene.train_ids) < recipe["train_views"]:
                return {"skipped": f"{job.scene.name} has {len(scene.train_ids)} training views, fewer than "
                                   f"{recipe['train_views']}"}
            scene = dataclasses.replace(scene, train_ids=uniform_subset(scene.train_ids, recipe["train_views"]))
        harness_init, initial = 0.0, None
        if job.config.needs_init_postprocess:
            t0 = time.perf_counter()
            initial = self.postprocessed_init(cfg, scene, recipe, job.budget.seed + 1)
            harness_init = time.perf_counter() - t0
            notes.append(f"init built and post-processed by the harness in {harness_init:.1f} s "
                         f"({recipe['init']} -> given to the trainer)")
        trainer = Trainer(cfg, scene=scene, progress=self.progress, log=self.log, initial=initial)
        trainer.setup()
        tracker = None
        if recipe["track_motion"]:
            tracker = MotionTracker(subset=job.budget.motion_subset, every=job.budget.motion_every,
                                    seed=job.budget.seed)
            tracker.update_gaussians(0, _ParamsView(trainer.params))
            last = cfg.steps
            trainer.callbacks.append(
                lambda step, params: tracker.update_gaussians(step, _ParamsView(params), force=step == last))
        metrics = trainer.train()
        result = self.collect(job, Path(cfg.out), metrics, harness_init, tracker, notes)
        result["train_view_names"] = [scene.cameras[i].name for i in scene.train_ids]
        return result

    def postprocessed_init(self, cfg, scene, recipe: dict, seed: int):
        """The recipe's init built in the trainer's normalised frame, duplicated and / or noised there, and
        mapped back to the world frame of `scene` (what Trainer(initial=...) takes)."""
        from edgs.train.initial import initial_gaussians

        gaussians, _info = initial_gaussians(cfg, scene.normalized(), scene, progress=self.progress)
        if recipe["duplicate"] > 1:
            gaussians = duplicate(gaussians, recipe["duplicate"], recipe["duplicate_sigma"], seed=seed)
        if recipe["noise_means"] > 0 or recipe["noise_colors"] > 0:
            gaussians = add_noise(gaussians, recipe["noise_means"], recipe["noise_colors"], seed=seed)
        return scene.normalization.invert_gaussians(gaussians)

    def collect(self, job: Job, out: Path, metrics: dict, harness_init: float,
                tracker: MotionTracker | None, notes: list[str]) -> dict:
        """The runner output from the run folder (metrics.json, convergence.csv)."""
        test = metrics.get("test") or {}
        lpips = test.get("lpips")
        reason = metrics.get("lpips_reason") or ("" if lpips is not None else "the trainer reported no LPIPS")
        seconds = dict(metrics.get("seconds") or {})
        init_s = float(seconds.get("init", 0.0)) + harness_init
        train_s = float(seconds.get("train", 0.0))
        curve = []
        for row in read_convergence_csv(out / "convergence.csv"):
            curve.append({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})
            curve[-1]["seconds"] = (curve[-1]["seconds"] or 0.0) + harness_init
        result = {
            "metrics": {"psnr": test.get("psnr"), "ssim": test.get("ssim"), "lpips": lpips,
                        **({"lpips_reason": reason} if lpips is None else {})},
            "num_gaussians": metrics.get("num_gaussians"),
            "num_init_gaussians": metrics.get("initial_gaussians"),
            "steps": metrics.get("steps"),
            "num_test_views": metrics.get("num_test_views"),
            "seconds": {"init": init_s, "train": train_s, "total": init_s + train_s,
                        "stages": seconds.get("stages", {})},
            "curve": curve,
            "train_dir": str(out),
            "notes": notes,
        }
        if tracker is not None:
            result["motion"] = tracker.result()
        return result


class _ParamsView:
    """Trainer params (ParameterDict) seen as an object with .means and .sh0."""

    def __init__(self, params) -> None:
        self.means = params["means"]
        self.sh0 = params["sh0"]
