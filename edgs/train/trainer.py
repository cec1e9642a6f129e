"""The training loop: init -> photometric optimisation (+ strategy) -> evaluation and export.

Everything happens in the scene's normalised frame (camera centres around the origin, radius 1);
the exported .ply is mapped back to the world frame of the input scene.

Run folder (config.out):
    config.yaml          every value of the run (TrainConfig)
    checkpoints/         ckpt_<step>.pt (params, Adam and strategy state, RNG states, history)
    convergence.csv      step, seconds, loss, psnr, ssim, num_gaussians at each evaluation step
    psnr_over_time.png   test PSNR against wall time (init included)
    point_cloud.ply      the trained Gaussians, world frame, 3DGS layout
    test/renders, test/gt  8-bit PNGs the final metrics are computed from
    metrics.json         final metrics, counts and per-stage times
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import signal
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from edgs.errors import EdgsError
from edgs.gaussians import Gaussians, knn_scales, num_sh_bases
from edgs.io.checkpoint import latest_checkpoint, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from edgs.memory import check_training_memory
from edgs.train import schedules
from edgs.train.config import TrainConfig, save_config, to_dict
from edgs.train.losses import photometric_loss
from edgs.train.rendering import PARAM_NAMES, gaussians_to_params, params_to_gaussians, render
from edgs.train.strategies import build_strategy
from edgs.timing import StageTimer

CONVERGENCE_COLUMNS = ["step", "seconds", "loss", "psnr", "ssim", "num_gaussians"]


class TrainingDiverged(EdgsError):
    """Loss or parameters became non-finite; the last good checkpoint is kept."""


def pick_device(device: str = "auto") -> torch.device:
    if device in ("", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise EdgsError(f"device '{device}' requested but CUDA is not available")
    return torch.device(device)


def load_world_scene(config: TrainConfig):
    """The scene named by config.scene at config.data_factor, in its world frame."""
    if not config.scene:
        raise EdgsError("no scene given")
    from edgs.scene import load_scene  # built by the scene stage

    return load_scene(config.scene, format=config.scene_format or None, data_factor=config.data_factor)


def write_json(path: str | Path, data) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default))
    os.replace(tmp, path)


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


# -- initialisation ---------------------------------------------------------------------
def points_to_gaussians(points: np.ndarray, colors01: np.ndarray, opacity: float, sh_degree: int) -> Gaussians:
    scales = torch.from_numpy(knn_scales(points)).float()
    return Gaussians.create(torch.from_numpy(points).float(), torch.from_numpy(colors01).float(), scales,
                            opacity=opacity, sh_degree=sh_degree)


def random_box(scene) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box of the camera centres and sparse points (normalised frame)."""
    parts = [np.stack([c.center for c in scene.cameras])]
    if scene.points is not None and len(scene.points):
        parts.append(np.asarray(scene.points))
    allp = np.concatenate(parts)
    return allp.min(0), allp.max(0)


def initial_gaussians(config: TrainConfig, scene, world_scene, progress: bool = True) -> tuple[Gaussians, dict]:
    """Gaussians in the normalised frame of `scene` for config.init; returns (gaussians, info)."""
    spec = config.init
    method = spec.method
    opacity = config.strategy.mcmc.init_opacity if config.strategy.name == "mcmc" else 0.1
    rng = np.random.default_rng(config.seed)
    if method == "sfm":
        if scene.points is None or len(scene.points) == 0:
            raise EdgsError(f"{scene.root}: --init sfm needs sparse points but the scene has none "
                            "(use --init edgs or --init random)")
        colors = (scene.point_colors.astype(np.float64) / 255.0 if scene.point_colors is not None
                  else np.full((len(scene.points), 3), 0.5))
        return points_to_gaussians(np.asarray(scene.points), colors, opacity, config.sh_degree), {"points": len(scene.points)}
    if method == "random":
        lo, hi = random_box(scene)
        points = rng.uniform(lo, hi, size=(spec.num_random, 3))
        colors = rng.uniform(0.0, 1.0, size=(spec.num_random, 3))
        return points_to_gaussians(points, colors, opacity, config.sh_degree), {"box": [lo.tolist(), hi.tolist()]}
    if method == "ply":
        from edgs.io.ply import read_ply

        try:
            world = read_ply(spec.ply_path)
        except ValueError as exc:
            raise EdgsError(str(exc)) from exc
        return world_scene.normalization.apply_gaussians(world), {"ply": spec.ply_path}
    if method == "edgs":
        from edgs.init.config import InitConfig
        from edgs.init.pipeline import initialize

        result = initialize(scene, InitConfig(**spec.edgs) if spec.edgs else None, progress=progress,
                            background=resolve_background(config.background, scene))
        return result.gaussians, {**result.info, "stage_seconds": dict(result.seconds)}
    raise EdgsError(f"unknown init '{method}' (choose edgs, sfm, random or ply:PATH)")


def resolve_background(spec: str, scene) -> np.ndarray:
    """(3,) float32 RGB the renders are composited onto (training and evaluation).

    "auto": the scene's background for NeRF-synthetic data (its RGBA images were composited onto
    it), black otherwise (as 3DGS/EDGS train real scenes); "scene", "black", "white" or "r,g,b".
    """
    spec = (spec or "auto").strip().lower()
    if spec == "auto":
        spec = "scene" if scene.format == "blender" else "black"
    named = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0)}
    if spec == "scene":
        return np.asarray(scene.background, dtype=np.float32).reshape(3)
    if spec in named:
        return np.asarray(named[spec], dtype=np.float32)
    try:
        rgb = np.asarray([float(v) for v in spec.split(",")], dtype=np.float32)
    except ValueError:
        rgb = np.zeros(0)
    if rgb.shape != (3,) or not np.all((rgb >= 0) & (rgb <= 1)):
        raise EdgsError(f"background '{spec}': expected auto, scene, black, white or r,g,b in [0, 1]")
    return rgb


def pad_sh(gaussians: Gaussians, sh_degree: int) -> Gaussians:
    """Zero-pad (or cut) shN to the coefficients of `sh_degree`."""
    k = num_sh_bases(sh_degree) - 1
    shN = gaussians.shN
    if shN.shape[1] < k:
        shN = torch.cat([shN, torch.zeros(len(gaussians), k - shN.shape[1], 3, dtype=shN.dtype)], dim=1)
    return dataclasses.replace(gaussians, shN=shN[:, :k].contiguous())


# -- the trainer ------------------------------------------------------------------------
class Trainer:
    """One training run. `scene` may be given (world frame); otherwise config.scene is loaded.

    callbacks: fn(step, params) called after each optimiser + strategy step (params: the live
    ParameterDict; do not modify).
    """

    def __init__(self, config: TrainConfig, scene=None, progress: bool = True, log: Callable = print,
                 callbacks: list[Callable] | None = None):
        if not config.out:
            raise EdgsError("no output folder given (--out DIR)")
        self.config = config
        self.progress = progress
        self.log = log
        self.callbacks = list(callbacks or [])
        self.out = Path(config.out)
        self.timer = StageTimer()
        self.device = pick_device(config.device)
        self._world_scene = scene
        self._stop_requested = False
        self.step = 0
        self.train_seconds = 0.0  # optimisation wall time (evaluation and checkpoint writes excluded)
        self.init_seconds = 0.0
        self.history: list[dict] = []
        self._loss_sum = 0.0
        self._loss_count = 0
        self.last_checkpoint: Path | None = None
        self.init_info: dict = {}

    # -- setup ---------------------------------------------------------------------------
    def setup(self, resume: bool = False) -> None:
        cfg = self.config
        self.out.mkdir(parents=True, exist_ok=True)
        with self.timer("load"):
            if self._world_scene is None:
                self._world_scene = load_world_scene(cfg)
            self.world_scene = self._world_scene
            check_training_memory(cfg, self.world_scene, self.device)  # before any image is cached
            self.scene = self.world_scene.normalized()
            if not self.scene.train_ids:
                raise EdgsError(f"{self.scene.root}: scene has no training views")
            self.extent = float(self.scene.extent)
            self.train_images = [self._image_tensor(i) for i in self.scene.train_ids]
        self.background_rgb = resolve_background(cfg.background, self.scene)
        self.background = torch.as_tensor(self.background_rgb, device=self.device)
        self.strategy = build_strategy(cfg)
        checkpoint = latest_checkpoint(self.out / "checkpoints") if resume else None
        if resume and checkpoint is None:
            self.log(f"--resume: no checkpoint in {self.out / 'checkpoints'}, starting from scratch")
        if checkpoint is not None:
            self._restore(load_checkpoint(checkpoint, map_location=self.device))
            self.log(f"resumed from {checkpoint} at step {self.step}")
        else:
            seed_everything(cfg.seed)
            t0 = time.perf_counter()
            with self.timer("init"):
                gaussians, self.init_info = initial_gaussians(cfg, self.scene, self.world_scene, self.progress)
            self.init_seconds = time.perf_counter() - t0
            gaussians = pad_sh(gaussians, cfg.sh_degree)
            self.params = gaussians_to_params(gaussians, self.device)
            self._build_optimizers()
            self.strategy_state = self.strategy.initialize_state(**self._strategy_init_kwargs())
            self.order_rng = np.random.default_rng(cfg.seed)
            self.epoch_order: list[int] = []
            self.initial_count = len(gaussians)
            self.log(f"init '{cfg.init.method}': {len(gaussians)} Gaussians in {self.init_seconds:.1f} s")
            self.init_info["step0_train"] = self._init_quality()
        self.strategy.check_sanity(self.params, self.optimizers)
        save_config(cfg, self.out / "config.yaml")

    def _init_quality(self) -> dict:
        """Step-0 PSNR and mean alpha of the initial Gaussians on up to 8 training views
        (SH degree 0, as step 0 renders; evaluation time, not counted in the wall time)."""
        from edgs.init.report import evenly_spaced, render_quality

        quality = render_quality(self.params, self.scene, evenly_spaced(self.scene.train_ids, 8), self.background_rgb)
        self.log(f"init on {len(quality['views'])} training views: PSNR {quality['psnr']:.2f} dB, "
                 f"mean alpha {quality['mean_alpha']:.3f}")
        return quality

    def _strategy_init_kwargs(self) -> dict:
        return {"scene_scale": self.extent} if self.config.strategy.name in ("3dgs", "none") else {}

    def _image_tensor(self, index: int) -> torch.Tensor:
        return torch.from_numpy(self.scene.image(index)).to(self.device)

    def _build_optimizers(self) -> None:
        o = self.config.optim
        lrs = {"means": o.means_lr * self.extent, "quats": o.quats_lr, "scales": o.scales_lr,
               "opacities": o.opacities_lr, "sh0": o.sh0_lr, "shN": o.shN_lr}
        self.optimizers = {name: self._adam(name, lrs[name]) for name in PARAM_NAMES}

    def _adam(self, name: str, lr: float) -> torch.optim.Adam:
        groups = [{"params": [self.params[name]], "lr": lr, "name": name}]
        if self.config.optim.fused_adam:
            try:
                return torch.optim.Adam(groups, eps=self.config.optim.eps, betas=(0.9, 0.999), fused=True)
            except (RuntimeError, TypeError, ValueError):  # no fused kernel for this device/dtype
                pass
        return torch.optim.Adam(groups, eps=self.config.optim.eps, betas=(0.9, 0.999))

    # -- schedules -----------------------------------------------------------------------
    def means_lr(self, step: int) -> float:
        cfg = self.config
        decay = cfg.optim.means_lr_decay_steps
        decay = cfg.steps if decay <= 0 else cfg.scaled_step(decay)
        cap = cfg.scaled_step(cfg.strategy.edgs.means_lr_cap_until) if cfg.strategy.name == "none" else 0
        return self.extent * schedules.means_lr(step, cfg.optim.means_lr, cfg.optim.means_lr_final, decay, cap)

    def _next_view(self) -> int:
        if not self.epoch_order:
            self.epoch_order = self.order_rng.permutation(len(self.train_images)).tolist()
        return self.epoch_order.pop()

    # -- one step ------------------------------------------------------------------------
    def train_step(self, step: int) -> dict:
        cfg = self.config
        view = self._next_view()
        camera = self.scene.cameras[self.scene.train_ids[view]]
        target = self.train_images[view]
        sh_degree = schedules.sh_degree_at(step, cfg.sh_degree, cfg.scaled_step(cfg.sh_degree_interval))
        lr = self.means_lr(step)
        for group in self.optimizers["means"].param_groups:
            group["lr"] = lr
        background = torch.rand(3, device=self.device) if cfg.random_background else self.background
        with self.timer("forward"):
            absgrad = cfg.strategy.name == "3dgs" and cfg.strategy.default.absgrad
            image, _, info = render(self.params, camera, sh_degree, background, absgrad)
            self.strategy.step_pre_backward(self.params, self.optimizers, self.strategy_state, step, info)
            loss, parts = photometric_loss(image, target, cfg.loss.ssim_lambda, cfg.loss.fused_ssim)
            loss = loss + self._regularisers()
        if not torch.isfinite(loss):
            raise TrainingDiverged(self._diverged_message(step, "loss"))
        with self.timer("backward"):
            loss.backward()
        with self.timer("optimizer"):
            for optimizer in self.optimizers.values():
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
        with self.timer("strategy"):
            self._strategy_step(step, info, lr)
        with torch.no_grad():
            mse = float(((image.detach().clamp(0, 1) - target) ** 2).mean())
        return {"loss": float(loss.detach()), "psnr": 10 * math.log10(1 / max(mse, 1e-12)), **parts}

    def _regularisers(self) -> torch.Tensor | float:
        reg_o, reg_s = self.config.loss.opacity_reg, self.config.loss.scale_reg
        if self.config.strategy.name == "mcmc":
            reg_o, reg_s = reg_o or self.config.strategy.mcmc.opacity_reg, reg_s or self.config.strategy.mcmc.scale_reg
        total = 0.0
        if reg_o > 0:
            total = total + reg_o * torch.sigmoid(self.params["opacities"]).mean()
        if reg_s > 0:
            total = total + reg_s * torch.exp(self.params["scales"]).mean()
        return total

    def _strategy_step(self, step: int, info: dict, lr: float) -> None:
        name = self.config.strategy.name
        if name == "mcmc":
            self.strategy.step_post_backward(self.params, self.optimizers, self.strategy_state, step, info, lr=lr)
        else:
            self.strategy.step_post_backward(self.params, self.optimizers, self.strategy_state, step, info,
                                             packed=False)

    def params_finite(self) -> bool:
        return all(bool(torch.isfinite(p).all()) for p in self.params.values())

    def _diverged_message(self, step: int, what: str) -> str:
        where = f"; last good checkpoint: {self.last_checkpoint}" if self.last_checkpoint else "; no checkpoint was written yet"
        return (f"non-finite {what} at step {step} (try a lower learning rate or another init){where}")

    # -- evaluation during training ------------------------------------------------------
    def eval_steps(self) -> set[int]:
        cfg = self.config
        steps = {int(s) for s in cfg.eval.steps if 0 < s <= cfg.steps}  # exact step numbers, never scaled
        every = cfg.eval.every if cfg.eval.every >= 0 else max(1, cfg.steps // 20)
        if every > 0:
            steps |= set(range(every, cfg.steps + 1, every))
        steps.add(cfg.steps)
        return steps

    def convergence_views(self) -> list[int]:
        test = self.scene.test_ids
        n = self.config.eval.convergence_views
        if n <= 0 or len(test) <= n:
            return list(test)
        return [test[int(i)] for i in np.linspace(0, len(test) - 1, n).round().astype(int)]

    @torch.no_grad()
    def quick_eval(self) -> dict:
        """PSNR / SSIM over convergence_views() rendered in memory, quantised to 8 bit like a PNG."""
        from edgs.eval import metrics
        from edgs.train.rendering import render_image

        ids = self.convergence_views()
        if not ids:
            return {"psnr": None, "ssim": None}
        psnrs, ssims = [], []
        for i in ids:
            render8 = metrics.quantize(render_image(self.params, self.scene.cameras[i], self.active_sh_degree(),
                                                    self.background_rgb))
            gt8 = metrics.quantize(torch.from_numpy(self.scene.image(i)))
            psnrs.append(metrics.psnr(render8, gt8))
            ssims.append(metrics.ssim(render8, gt8))
        return {"psnr": float(np.mean(psnrs)), "ssim": float(np.mean(ssims))}

    def active_sh_degree(self) -> int:
        """SH degree the model is trained with at the current step (used for evaluation, as 3DGS does)."""
        return schedules.sh_degree_at(max(0, self.step - 1), self.config.sh_degree,
                                       self.config.scaled_step(self.config.sh_degree_interval))

    def _record(self, step: int) -> dict:
        with self.timer("eval"):
            scores = self.quick_eval()
        row = {
            "step": step,
            "seconds": round(self.init_seconds + self.train_seconds, 4),
            "loss": self._loss_sum / self._loss_count if self._loss_count else None,
            "psnr": scores["psnr"],
            "ssim": scores["ssim"],
            "num_gaussians": len(self.params["means"]),
        }
        self._loss_sum, self._loss_count = 0.0, 0
        self.history.append(row)
        self.write_convergence()
        return row

    def write_convergence(self) -> None:
        path = self.out / "convergence.csv"
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=CONVERGENCE_COLUMNS)
            writer.writeheader()
            for row in self.history:
                writer.writerow({k: ("" if row[k] is None else row[k]) for k in CONVERGENCE_COLUMNS})
        os.replace(tmp, path)

    # -- checkpoints ---------------------------------------------------------------------
    def checkpoint(self) -> Path:
        if not self.params_finite():
            raise TrainingDiverged(self._diverged_message(self.step, "parameters"))
        with self.timer("checkpoint"):
            payload = {
                "step": self.step,
                "config": to_dict(self.config),
                "params": {k: v.detach().clone() for k, v in self.params.items()},
                "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
                "strategy_state": self.strategy_state,
                "rng": rng_state(),
                "order_rng": self.order_rng.bit_generator.state,
                "epoch_order": list(self.epoch_order),
                "train_seconds": self.train_seconds,
                "init_seconds": self.init_seconds,
                "initial_count": self.initial_count,
                "history": self.history,
                "loss_accumulator": (self._loss_sum, self._loss_count),
                "init_info": self.init_info,
            }
            folder = self.out / "checkpoints"
            path = save_checkpoint(folder / f"ckpt_{self.step:07d}.pt", payload)
            old = sorted(folder.glob("ckpt_*.pt"))
            for stale in old[: max(0, len(old) - max(1, self.config.keep_checkpoints))]:
                if stale != path:
                    stale.unlink(missing_ok=True)
        self.last_checkpoint = path
        return path

    def _restore(self, data: dict) -> None:
        self.step = int(data["step"])
        self.params = torch.nn.ParameterDict(
            {k: torch.nn.Parameter(v.to(self.device)) for k, v in data["params"].items()})
        self._build_optimizers()
        for name, state in data["optimizers"].items():
            self.optimizers[name].load_state_dict(state)
        self.strategy_state = data["strategy_state"]
        set_rng_state(data["rng"])
        self.order_rng = np.random.default_rng()
        self.order_rng.bit_generator.state = data["order_rng"]
        self.epoch_order = list(data["epoch_order"])
        self.train_seconds = float(data["train_seconds"])
        self.init_seconds = float(data["init_seconds"])
        self.initial_count = int(data["initial_count"])
        self.history = list(data["history"])
        self._loss_sum, self._loss_count = data["loss_accumulator"]
        self.init_info = data.get("init_info", {})

    # -- the loop ------------------------------------------------------------------------
    @contextmanager
    def _sigint_checkpoints(self):
        """Ctrl-C sets a flag; the loop finishes the current step, checkpoints and stops."""
        def handler(_signum, _frame):
            if self._stop_requested:  # second Ctrl-C: stop now
                raise KeyboardInterrupt
            self._stop_requested = True

        try:
            previous = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not the main thread
            previous = None
        try:
            yield
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)

    def train(self, stop_after: int | None = None) -> dict | None:
        """Run until config.steps (or `stop_after` more steps, for tests); returns final metrics
        when the run completed, None when it stopped early (checkpoint written)."""
        cfg = self.config
        eval_steps = self.eval_steps()
        end = cfg.steps if stop_after is None else min(cfg.steps, self.step + stop_after)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=self.step, desc="train", dynamic_ncols=True)
        if not self.history and self.step == 0 and 0 not in eval_steps:
            self._record(0)
        with self._sigint_checkpoints():
            while self.step < end:
                t0 = time.perf_counter()
                stats = self.train_step(self.step)
                self.step += 1
                for fn in self.callbacks:
                    fn(self.step, self.params)
                self.train_seconds += time.perf_counter() - t0
                self._loss_sum += stats["loss"]
                self._loss_count += 1
                if self.step % max(1, cfg.log_every) == 0 and not self.params_finite():
                    raise TrainingDiverged(self._diverged_message(self.step, "parameters"))
                if self.step in eval_steps:
                    row = self._record(self.step)
                    if bar is not None and row["psnr"] is not None:
                        bar.write(f"step {self.step}: test PSNR {row['psnr']:.2f} SSIM {row['ssim']:.4f} "
                                  f"({row['num_gaussians']} Gaussians, {row['seconds']:.1f} s)")
                if cfg.checkpoint_every > 0 and self.step % cfg.checkpoint_every == 0 and self.step < cfg.steps:
                    self.checkpoint()
                if bar is not None:
                    bar.update(1)
                    if self.step % max(1, cfg.log_every) == 0:
                        bar.set_postfix(loss=f"{stats['loss']:.4f}", psnr=f"{stats['psnr']:.2f}",
                                        n=len(self.params["means"]))
                if self._stop_requested:
                    path = self.checkpoint()
                    if bar is not None:
                        bar.close()
                    self.log(f"interrupted: checkpoint {path} (continue with --resume)")
                    raise KeyboardInterrupt
        if bar is not None:
            bar.close()
        if self.step < cfg.steps:
            self.checkpoint()
            return None
        return self.finish()

    # -- the end -------------------------------------------------------------------------
    def gaussians(self) -> Gaussians:
        return params_to_gaussians(self.params)

    def export_gaussians(self) -> Gaussians:
        """The trained Gaussians (CPU) with the SH bands above the active degree zeroed, so that any
        viewer (which renders all bands of the .ply) shows exactly the evaluated model."""
        g = self.gaussians().to("cpu")
        keep = num_sh_bases(self.active_sh_degree()) - 1
        shN = g.shN.clone()
        shN[:, keep:] = 0
        return dataclasses.replace(g, shN=shN)

    def finish(self) -> dict:
        """Export the .ply (world frame), run the protocol evaluation, write metrics.json and the plot."""
        from edgs.eval.lpips import build_lpips
        from edgs.eval.plots import plot_psnr_over_time
        from edgs.eval.protocol import evaluate_views
        from edgs.io.ply import write_ply

        cfg = self.config
        with self.timer("export"):
            world = self.world_scene.normalization.invert_gaussians(self.export_gaussians())
            write_ply(self.out / "point_cloud.ply", world)
        with self.timer("eval"):
            lpips, reason = build_lpips(cfg.eval.lpips_weights, cfg.eval.lpips_input_range, self.device)
            cams = self.scene.test_cameras
            images = [self.scene.image(i) for i in self.scene.test_ids]
            result = evaluate_views(self.params, cams, images, self.active_sh_degree(), self.background_rgb,
                                    self.out if cfg.eval.save_renders else None, lpips, reason)
        plot_psnr_over_time({f"{cfg.init.method} / {cfg.strategy.name}": self.out / "convergence.csv"},
                            self.out / "psnr_over_time.png", title=Path(cfg.scene).name or "")
        metrics = {
            "test": result["test"],
            "num_test_views": result["num_views"],
            "num_gaussians": len(self.params["means"]),
            "initial_gaussians": self.initial_count,
            "steps": self.step,
            "sh_degree": self.active_sh_degree(),
            "init": cfg.init.method,
            "strategy": cfg.strategy.name,
            "device": str(self.device),
            "seconds": {
                "init": self.init_seconds,
                "train": self.train_seconds,
                "total": self.init_seconds + self.train_seconds,
                "stages": dict(self.timer.seconds),
            },
            "convergence_note": "convergence.csv: seconds = init + optimisation wall time (evaluation and "
                                "checkpoint writes excluded); loss = mean training loss since the previous row; "
                                f"psnr/ssim on {len(self.convergence_views())} test view(s) quantised to 8 bit",
            "per_view": result["per_view"],
            "init_quality": {"matching": self.init_info.get("matching", {}),
                             "step0_train": self.init_info.get("step0_train", {})},
        }
        if "lpips_reason" in result:
            metrics["lpips_reason"] = result["lpips_reason"]
        if "reason" in result:
            metrics["test_reason"] = result["reason"]
        write_json(self.out / "metrics.json", metrics)
        self.log(self.timer.summary())
        return metrics


def train(config: TrainConfig, scene=None, resume: bool = False, progress: bool = True, log: Callable = print,
          callbacks: list[Callable] | None = None) -> dict:
    """Run a whole training (setup, loop, evaluation). Returns metrics.json's content."""
    trainer = Trainer(config, scene=scene, progress=progress, log=log, callbacks=callbacks)
    trainer.setup(resume=resume)
    return trainer.train()
