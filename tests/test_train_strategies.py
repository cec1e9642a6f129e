"""What each strategy tells the trainer (initial opacity, absgrad, position-LR cap, regularisers), the
strategy name `edgs` and its old name `none`, and a regulariser weight of 0 under MCMC."""
from __future__ import annotations

import argparse

import pytest
import torch

from edgs.train.config import StrategyConfig, TrainConfig, load_config, merge, save_config
from edgs.train.strategies import (DefaultStrategy3DGS, EdgsStrategy, MCMCStrategyCPU, STRATEGIES, build_strategy)


def _cfg(name: str, **over) -> TrainConfig:
    return merge(TrainConfig(steps=3000), {"strategy": {"name": name}, **over})


def _params(n=16):
    g = torch.Generator().manual_seed(0)
    return torch.nn.ParameterDict({"opacities": torch.nn.Parameter(torch.randn(n, generator=g)),
                                   "scales": torch.nn.Parameter(torch.randn(n, 3, generator=g) - 3)})


def test_each_strategy_carries_its_trainer_hooks():
    edgs, adc, mcmc = (build_strategy(_cfg(n)) for n in ("edgs", "3dgs", "mcmc"))
    assert (type(edgs), type(adc), type(mcmc)) == (EdgsStrategy, DefaultStrategy3DGS, MCMCStrategyCPU)
    assert (edgs.initial_opacity, adc.initial_opacity, mcmc.initial_opacity) == (0.1, 0.1, 0.5)
    # the EDGS position-LR cap (8000 of 30k steps), scaled to 3000 steps; no cap elsewhere
    assert (edgs.means_lr_cap_until, adc.means_lr_cap_until, mcmc.means_lr_cap_until) == (800, 0, 0)
    assert not edgs.absgrad and not adc.absgrad and not mcmc.absgrad
    assert build_strategy(_cfg("3dgs", strategy={"name": "3dgs", "default": {"absgrad": True}})).absgrad
    # regularisers: MCMC's defaults, off for the other two
    assert (mcmc.opacity_reg, mcmc.scale_reg) == (0.01, 0.01)
    assert (edgs.opacity_reg, edgs.scale_reg, adc.opacity_reg, adc.scale_reg) == (0.0, 0.0, 0.0, 0.0)
    assert edgs.regularisation(_params()) == 0.0
    # one call for all three: state from the scene scale, post-backward with the position LR
    for strategy in (edgs, adc, mcmc):
        assert isinstance(strategy.initialize_state(scene_scale=2.0), dict)
    assert set(STRATEGIES) == {"edgs", "3dgs", "mcmc"}


def test_mcmc_regulariser_weight_zero_is_honoured():
    params = _params()
    default = build_strategy(_cfg("mcmc"))
    expected = 0.01 * torch.sigmoid(params["opacities"]).mean() + 0.01 * torch.exp(params["scales"]).mean()
    assert torch.equal(default.regularisation(params), 0.0 + expected)
    off = build_strategy(_cfg("mcmc", loss={"opacity_reg": 0.0, "scale_reg": 0.0}))
    assert (off.opacity_reg, off.scale_reg) == (0.0, 0.0) and off.regularisation(params) == 0.0
    only_scale = build_strategy(_cfg("mcmc", loss={"opacity_reg": 0.0}))
    assert (only_scale.opacity_reg, only_scale.scale_reg) == (0.0, 0.01)
    # an explicit weight applies under any strategy
    assert build_strategy(_cfg("3dgs", loss={"opacity_reg": 0.05})).opacity_reg == 0.05


def test_none_is_the_old_name_of_edgs(tmp_path):
    assert TrainConfig().strategy.name == "edgs"
    assert StrategyConfig(name="none").name == "edgs"
    assert merge(TrainConfig(), {"strategy": {"name": "none"}}).strategy.name == "edgs"
    assert type(build_strategy(_cfg("none"))) is EdgsStrategy
    # an old config file / run folder with "none" still loads, and is saved with today's name
    old = tmp_path / "config.yaml"
    old.write_text("steps: 50\nstrategy:\n  name: none\n")
    cfg = load_config(old)
    assert cfg.strategy.name == "edgs" and cfg.steps == 50
    save_config(cfg, tmp_path / "again.yaml")
    assert "name: edgs" in (tmp_path / "again.yaml").read_text()
    # the command line takes both names
    from edgs.train import commands

    parser = argparse.ArgumentParser()
    commands.add_parser(parser.add_subparsers())
    for name in ("none", "edgs"):
        args = parser.parse_args(["train", "s", "--out", "o", "--strategy", name])
        assert commands.config_from_args(args).strategy.name == "edgs"


def test_bench_recipes_keep_their_strategy_name_and_hash(tmp_path):
    """The bench writes strategy 'none' in its recipes (and so in its result identities); the trainer
    normalises it, the recipe (what a job's fingerprint hashes) keeps it."""
    from edgs.bench.runner import Job
    from edgs.bench.scenes import resolve_scene
    from edgs.bench.suites import BUDGETS, BenchConfig
    from edgs.bench.trainer_runner import TrainerRunner

    job = Job("custom", resolve_scene("generated", generated=(8, 32, 24, 0)), BenchConfig("edgs", "x", strategy="none"),
              BUDGETS["tiny"], tmp_path / "run")
    assert job.recipe()["strategy"] == "none"
    assert TrainerRunner().train_config(job).strategy.name == "edgs"
    renamed = Job("custom", job.scene, BenchConfig("edgs", "x", strategy="edgs"), BUDGETS["tiny"], tmp_path / "run")
    assert renamed.fingerprint() != job.fingerprint()  # so the bench must keep writing "none" (it does)


def test_unknown_strategy_names_the_choices():
    from edgs.errors import EdgsError

    with pytest.raises(EdgsError, match="unknown strategy 'bogus' \\(choose edgs, 3dgs, mcmc\\)"):
        build_strategy(_cfg("bogus"))
