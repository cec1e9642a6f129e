"""--batch-size B in one process: a batch of one is the single-view step bit for bit, the batch loss and its
gradients are the mean of the views', the 3DGS statistics of a batch are the sum of its renders', batches
run across epochs, and batched runs keep --coarse-to-fine and --time-budget working."""
from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import torch

from edgs.errors import EdgsError
from edgs.train import schedules
from edgs.train.config import TrainConfig, merge
from edgs.train.distributed import DataParallel
from edgs.train.losses import photometric_loss
from edgs.train.rendering import render
from edgs.train.state import TrainState
from edgs.train.step import batch_loss, render_batch
from edgs.train.strategies import DefaultStrategy3DGS
from edgs.train.trainer import Trainer

W, H = 64, 48
REFINE = {"refine_start_iter": 3, "refine_every": 3, "reset_every": 9}  # 3DGS refines inside a few steps


def _config(tmp_path, name="run", **over):
    base = {"out": str(tmp_path / name), "steps": 12, "init": {"method": "sfm"}, "checkpoint_every": 0,
            "eval": {"steps": [], "every": 0, "save_renders": False}, "log_every": 1, "scale_schedule": False}
    return merge(merge(TrainConfig(), base), over)


def _trainer(cfg, scene):
    trainer = Trainer(cfg, scene=scene, progress=False, log=lambda *a: None)
    trainer.setup()
    return trainer


def _single_view_step(trainer, step):
    """The training step as it was before batches (one view, one render, its loss), written out here."""
    cfg, state, params, strategy = trainer.config, trainer.state, trainer.state.params, trainer.strategy
    view = state.next_view(len(trainer.train_images))
    camera, target = trainer.levels.get(view, trainer.resolution.factor(step, cfg.steps))
    sh_degree = schedules.sh_degree_at(step, cfg.sh_degree, cfg.sh_interval())
    lr = trainer.means_lr(step)
    for group in state.optimizers["means"].param_groups:
        group["lr"] = lr
    background = torch.rand(3) if cfg.random_background else trainer.background
    image, _, info = render(params, camera, sh_degree, background, strategy.absgrad)
    strategy.step_pre_backward(params, state.optimizers, state.strategy_state, step, info)
    loss, _ = photometric_loss(image, target, cfg.loss.ssim_lambda, cfg.loss.fused_ssim)
    (loss + strategy.regularisation(params)).backward()
    for optimizer in state.optimizers.values():
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
    strategy.step_post_backward(params, state.optimizers, state.strategy_state, step, info, lr=lr)


@pytest.mark.parametrize("strategy", ["3dgs", "mcmc"])
def test_a_batch_of_one_is_the_single_view_step(tiny_scene, tmp_path, strategy):
    over = {"random_background": True, "coarse_fraction": 0.5,
            "strategy": {"name": strategy, "default": REFINE,
                         "mcmc": {"refine_start_iter": 3, "refine_every": 3, "cap_max": 1200}}}
    batched = _trainer(_config(tmp_path, "a", **over), tiny_scene)  # setup seeds the global RNGs
    for step in range(12):
        batched.train_step(step)
    single = _trainer(_config(tmp_path, "b", **over), tiny_scene)  # ... and again
    for step in range(12):
        _single_view_step(single, step)
    assert len(single.params["means"]) != single.initial_count  # the strategy changed the model
    for name, p in single.params.items():
        assert torch.equal(p, batched.params[name]), name


def _views(trainer, ids, factor=1):
    cameras, targets = zip(*(trainer.levels.get(i, factor) for i in ids))
    return list(cameras), list(targets)


def _grads(trainer, cameras, targets):
    """(loss, gradients) of the batch loss of `cameras` at SH degree 1."""
    params = trainer.params
    for p in params.values():
        p.grad = None
    backgrounds = trainer.background.reshape(1, 3).repeat(len(cameras), 1)
    images, _ = render_batch(params, cameras, 1, backgrounds)
    loss, _ = batch_loss(images, targets, 0.2, True)
    loss.backward()
    return loss.detach(), {k: p.grad.clone() for k, p in params.items()}


def test_the_batch_loss_and_its_gradients_are_the_mean_of_the_views(tiny_scene, tmp_path):
    trainer = _trainer(_config(tmp_path), tiny_scene)
    # one view at full resolution, one at half: views of different sizes share a batch
    (cam_a,), (tgt_a,) = _views(trainer, [0])
    (cam_b,), (tgt_b,) = _views(trainer, [5], factor=2)
    assert tgt_a.shape != tgt_b.shape
    loss_ab, grads_ab = _grads(trainer, [cam_a, cam_b], [tgt_a, tgt_b])
    loss_a, grads_a = _grads(trainer, [cam_a], [tgt_a])
    loss_b, grads_b = _grads(trainer, [cam_b], [tgt_b])
    assert torch.allclose(loss_ab, (loss_a + loss_b) / 2, rtol=1e-6, atol=0)
    for name, g in grads_ab.items():
        assert torch.allclose(g, (grads_a[name] + grads_b[name]) / 2, rtol=1e-5, atol=1e-12), name
    assert float(grads_ab["means"].abs().sum()) > 0


def _statistics(trainer, cameras, targets, state=None):
    """3DGS state after one batch's accumulation (screen-space gradient norms and counts)."""
    strategy = DefaultStrategy3DGS.from_config(trainer.config)
    state = state or strategy.initialize_state(scene_scale=1.0)
    params = trainer.params
    backgrounds = trainer.background.reshape(1, 3).repeat(len(cameras), 1)
    images, infos = render_batch(params, cameras, 0, backgrounds)
    info = infos[0] if len(infos) == 1 else infos
    strategy.step_pre_backward(params, {}, state, 0, info)
    batch_loss(images, targets, 0.2, True)[0].backward()
    strategy._update_state(params, state, info)
    for p in params.values():
        p.grad = None
    return state


def test_strategy_statistics_of_a_batch_are_the_sum_of_the_single_renders(tiny_scene, tmp_path):
    trainer = _trainer(_config(tmp_path, strategy={"name": "3dgs"}), tiny_scene)
    cameras, targets = _views(trainer, [1, 2, 7])
    batch = _statistics(trainer, cameras, targets)
    singles = [_statistics(trainer, [c], [t]) for c, t in zip(cameras, targets)]
    assert batch["count"].max() == 3 and float(batch["grad2d"].sum()) > 0
    for key in ("grad2d", "count"):
        total = sum(s[key] for s in singles)
        assert torch.allclose(batch[key], total, rtol=1e-5, atol=1e-10), key
    # a batch adds onto what earlier steps accumulated
    again = _statistics(trainer, cameras, targets, state={k: (v.clone() if torch.is_tensor(v) else v)
                                                          for k, v in batch.items()})
    assert torch.allclose(again["grad2d"], 2 * batch["grad2d"], rtol=1e-5)


def test_batches_take_the_next_views_of_the_epoch_order_across_epochs():
    def state():
        return TrainState(params=None, optimizers={}, strategy_state={}, order_rng=np.random.default_rng(3))

    batched, single = state(), state()
    batches = [batched.next_views(5, 3) for _ in range(4)]  # 12 views: two epochs of 5 and a bit
    assert [v for b in batches for v in b] == [single.next_view(5) for _ in range(12)]
    assert sorted(batches[0] + batches[1][:2]) == list(range(5))  # the first epoch, then the second's start


def test_batch_size_flag_and_its_errors():
    from edgs.train import commands

    parser = argparse.ArgumentParser()
    commands.add_parser(parser.add_subparsers())
    args = parser.parse_args(["train", "s", "--out", "o", "--batch-size", "4"])
    assert commands.config_from_args(args).batch_size == 4
    assert commands.config_from_args(parser.parse_args(["train", "s", "--out", "o"])).batch_size == 1
    with pytest.raises(EdgsError, match="--batch-size"):
        commands.config_from_args(parser.parse_args(["train", "s", "--out", "o", "--batch-size", "0"]))
    two = DataParallel(rank=1, world_size=2)
    assert two.views_per_rank(4) == 2 and two.local_share([5, 6, 7, 8]) == [7, 8]
    with pytest.raises(EdgsError, match="does not split evenly between 2 processes"):
        two.views_per_rank(3)
    one = DataParallel()  # one process: every exchange is the identity
    assert not one.active and one.is_main and one.local_share([1, 2, 3]) == [1, 2, 3]
    assert one.broadcast("x") == "x" and one.any_of(True, False) == [True, False]
    assert one.average_gradients({}, {"loss": 0.5}) == {"loss": 0.5}


def test_batched_runs_keep_coarse_to_fine_and_the_time_budget(tiny_scene, tmp_path, monkeypatch):
    from edgs.train import budget

    class NeverStop:
        def check(self, *_):
            return False

    monkeypatch.setattr(budget, "guard_for", lambda plan: NeverStop())
    over = {"batch_size": 3, "coarse_fraction": 0.5, "random_background": True, "strategy": {"name": "3dgs",
            "default": REFINE}}
    budgeted = _trainer(_config(tmp_path, "a", steps=24, time_budget="1h", **over), tiny_scene)
    assert budgeted.budget_plan.steps == 24 and budgeted.budget_plan.limited_by == "steps"
    assert {key[1] for key in budgeted.levels._cache} == {4}  # the probe's batch steps rendered at 1/4
    metrics = budgeted.train()
    assert {key[1] for key in budgeted.levels._cache} == {4, 2}
    plain = _trainer(_config(tmp_path, "b", steps=24, **over), tiny_scene)
    plain.train()
    for name, p in plain.params.items():  # the probe's batch steps left no trace
        assert torch.equal(p, budgeted.params[name]), name
    assert metrics["steps"] == 24 and math.isfinite(metrics["test"]["psnr"])


def test_edgs_position_rate_follows_means_lr_scale_at_every_step(tiny_scene, tmp_path):
    """strategy.edgs.means_lr_scale multiplies the whole position schedule of an EDGS run (the EDGS cap
    included): the trainer's per-step rate and its optimiser's initial rate."""
    rates = {}
    for scale in (1.0, 2.5):
        cfg = _config(tmp_path, f"m{scale}", steps=30, scale_schedule=True,
                      strategy={"name": "edgs", "edgs": {"means_lr_scale": scale}})
        trainer = _trainer(cfg, tiny_scene)
        rates[scale] = [trainer.means_lr(step) for step in (0, 3, 7, 20, 29)]
        assert trainer.state.optimizers["means"].param_groups[0]["lr"] == pytest.approx(
            scale * cfg.optim.means_lr * trainer.extent)
    assert rates[1.0][0] == rates[1.0][2] > rates[1.0][3] > rates[1.0][4]  # capped for 8000/30000 of the steps
    np.testing.assert_allclose(rates[2.5], 2.5 * np.array(rates[1.0]), rtol=1e-12)


@pytest.mark.parametrize("strategy,trains_bands", [("edgs", True), ("3dgs", False)])
def test_edgs_trains_the_sh_bands_from_the_first_step(tiny_scene, tmp_path, strategy, trains_bands):
    # EDGS runs take every SH band from step 0 (strategy.edgs.sh_degree_interval = 0); 3DGS keeps the
    # ramp, under which the higher bands get no gradient (and Adam leaves them) before the first increase
    trainer = _trainer(_config(tmp_path, strategy, strategy={"name": strategy}), tiny_scene)
    before = trainer.params["shN"].detach().clone()
    trainer.train_step(0)
    changed = not torch.equal(trainer.params["shN"].detach(), before)
    assert changed == trains_bands
