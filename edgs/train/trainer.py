"""The training loop: init -> photometric optimisation (+ strategy) -> evaluation and export.

Everything happens in the scene's normalised frame (camera centres around the origin, radius 1);
the exported .ply is mapped back to the world frame of the input scene. The run folder's files are
listed in edgs.io.run_folder; the initial Gaussians come from edgs.train.initial, the run's state is
one edgs.train.state.TrainState, the curve and metrics.json are built in edgs.train.outputs, one step on a
batch of views is edgs.train.step. Under torchrun the ranks train one model together (edgs.train.distributed):
rank 0 initialises, evaluates and writes every file, all ranks take the same steps.
"""
from __future__ import annotations

import signal
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from edgs.device import pick_device
from edgs.errors import EdgsError
from edgs.gaussians import Gaussians
from edgs.io import run_folder
from edgs.io.checkpoint import latest_checkpoint, load_checkpoint
from edgs.memory import check_training_memory
from edgs.scene.scene import resolve_background
from edgs.timing import StageTimer
from edgs.train import outputs, schedules
from edgs.train.config import TrainConfig, save_config, to_dict
from edgs.train.distributed import DataParallel
from edgs.train.inert import count_live
from edgs.train.initial import from_world, initial_gaussians, pad_sh, seed_everything
from edgs.train.rendering import gaussians_to_params, params_to_gaussians
from edgs.train.resolution import LevelImages, ResolutionSchedule
from edgs.train.budget import RunPace
from edgs.train.state import TrainState, build_optimizers
from edgs.train.step import TrainingDiverged, train_step
from edgs.train.strategies import build_strategy


class Trainer:
    """One training run. `scene` may be given (world frame); otherwise config.scene is loaded.

    initial: world-frame Gaussians to start from instead of config.init (treated exactly like an
    --init ply:PATH file, without writing one).
    callbacks: fn(step, params) called after each optimiser + strategy step (params: the live
    ParameterDict; do not modify).
    Under torchrun (a process group joined by edgs.train.distributed.process_group) every rank builds a
    Trainer; the ranks other than 0 take rank 0's config and state, log nothing and write nothing.
    """

    def __init__(self, config: TrainConfig, scene=None, progress: bool = True, log: Callable = print,
                 callbacks: list[Callable] | None = None, initial: Gaussians | None = None):
        if not config.out:
            raise EdgsError("no output folder given (--out DIR)")
        self.parallel = DataParallel.current()
        self.config = self.parallel.broadcast(config)  # rank 0's: the others may not see its run folder
        self.progress = progress and self.parallel.is_main
        self.log = log if self.parallel.is_main else (lambda *_args, **_kwargs: None)
        self.callbacks = list(callbacks or [])
        self.out = Path(self.config.out)
        self.timer = StageTimer()
        self.device = self.parallel.device_for(pick_device(self.config.device))
        self.world_scene = scene
        self.initial = initial
        self.state: TrainState | None = None  # set by setup()
        self.last_checkpoint: Path | None = None
        self._stop_requested = False
        self.started = time.perf_counter()  # the time budget counts from here
        self.budget_plan = None             # edgs.train.budget.BudgetPlan when config.time_budget is set
        self.stopped_by_budget: int | None = None

    # the parts of the state that callers read
    @property
    def params(self) -> torch.nn.ParameterDict:
        """The Gaussians, compacted first (no inert rows of lazy pruning: what eager pruning would hold)."""
        self.compact()
        return self.state.params

    def compact(self) -> None:
        """Remove the rows lazy pruning left inert (edgs.train.inert); results are unchanged."""
        self.strategy.compact(self.state.params, self.state.optimizers, self.state.strategy_state)

    def num_gaussians(self) -> int:
        """Gaussians in the model (inert rows not counted), without compacting."""
        return count_live(self.state.params)

    @property
    def step(self) -> int:
        return self.state.step

    @property
    def history(self) -> list[dict]:
        return self.state.history

    @property
    def initial_count(self) -> int:
        return self.state.initial_count

    # -- setup ---------------------------------------------------------------------------
    def setup(self, resume: bool = False) -> None:
        """Load the scene and its training images, then restore the newest checkpoint (resume) or initialise."""
        cfg, parallel = self.config, self.parallel
        if parallel.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        self._load_scene()
        parallel.views_per_rank(cfg.batch_size)  # EdgsError when the batch does not split between the ranks
        self.background_rgb = resolve_background(cfg.background, self.scene)
        self.background = torch.as_tensor(self.background_rgb, device=self.device)
        self.strategy = self._build_strategy()
        resumed = parallel.broadcast(self._start(resume) if parallel.is_main else None)
        self.state = parallel.share_state(self.state, self.device, cfg.strategy_optim(), self.extent)
        self.levels = LevelImages(self.train_images, [self.scene.cameras[i] for i in self.scene.train_ids])
        self.resolution = ResolutionSchedule(tuple(cfg.coarse_levels), cfg.coarse_fraction)
        if cfg.time_budget and not resumed:
            self._plan_budget()
        self.strategy.check_sanity(self.params, self.state.optimizers)
        if parallel.is_main:
            save_config(cfg, self.out / run_folder.CONFIG_FILE)

    def _start(self, resume: bool) -> bool:
        """Set the state from the newest checkpoint (resume) or a fresh initialisation; True when resumed."""
        checkpoint = latest_checkpoint(self.out / run_folder.CHECKPOINT_DIR) if resume else None
        if resume and checkpoint is None:
            self.log(f"--resume: no checkpoint in {self.out / run_folder.CHECKPOINT_DIR}, starting from scratch")
        if checkpoint is None:
            self.state = self._initial_state()
            return False
        data = load_checkpoint(checkpoint, map_location=self.device)
        self.state = TrainState.from_payload(data, self.device, self.config.strategy_optim(), self.extent)
        self.log(f"resumed from {checkpoint} at step {self.step}")
        return True

    def _build_strategy(self):
        """The config's strategy; under torchrun its statistics are shared between the ranks."""
        strategy = build_strategy(self.config)
        if self.parallel.active:
            strategy.share_statistics = self.parallel.share_statistics
        return strategy

    def _plan_budget(self) -> None:
        """Measure the step and evaluation times, then set config.steps so that the run fits its budget
        (the schedules follow the chosen steps); the strategy is rebuilt for them."""
        from edgs.train.budget import plan_for_trainer

        self.budget_plan = plan_for_trainer(self, self.started)
        self.config.steps = self.budget_plan.steps
        self.strategy = self._build_strategy()
        self.log(self.budget_plan.describe())

    def _load_scene(self) -> None:
        with self.timer("load"):
            if self.world_scene is None:
                self.world_scene = run_folder.load_world_scene(self.config)
            given = None if self.initial is None else len(self.initial)
            check_training_memory(self.config, self.world_scene, self.device, given)  # before any image is cached
            self.scene = self.world_scene.normalized()
            if not self.scene.train_ids:
                raise EdgsError(f"{self.scene.root}: scene has no training views")
            self.extent = float(self.scene.extent)
            self.train_images = [torch.from_numpy(self.scene.image(i)).to(self.device) for i in self.scene.train_ids]

    def _initial_state(self) -> TrainState:
        """Seed, build the initial Gaussians, their optimisers and the strategy state (step 0)."""
        cfg = self.config
        seed_everything(cfg.seed)
        t0 = time.perf_counter()
        with self.timer("init"):
            if self.initial is not None:
                gaussians, init_info = from_world(self.world_scene, self.initial), {"given": len(self.initial)}
            else:
                gaussians, init_info = initial_gaussians(cfg, self.scene, self.world_scene, self.progress)
        init_seconds = time.perf_counter() - t0
        params = gaussians_to_params(pad_sh(gaussians, cfg.sh_degree), self.device)
        state = TrainState(params=params, optimizers=build_optimizers(params, cfg.strategy_optim(), self.extent),
                           strategy_state=self.strategy.initialize_state(scene_scale=self.extent),
                           order_rng=np.random.default_rng(cfg.seed), init_seconds=init_seconds,
                           initial_count=len(gaussians), init_info=init_info)
        method = "given" if self.initial is not None else cfg.init.method
        self.log(f"init '{method}': {len(gaussians)} Gaussians in {init_seconds:.1f} s")
        state.init_info["step0_train"] = self._init_quality(params)
        return state

    def _init_quality(self, params) -> dict:
        """Step-0 PSNR and mean alpha of the initial Gaussians on up to 8 training views
        (at the SH degree step 0 renders; evaluation time, not counted in the wall time)."""
        from edgs.init.report import evenly_spaced, render_quality

        degree = schedules.sh_degree_at(0, self.config.sh_degree, self.config.sh_interval())
        quality = render_quality(params, self.scene, evenly_spaced(self.scene.train_ids, 8), self.background_rgb,
                                 sh_degree=degree)
        self.log(f"init on {len(quality['views'])} training views: PSNR {quality['psnr']:.2f} dB, "
                 f"mean alpha {quality['mean_alpha']:.3f}")
        return quality

    # -- one step ------------------------------------------------------------------------
    def means_lr(self, step: int) -> float:
        """Position learning rate at `step` (normalised-frame units: times the scene extent)."""
        cfg = self.config
        optim = cfg.strategy_optim()  # EDGS multiplies the position rates (strategy.edgs.means_lr_scale)
        decay = optim.means_lr_decay_steps
        decay = cfg.steps if decay <= 0 else cfg.scaled_step(decay)
        cap = self.strategy.means_lr_cap_until
        return self.extent * schedules.means_lr(step, optim.means_lr, optim.means_lr_final, decay, cap)

    def train_step(self, step: int, readout: bool = True) -> dict:
        """One optimiser + strategy step on the next batch of training views (edgs.train.step.train_step);
        returns its loss, PSNR (None unless readout) and loss parts."""
        return train_step(self, step, readout)

    def params_finite(self) -> bool:
        return all(bool(torch.isfinite(p).all()) for p in self.state.params.values())  # inert rows are finite

    def diverged(self, step: int, what: str) -> TrainingDiverged:
        """The error of a non-finite `what` ("loss", "parameters") at `step`, naming the last good checkpoint."""
        where = (f"; last good checkpoint: {self.last_checkpoint}" if self.last_checkpoint
                 else "; no checkpoint was written yet")
        return TrainingDiverged(f"non-finite {what} at step {step} (try a lower learning rate or another init){where}")

    # -- evaluation during training ------------------------------------------------------
    def active_sh_degree(self) -> int:
        """SH degree the model is trained with at the current step (used for evaluation, as 3DGS does)."""
        return schedules.sh_degree_at(max(0, self.step - 1), self.config.sh_degree, self.config.sh_interval())

    def convergence_views(self) -> list[int]:
        return outputs.convergence_views(self.scene.test_ids, self.config.eval.convergence_views)

    def _record(self, step: int) -> dict | None:
        """Append a convergence row for `step` (quick test evaluation) and rewrite convergence.csv; the
        ranks other than 0 only restart their loss average (None)."""
        state = self.state
        if not self.parallel.is_main:
            state.loss_sum, state.loss_count = 0.0, 0
            return None
        with self.timer("eval"):
            scores = outputs.quick_eval(self.params, self.scene, self.convergence_views(), self.active_sh_degree(),
                                        self.background_rgb)
        row = {
            "step": step,
            "seconds": round(state.init_seconds + state.train_seconds, 4),
            "loss": state.loss_sum / state.loss_count if state.loss_count else None,
            "psnr": scores["psnr"],
            "ssim": scores["ssim"],
            "num_gaussians": len(self.params["means"]),
        }
        state.loss_sum, state.loss_count = 0.0, 0
        state.history.append(row)
        outputs.write_convergence(self.out / run_folder.CONVERGENCE_FILE, state.history)
        return row

    # -- checkpoints ---------------------------------------------------------------------
    def checkpoint(self) -> Path | None:
        """Write checkpoints/ckpt_<step>.pt and drop older ones beyond config.keep_checkpoints (rank 0 only;
        under torchrun every rank first checks that the Gaussians are the same on all ranks)."""
        self.compact()
        if not self.params_finite():
            raise self.diverged(self.step, "parameters")
        self.parallel.assert_identical(self.params, self.step)
        if not self.parallel.is_main:
            return None
        with self.timer("checkpoint"):
            path = outputs.write_checkpoint(self.out / run_folder.CHECKPOINT_DIR, self.step,
                                            self.state.payload(to_dict(self.config)), self.config.keep_checkpoints)
        self.last_checkpoint = path
        return path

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
        cfg, state = self.config, self.state
        eval_steps, log_every = outputs.eval_steps(cfg), max(1, cfg.log_every)
        end = cfg.steps if stop_after is None else min(cfg.steps, state.step + stop_after)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=state.step, desc="train", dynamic_ncols=True)
        if not state.history and state.step == 0:  # the curve starts at the init (also for --steps 0)
            self._record(0)
        pace = self._pace = RunPace(self)
        with self._sigint_checkpoints():
            while state.step < end:
                t0 = time.perf_counter()
                stats = self.train_step(state.step, readout=bar is not None and (state.step + 1) % log_every == 0)
                state.step += 1
                for fn in self.callbacks:
                    fn(state.step, self.params)
                state.train_seconds += time.perf_counter() - t0
                state.loss_sum += stats["loss"]
                state.loss_count += 1
                self._after_step(state.step, stats, eval_steps, bar)
                # every rank stops at the same step: when any rank's budget guard or Ctrl-C says so
                over_budget, interrupted = self.parallel.any_of(pace.after_step(state.step), self._stop_requested)
                if interrupted:
                    self._interrupt(bar)
                if over_budget:
                    self.stopped_by_budget = state.step
                    self.log(f"time budget: stopping after step {state.step} of {cfg.steps} (the measured pace "
                             "would overrun the budget)")
                    break
        if bar is not None:
            bar.close()
        if state.step < cfg.steps and self.stopped_by_budget is None:
            self.checkpoint()
            return None
        return self.finish()

    def _after_step(self, step: int, stats: dict, eval_steps: set[int], bar) -> None:
        """Divergence check, convergence row, periodic checkpoint and progress bar after `step`."""
        cfg = self.config
        if step % max(1, cfg.log_every) == 0 and not self.params_finite():
            raise self.diverged(step, "parameters")
        if self.parallel.checks_at(step):
            self.parallel.assert_identical(self.state.params, step)
        if step in eval_steps:
            row = self._record(step)
            if bar is not None and row["psnr"] is not None:
                bar.write(f"step {step}: test PSNR {row['psnr']:.2f} SSIM {row['ssim']:.4f} "
                          f"({row['num_gaussians']} Gaussians, {row['seconds']:.1f} s)")
        if cfg.checkpoint_every > 0 and step % cfg.checkpoint_every == 0 and step < cfg.steps:
            self.checkpoint()
        if bar is not None:
            bar.update(1)
            if step % max(1, cfg.log_every) == 0:
                bar.set_postfix(loss=f"{stats['loss']:.4f}", psnr=f"{stats['psnr']:.2f}", n=self.num_gaussians(),
                                run_eta=self._pace.eta())

    def _interrupt(self, bar) -> None:
        """Ctrl-C: checkpoint the current step and stop (KeyboardInterrupt)."""
        path = self.checkpoint()
        if bar is not None:
            bar.close()
        self.log(f"interrupted: checkpoint {path} (continue with --resume)")
        raise KeyboardInterrupt

    # -- the end -------------------------------------------------------------------------
    def gaussians(self) -> Gaussians:
        return params_to_gaussians(self.params)

    def export_gaussians(self) -> Gaussians:
        """The trained Gaussians (CPU) with the SH bands above the active degree zeroed (what was evaluated)."""
        return outputs.export_gaussians(self.params, self.active_sh_degree())

    def finish(self) -> dict | None:
        """Export the .ply (world frame), run the protocol evaluation, write metrics.json and the plot
        (rank 0; the other ranks check that their Gaussians equal rank 0's and return None)."""
        from edgs.eval.lpips import build_lpips
        from edgs.eval.plots import plot_psnr_over_time
        from edgs.eval.protocol import evaluate_views
        from edgs.io.ply import write_ply

        cfg, state = self.config, self.state
        self.parallel.assert_identical(self.params, state.step)
        if not self.parallel.is_main:
            return None
        with self.timer("export"):
            world = self.world_scene.normalization.invert_gaussians(self.export_gaussians())
            write_ply(self.out / run_folder.PLY_FILE, world)
        with self.timer("eval"):
            lpips, reason = build_lpips(cfg.eval.lpips_weights, cfg.eval.lpips_input_range, self.device)
            images = [self.scene.image(i) for i in self.scene.test_ids]
            result = evaluate_views(self.params, self.scene.test_cameras, images, self.active_sh_degree(),
                                    self.background_rgb, self.out if cfg.eval.save_renders else None, lpips, reason)
        plot_psnr_over_time({f"{cfg.init.method} / {cfg.strategy.name}": self.out / run_folder.CONVERGENCE_FILE},
                            self.out / "psnr_over_time.png", title=Path(cfg.scene).name or "")
        counts = {"num_gaussians": len(self.params["means"]), "initial_gaussians": state.initial_count,
                  "steps": state.step, "sh_degree": self.active_sh_degree()}
        labels = {"init": cfg.init.method, "strategy": cfg.strategy.name, "device": str(self.device)}
        seconds = {"init": state.init_seconds, "train": state.train_seconds,
                   "total": state.init_seconds + state.train_seconds, "stages": dict(self.timer.seconds)}
        metrics = outputs.run_metrics(result, counts, seconds, labels, state.init_info,
                                      outputs.convergence_note(len(self.convergence_views())))
        if self.parallel.active:
            metrics["data_parallel"] = {"processes": self.parallel.world_size, "batch_size": cfg.batch_size}
        if self.budget_plan is not None:
            metrics["time_budget"] = {**self.budget_plan.as_dict(), "stopped_early_at": self.stopped_by_budget,
                                      "elapsed_seconds": time.perf_counter() - self.started}
        run_folder.write_metrics(self.out, metrics)
        self.log(self.timer.summary())
        return metrics


def train(config: TrainConfig, scene=None, resume: bool = False, progress: bool = True, log: Callable = print,
          callbacks: list[Callable] | None = None) -> dict | None:
    """Run a whole training (setup, loop, evaluation). Returns metrics.json's content (None on the ranks
    other than 0 under torchrun)."""
    trainer = Trainer(config, scene=scene, progress=progress, log=log, callbacks=callbacks)
    trainer.setup(resume=resume)
    return trainer.train()
