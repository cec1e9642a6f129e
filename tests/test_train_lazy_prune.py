"""Lazy pruning (edgs.train.inert) gives eager pruning's results bit for bit: the sigmoid and the fused Adam
step on arrays with inert rows against the same on the compacted arrays, and whole EDGS runs (with a
checkpoint / resume in the middle) against compact_every=1, the eager path."""
from __future__ import annotations

import json

import pytest
import torch

from edgs.train import inert
from edgs.train.config import TrainConfig, merge
from edgs.train.trainer import Trainer


def _lazy_and_compact(n: int, n_inert: int, seed: int, width: int = 3):
    """(lazy params (n, width) with n_inert inert rows, the compacted copy, the live rows)."""
    g = torch.Generator().manual_seed(seed)
    values = torch.randn(n, width, generator=g)
    logits = torch.randn(n, generator=g) * 3
    rows = torch.randperm(n, generator=g)[:n_inert]
    rows = torch.cat([rows, torch.arange(n - min(n_inert, 3), n)])  # some at the very end
    logits[rows] = inert.INERT_LOGIT
    live = torch.nonzero(logits != inert.INERT_LOGIT).squeeze(1)
    return {"opacities": logits, "values": values}, {"opacities": logits[live], "values": values[live]}, live


@pytest.mark.parametrize("n", [37, 1000, 1013, 40_011, 70_003])
def test_opacities_of_equal_the_compacted_sigmoid_forward_and_backward(n):
    lazy, compact, live = _lazy_and_compact(n, n // 7, seed=n)
    logits = lazy["opacities"].clone().requires_grad_(True)
    eager = compact["opacities"].clone().requires_grad_(True)
    out, ref = inert.opacities_of(logits), torch.sigmoid(eager)
    assert torch.equal(out[live], ref)
    assert bool((out[logits.detach() == inert.INERT_LOGIT] == 0).all())
    upstream = torch.randn(n, generator=torch.Generator().manual_seed(1))
    upstream[logits.detach() == inert.INERT_LOGIT] = 0  # culled rows get no gradient from the renderer
    out.backward(upstream)
    ref.backward(upstream[live])
    assert torch.equal(logits.grad[live], eager.grad)
    assert bool((logits.grad[logits.detach() == inert.INERT_LOGIT] == 0).all())
    # without inert rows it is torch.sigmoid itself
    assert torch.equal(inert.opacities_of(compact["opacities"]), torch.sigmoid(compact["opacities"]))


def _adam(tensor, fused=True):
    p = torch.nn.Parameter(tensor.clone())
    return p, torch.optim.Adam([{"params": [p], "lr": 0.01, "name": "x"}], eps=1e-15, betas=(0.9, 0.999), fused=fused)


@pytest.mark.parametrize("n,width", [(29, 3), (1000, 1), (1013, 3), (4099, 45), (70_003, 4)])
def test_adam_step_on_inert_rows_equals_adam_on_the_compacted_arrays(n, width):
    lazy, compact, live = _lazy_and_compact(n, n // 5, seed=n + width, width=width)
    p_lazy, opt_lazy = _adam(lazy["values"])
    p_eager, opt_eager = _adam(compact["values"])
    g = torch.Generator().manual_seed(7)
    for step in range(4):
        grad = torch.randn(n, width, generator=g) * (10.0 ** -step)
        grad[lazy["opacities"] == inert.INERT_LOGIT] = 0
        p_lazy.grad, p_eager.grad = grad.clone(), grad[live].clone()
        inert.adam_step({"x": opt_lazy}, {"opacities": lazy["opacities"]})
        inert.adam_step({"x": opt_eager}, {"opacities": compact["opacities"]})
        assert p_lazy.grad is None and p_eager.grad is None
        assert torch.equal(p_lazy.detach()[live], p_eager.detach()), step
        for key in ("exp_avg", "exp_avg_sq", "step"):
            a, b = opt_lazy.state[p_lazy][key], opt_eager.state[p_eager][key]
            assert torch.equal(a if key == "step" else a[live], b), (step, key)


W, H = 64, 48


def _config(tmp_path, compact_every: int, steps: int = 40, **over) -> TrainConfig:
    # init opacity 0.1 and prune at 0.095: the decay (every 10 steps) and the optimiser prune some Gaussians
    # at almost every step of the window (it ends at step 30 of 40), a few at a time
    base = {"out": str(tmp_path), "steps": steps, "init": {"method": "sfm"}, "checkpoint_every": 0,
            "eval": {"steps": [], "every": 10, "save_renders": False}, "log_every": 1, "random_background": True,
            "strategy": {"name": "edgs", "edgs": {"prune_opacity": 0.095, "prune_until": 22_500,
                                                  "compact_every": compact_every}}}
    return merge(merge(TrainConfig(), base), over)


def _trainer(cfg, scene):
    return Trainer(cfg, scene=scene, progress=False, log=lambda *a: None)


def _assert_same_state(a: Trainer, b: Trainer):
    for name in a.params:
        assert a.params[name].shape == b.params[name].shape, name
        assert torch.equal(a.params[name], b.params[name]), name
        sa, sb = a.state.optimizers[name].state_dict()["state"], b.state.optimizers[name].state_dict()["state"]
        assert sa.keys() == sb.keys()
        for k in sa:
            for key in sa[k]:
                assert torch.equal(sa[k][key], sb[k][key]), (name, key)
    assert a.state.strategy_state == b.state.strategy_state
    assert a.step == b.step


def _rows(history):
    return [{k: v for k, v in row.items() if k != "seconds"} for row in history]


@pytest.mark.parametrize("compact_every", [7, 50])  # 50: the default; the 5 % inert rule compacts sooner here
def test_lazy_run_equals_eager_run_with_a_resume_in_the_middle(tiny_scene, tmp_path, compact_every):
    eager = _trainer(_config(tmp_path / "eager", 1), tiny_scene)
    eager.setup()
    eager_metrics = eager.train()
    pruned = eager.state.strategy_state["pruned"]
    assert pruned > 40 and eager_metrics["num_gaussians"] == eager.initial_count - pruned

    lazy_cfg = _config(tmp_path / "lazy", compact_every)
    lazy = _trainer(lazy_cfg, tiny_scene)
    lazy.setup()
    assert lazy.train(stop_after=17) is None  # checkpoint at step 17 (between two compactions)
    assert inert.live_rows(lazy.state.params) is None  # the checkpoint compacted first
    resumed = _trainer(lazy_cfg, tiny_scene)
    resumed.setup(resume=True)
    assert resumed.step == 17
    lazy_metrics = resumed.train()
    _assert_same_state(eager, resumed)
    assert _rows(eager.history) == _rows(resumed.history)
    for key in ("test", "num_gaussians", "initial_gaussians", "steps"):
        assert eager_metrics[key] == lazy_metrics[key], key
    assert (tmp_path / "eager" / "point_cloud.ply").read_bytes() == (tmp_path / "lazy" / "point_cloud.ply").read_bytes()
    saved = json.loads((tmp_path / "lazy" / "metrics.json").read_text())
    assert saved["num_gaussians"] == eager_metrics["num_gaussians"]


def test_lazy_run_keeps_inert_rows_between_compactions(tiny_scene, tmp_path):
    """The inert rows really stay (and are culled) between compactions, and every read compacts."""
    cfg = _config(tmp_path / "lazy", 1000, eval={"steps": [], "every": 0})  # 12 of its 40 steps
    trainer = _trainer(cfg, tiny_scene)
    trainer.setup()
    trainer.strategy.max_inert_fraction = 1.0  # only the period (1000 steps) would compact
    seen = []  # (rows in the arrays, live Gaussians) after each step
    from edgs.train.step import train_step

    for step in range(12):
        train_step(trainer, step)
        seen.append((len(trainer.state.params["means"]), trainer.num_gaussians()))
    rows, live = zip(*seen)
    assert rows[-1] == trainer.initial_count and live[-1] < rows[-1]  # nothing compacted yet
    # inert rows are culled: the projection gives them no radius
    from edgs.train.rendering import render

    camera = trainer.scene.cameras[trainer.scene.train_ids[0]]
    _, _, info = render(trainer.state.params, camera, 0, torch.zeros(3))
    dead = trainer.state.params["opacities"].detach() == inert.INERT_LOGIT
    assert bool((info["radii"][0][dead] == 0).all())
    assert len(trainer.params["means"]) == live[-1]  # reading the Gaussians compacts them
    assert inert.live_rows(trainer.state.params) is None


def test_many_inert_rows_compact_before_the_period_ends(tiny_scene, tmp_path):
    trainer = _trainer(_config(tmp_path, 1000), tiny_scene)
    trainer.setup()
    from edgs.train.step import train_step

    rows = []
    for step in range(12):
        train_step(trainer, step)
        rows.append(len(trainer.state.params["means"]))
        n = rows[-1]
        assert n - trainer.num_gaussians() <= 0.05 * n + 1e-9  # never more than 5 % inert after a step
    assert rows[-1] < trainer.initial_count  # ... so it compacted within the 1000-step period


def test_compact_every_one_is_eager(tiny_scene, tmp_path):
    trainer = _trainer(_config(tmp_path, 1, steps=5), tiny_scene)
    trainer.setup()
    from edgs.train.step import train_step

    for step in range(5):
        train_step(trainer, step)
        assert inert.live_rows(trainer.state.params) is None
