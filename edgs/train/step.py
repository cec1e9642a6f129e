"""One optimiser step on a batch of training views (--batch-size B, gsplat's simple_trainer semantics).

Each step trains on the next B views of the epoch order: every view is rendered by its own rasteriser
call (so views of any size share a batch, and the gradient of each view reaches the parameters apart),
the loss is the mean of the views' losses (so the gradients are the batch's mean), Adam takes one step
and the strategy sees the statistics of all B renders: each render's info says n_cameras = B (the views
the loss averages over), which is how gsplat's DefaultStrategy undoes the 1/B of the mean in its
screen-space gradients. Schedules count optimiser steps. Under torchrun (edgs.train.distributed) each
rank renders its share of the batch and the gradients and the loss are averaged over the ranks before the
optimiser step. The strategy's regulariser (MCMC's) is backpropagated once, into the averaged photometric
gradients, in one process as on every rank: 2 ranks x 1 view are then 1 process x 2 views bit for bit.
B = 1 in one process is the single-view step, bit for bit.
"""
from __future__ import annotations

import math

import torch

from edgs.errors import EdgsError
from edgs.train import schedules
from edgs.train.inert import FIND, adam_step, live_rows
from edgs.train.losses import photometric_loss
from edgs.train.rendering import render


class TrainingDiverged(EdgsError):
    """Loss or parameters became non-finite; the last good checkpoint is kept."""


def batch_backgrounds(config, fixed: torch.Tensor, count: int, parallel, device) -> torch.Tensor:
    """(count, 3) background colours of this rank's `count` views: the run's fixed colour, or with
    random_background one random colour per view of the global batch, drawn alike on every rank (which then
    takes its share), so that the global random stream is the one a single process draws."""
    if config.random_background:
        return parallel.local_share(torch.rand(config.batch_size, 3, device=device))
    return fixed.reshape(1, 3).repeat(count, 1)


def render_batch(params, cameras: list, sh_degree: int, backgrounds: torch.Tensor, absgrad: bool = False, live=FIND):
    """Render each camera by its own call: (images, infos), lists of (H, W, 3) renders and their gsplat info
    dicts, every info saying n_cameras = len(cameras). backgrounds: (len(cameras), 3) RGB in [0, 1].
    live: edgs.train.inert.live_rows(params), or FIND."""
    images, infos = [], []
    for camera, background in zip(cameras, backgrounds):
        image, _, info = render(params, camera, sh_degree, background, absgrad, live)
        info["n_cameras"] = len(cameras)  # the views the loss averages over (gsplat's gradient normalisation)
        images.append(image)
        infos.append(info)
    return images, infos


def batch_loss(images: list, targets: list, ssim_lambda: float, fused_ssim: bool) -> tuple[torch.Tensor, dict]:
    """The mean over the views of the photometric loss, and the mean of its parts (floats); one view: its loss."""
    losses, parts = zip(*(photometric_loss(image, target, ssim_lambda, fused_ssim)
                          for image, target in zip(images, targets)))
    if len(losses) == 1:
        return losses[0], parts[0]
    return torch.stack(losses).mean(), {key: sum(p[key] for p in parts) / len(parts) for key in parts[0]}


@torch.no_grad()
def batch_mse(images: list, targets: list) -> float:
    """Mean over the views of each render's mean squared error (renders clamped to [0, 1])."""
    errors = [float(((image.detach().clamp(0, 1) - target) ** 2).mean()) for image, target in zip(images, targets)]
    return sum(errors) / len(errors)


def add_regulariser(regulariser, photometric: float) -> float:
    """Backpropagate the strategy's regulariser (a 0-dim tensor, or 0.0 when it has none) into the gradients
    of the photometric loss, once these are averaged over the ranks; returns photometric + regulariser,
    summed in float32 as the loss tensor would be. Its gradient is added once, after the batch's mean: the
    same sum in one process and on every rank (adding it on each rank before the average rounds otherwise)."""
    if not torch.is_tensor(regulariser):
        return photometric + regulariser
    regulariser.backward()
    value = regulariser.detach()
    return float(value.new_tensor(photometric) + value)


def train_step(trainer, step: int, readout: bool = True) -> dict:
    """One optimiser + strategy step of `trainer` (edgs.train.trainer.Trainer) on its rank's share of the next
    batch; returns the batch's loss, PSNR (dB, of the batch's mean squared error; None unless `readout`, which
    only the progress bar reads: its pass over the pixels changes nothing else) and loss parts, averaged
    over the ranks. Raises TrainingDiverged on a non-finite loss, before the optimiser step."""
    cfg, state, params, strategy = trainer.config, trainer.state, trainer.state.params, trainer.strategy
    parallel, timer = trainer.parallel, trainer.timer
    views = parallel.local_share(state.next_views(len(trainer.train_images), cfg.batch_size))
    factor = trainer.resolution.factor(step, cfg.steps)
    cameras, targets = zip(*(trainer.levels.get(view, factor) for view in views))
    sh_degree = schedules.sh_degree_at(step, cfg.sh_degree, cfg.sh_interval())
    lr = trainer.means_lr(step)
    for group in state.optimizers["means"].param_groups:
        group["lr"] = lr
    backgrounds = batch_backgrounds(cfg, trainer.background, len(views), parallel, trainer.device)
    live = live_rows(params)  # None, or the rows that lazy pruning has not made inert (edgs.train.inert)
    with timer("forward"):
        images, infos = render_batch(params, cameras, sh_degree, backgrounds, strategy.absgrad, live)
        info = infos[0] if len(infos) == 1 else infos  # the strategies take one render's info or a batch's list
        strategy.step_pre_backward(params, state.optimizers, state.strategy_state, step, info)
        photometric, parts = batch_loss(images, targets, cfg.loss.ssim_lambda, cfg.loss.fused_ssim)
        regulariser = strategy.regularisation(params)  # of the parameters only: the same on every rank
    if not parallel.active and not torch.isfinite(photometric + regulariser):  # across ranks: once averaged
        raise trainer.diverged(step, "loss")
    with timer("backward"):
        photometric.backward()
    readout = readout or parallel.active  # the ranks average the same scalars
    scalars = {"loss": float(photometric.detach()), "mse": batch_mse(images, targets) if readout else 0.0, **parts}
    if parallel.active:
        with timer("all-reduce"):
            scalars = parallel.average_gradients(params, scalars)
    with timer("backward"):
        scalars["loss"] = add_regulariser(regulariser, scalars["loss"])
    if parallel.active and not math.isfinite(scalars["loss"]):
        raise trainer.diverged(step, "loss")
    with timer("optimizer"):
        adam_step(state.optimizers, params, live)  # step() and zero_grad(set_to_none=True), as if compacted
    with timer("strategy"):
        strategy.step_post_backward(params, state.optimizers, state.strategy_state, step, info, lr=lr, live=live)
    mse = scalars.pop("mse")
    psnr = 10 * math.log10(1 / max(mse, 1e-12)) if readout else None
    return {"loss": scalars.pop("loss"), "psnr": psnr, **scalars}
