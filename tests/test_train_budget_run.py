"""--time-budget and --coarse-to-fine in the trainer: a budgeted run is exactly the run of the step count it
chose, a run whose pace turns slow stops before its deadline, long CPU runs warn, early steps render small."""
from __future__ import annotations

import json
import time

import pytest
import torch

from edgs.errors import EdgsError
from edgs.train import budget
from edgs.train.config import TrainConfig, merge
from edgs.train.trainer import Trainer

W, H = 64, 48


def _config(tmp_path, name="run", **over):
    base = {"out": str(tmp_path / name), "steps": 60, "init": {"method": "sfm"}, "checkpoint_every": 0,
            "eval": {"steps": [], "every": 0, "save_renders": False}, "log_every": 1}
    return merge(merge(TrainConfig(), base), over)


def _trainer(cfg, scene, logs=None, callbacks=None):
    log = (lambda *a: logs.append(" ".join(map(str, a)))) if logs is not None else (lambda *a: None)
    trainer = Trainer(cfg, scene=scene, progress=False, log=log, callbacks=callbacks)
    trainer.setup()
    return trainer


class _NeverStop:
    def check(self, *_):
        return False


def test_a_budgeted_run_is_the_run_of_the_steps_it_chose(tiny_scene, tmp_path, monkeypatch):
    monkeypatch.setattr(budget, "guard_for", lambda plan: _NeverStop())  # the plan alone decides here
    cfg = _config(tmp_path, steps=100_000, time_budget="4s")
    trainer = _trainer(cfg, tiny_scene)
    plan = trainer.budget_plan
    assert plan.limited_by == "budget" and 100 <= plan.steps < 100_000 and trainer.config.steps == plan.steps
    metrics = trainer.train()
    same = _trainer(_config(tmp_path, "plain", steps=plan.steps), tiny_scene)
    plain = same.train()
    for name in trainer.params:  # the probe steps left no trace: parameters equal bit for bit
        assert torch.equal(trainer.params[name], same.params[name]), name
    assert metrics["test"]["psnr"] == plain["test"]["psnr"]
    recorded = json.loads((tmp_path / "run" / "metrics.json").read_text())["time_budget"]
    assert recorded["steps"] == plan.steps and recorded["budget_seconds"] == 4.0 and recorded["requested_steps"] == 100_000
    assert recorded["stopped_early_at"] is None and recorded["elapsed_seconds"] > 0
    assert f"steps: {plan.steps}" in (tmp_path / "run" / "config.yaml").read_text()


def test_a_run_whose_steps_turn_slow_stops_before_its_deadline(tiny_scene, tmp_path):
    cfg = _config(tmp_path, steps=100_000, time_budget="5s")
    logs = []
    slow_after = {}

    def slow_down(step, _params):  # from the 30th step on, each step takes 50 ms more than planned
        slow_after.setdefault("step", step) if step >= 30 else None
        if step >= 30:
            time.sleep(0.05)

    trainer = _trainer(cfg, tiny_scene, logs, callbacks=[slow_down])
    planned = trainer.config.steps
    metrics = trainer.train()
    assert metrics is not None  # finished with an evaluation, not a checkpoint-and-stop
    stopped = metrics["time_budget"]["stopped_early_at"]
    assert stopped is not None and stopped < planned and metrics["steps"] == stopped
    assert metrics["time_budget"]["elapsed_seconds"] <= 5.0 * 1.05, metrics["time_budget"]
    assert any("stopping after step" in line for line in logs)


def test_a_long_cpu_run_without_a_budget_says_so(tiny_scene, tmp_path, monkeypatch):
    monkeypatch.setattr(budget, "LONG_RUN_SECONDS", 0.5)
    logs = []
    trainer = _trainer(_config(tmp_path, steps=400), tiny_scene, logs)
    trainer.train(stop_after=25)
    warnings = [line for line in logs if line.startswith("warning: this run would take")]
    assert len(warnings) == 1 and "--time-budget" in warnings[0] and "--data-factor" in warnings[0]


def test_coarse_to_fine_renders_the_first_steps_small(tiny_scene, tmp_path, monkeypatch):
    import edgs.train.step as step_module  # the training step renders there

    sizes = []
    real_render = step_module.render

    def recording_render(params, camera, *args, **kwargs):
        sizes.append((camera.width, camera.height))
        return real_render(params, camera, *args, **kwargs)

    monkeypatch.setattr(step_module, "render", recording_render)
    trainer = _trainer(_config(tmp_path, steps=40, coarse_fraction=0.5), tiny_scene)
    trainer.train()
    assert sizes[:10] == [(16, 12)] * 10 and sizes[10:20] == [(32, 24)] * 10 and set(sizes[20:]) == {(W, H)}


def test_bad_budget_and_coarse_options_name_the_flag(tmp_path):
    import argparse

    from edgs.train.commands import config_from_args

    args = argparse.Namespace(scene="s", out=str(tmp_path), time_budget="ten minutes", coarse_to_fine=None)
    with pytest.raises(EdgsError, match="--time-budget"):
        config_from_args(args)
    args = argparse.Namespace(scene="s", out=str(tmp_path), time_budget=None, coarse_to_fine=1.5)
    with pytest.raises(EdgsError, match="--coarse-to-fine"):
        config_from_args(args)
