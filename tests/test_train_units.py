"""Training building blocks: schedules, the MCMC relocation, EDGS pruning/decay, configs, checkpoints."""
from __future__ import annotations

import json
import math

import pytest
import torch

from edgs.errors import EdgsError
from edgs.io.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from edgs.train import schedules, strategies
from edgs.train.config import TrainConfig, from_dict, load_config, merge, save_config, to_dict


# -- schedules ----------------------------------------------------------------------
def test_position_lr_schedule_matches_3dgs_numbers():
    lr = lambda s, cap=0: schedules.means_lr(s, 1.6e-4, 1.6e-6, 30_000, cap)  # noqa: E731
    assert lr(0) == pytest.approx(1.6e-4)
    assert lr(30_000) == pytest.approx(1.6e-6)
    assert lr(15_000) == pytest.approx(1.6e-5)  # geometric mean at half way
    # EDGS: capped at the step-8000 value (~4.69e-5) for the first 8000 steps
    assert lr(8_000) == pytest.approx(1.6e-4 * 0.01 ** (8 / 30), rel=1e-9)
    assert lr(8_000) == pytest.approx(4.69e-5, rel=2e-3)
    assert lr(0, 8_000) == pytest.approx(lr(8_000)) and lr(7_999, 8_000) == pytest.approx(lr(8_000))
    assert lr(9_000, 8_000) == pytest.approx(lr(9_000))


def test_sh_degree_schedule():
    assert [schedules.sh_degree_at(s, 3, 1000) for s in (0, 999, 1000, 2500, 3000, 9000)] == [0, 0, 1, 2, 3, 3]


def test_edgs_runs_train_every_sh_band_from_step_0_unless_told():
    edgs = merge(TrainConfig(), {"steps": 3000})
    assert edgs.strategy.name == "edgs" and edgs.sh_interval() == 0
    assert schedules.sh_degree_at(0, edgs.sh_degree, edgs.sh_interval()) == 3
    ramp = merge(TrainConfig(), {"steps": 3000, "strategy": {"edgs": {"sh_degree_interval": None}}})
    assert ramp.sh_interval() == 100  # the trainer's 1000, scaled: the paper's ramp
    assert merge(TrainConfig(), {"steps": 3000, "strategy": {"edgs": {"sh_degree_interval": 2000}}}).sh_interval() == 200
    for name in ("3dgs", "mcmc"):  # the baselines keep the ramp
        assert merge(TrainConfig(), {"steps": 3000, "strategy": {"name": name}}).sh_interval() == 100
    with pytest.raises(EdgsError, match="SH degree interval"):
        merge(TrainConfig(), {"sh_degree_interval": -1, "strategy": {"name": "3dgs"}}).sh_interval()


def test_scaled_thresholds():
    cfg = merge(TrainConfig(), {"steps": 3000, "scale_schedule": True})
    assert cfg.scaled_step(8000) == 800 and cfg.scaled_step(15000) == 1500
    assert cfg.scaled_step(cfg.sh_degree_interval) == 100  # the trainer's SH interval under scale_schedule
    assert merge(TrainConfig(), {"steps": 3000}).scaled_step(8000) == 800  # scaled by default
    assert merge(TrainConfig(), {"steps": 3000, "scale_schedule": False}).scaled_step(8000) == 8000


def test_scale_schedule_flag_defaults_on_and_can_be_turned_off():
    import argparse

    from edgs.train import commands

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    commands.add_parser(sub)
    on = commands.config_from_args(parser.parse_args(["train", "s", "--out", "o", "--steps", "3000"]))
    off = commands.config_from_args(parser.parse_args(["train", "s", "--out", "o", "--steps", "3000",
                                                       "--no-scale-schedule"]))
    assert on.scale_schedule and on.scaled_step(15_000) == 1500 and on.scaled_step(on.sh_degree_interval) == 100
    assert not off.scale_schedule and off.scaled_step(15_000) == 15_000


# -- MCMC relocation ----------------------------------------------------------------------
def _paper_formula(o: float, n: int) -> tuple[float, float]:
    """3DGS-MCMC Eq. (9), the literal double sum."""
    new_o = 1 - (1 - o) ** (1 / n)
    denom = sum(math.comb(i - 1, k) * (-1) ** k * new_o ** (k + 1) / math.sqrt(k + 1)
                for i in range(1, n + 1) for k in range(i))
    return new_o, o / denom


def test_relocation_matches_paper_formula():
    # hand value: o = 0.5, N = 2 -> o' = 1 - sqrt(1/2), scale factor 0.5 / (2 o' - o'^2 / sqrt 2)
    new_o, new_s = strategies.relocation_update(torch.tensor([0.5]), torch.ones(1, 3), torch.tensor([2]))
    o2 = 1 - math.sqrt(0.5)
    assert float(new_o) == pytest.approx(o2, abs=1e-7)
    assert float(new_s[0, 0]) == pytest.approx(0.5 / (2 * o2 - o2 ** 2 / math.sqrt(2)), rel=1e-6)
    assert float(new_s[0, 0]) == pytest.approx(0.95215, abs=1e-5)
    # a grid of opacities and copy counts against the literal formula
    os_ = [0.01, 0.2, 0.5, 0.9, 0.99]
    ns = [1, 2, 3, 5, 8, 13]
    o = torch.tensor([a for a in os_ for _ in ns], dtype=torch.float64)
    n = torch.tensor([b for _ in os_ for b in ns])
    scales = torch.rand(len(o), 3, dtype=torch.float64) + 0.1
    got_o, got_s = strategies.relocation_update(o, scales, n)
    for j in range(len(o)):
        eo, es = _paper_formula(float(o[j]), int(n[j]))
        assert float(got_o[j]) == pytest.approx(eo, rel=1e-9)
        assert torch.allclose(got_s[j], scales[j] * es, rtol=1e-9)
    # N = 1 leaves a Gaussian unchanged; N copies of o' composite back to o
    assert torch.allclose(got_o[n == 1], o[n == 1]) and torch.allclose(got_s[n == 1], scales[n == 1])
    assert torch.allclose(1 - (1 - got_o) ** n, o, atol=1e-12)


def _params(n=20, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(torch.randn(n, 3, generator=g)),
        "quats": torch.nn.Parameter(torch.randn(n, 4, generator=g)),
        "scales": torch.nn.Parameter(torch.randn(n, 3, generator=g) - 3),
        "opacities": torch.nn.Parameter(torch.randn(n, generator=g) * 3),
        "sh0": torch.nn.Parameter(torch.randn(n, 1, 3, generator=g)),
        "shN": torch.nn.Parameter(torch.randn(n, 15, 3, generator=g)),
    })
    opt = {k: torch.optim.Adam([v], lr=1e-3) for k, v in p.items()}
    for v in p.values():
        v.grad = torch.ones_like(v)
    for o in opt.values():
        o.step()
    return p, opt


def test_mcmc_relocate_and_add_keep_optimizer_in_sync():
    torch.manual_seed(0)
    p, opt = _params(30)
    with torch.no_grad():
        p["opacities"].clamp_(min=-2.0)
        p["opacities"][:5] = -8.0  # dead
    before = torch.sigmoid(p["opacities"]).clone()
    n_dead = strategies.mcmc_relocate(p, opt, 0.005)
    assert n_dead == 5 and bool((torch.sigmoid(p["opacities"]) > 0.005).all())
    # the summed "coverage" 1 - prod(1 - o) of each sampled source and its copies is preserved:
    # here simply every live opacity that was sampled went down
    assert bool((torch.sigmoid(p["opacities"][5:]) <= before[5:] + 1e-6).all())
    strategies.mcmc_add(p, opt, 7, 0.005)
    assert len(p["means"]) == 37
    for name, o in opt.items():
        assert o.param_groups[0]["params"][0] is p[name]
        assert o.state[p[name]]["exp_avg"].shape == p[name].shape
    strategies.mcmc_inject_noise(p, 1.0)  # runs on the CPU


def test_mcmc_noise_is_covariance_shaped():
    """means move by Sigma @ eps: zero for opaque Gaussians, along the long axis for a needle."""
    torch.manual_seed(1)
    p = torch.nn.ParameterDict({
        "means": torch.nn.Parameter(torch.zeros(2, 3)),
        "quats": torch.nn.Parameter(torch.tensor([[1.0, 0, 0, 0]] * 2)),
        "scales": torch.nn.Parameter(torch.log(torch.tensor([[1.0, 1e-3, 1e-3]] * 2))),
        "opacities": torch.nn.Parameter(torch.tensor([-20.0, 20.0])),
    })
    strategies.mcmc_inject_noise(p, 1.0)
    m = p["means"].detach()
    assert abs(float(m[0, 0])) > 1e-3 and float(m[0, 1:].abs().max()) < 1e-5
    assert float(m[1].abs().max()) == 0.0


def test_edgs_strategy_prunes_and_decays():
    p, opt = _params(10)
    with torch.no_grad():
        p["opacities"][:] = 0.0
        p["opacities"][:3] = -10.0
    s = strategies.EdgsStrategy(0.005, 1, 100, math.log(1 / 0.99), 10, 100)
    state = s.initialize_state()
    s.step_post_backward(p, opt, state, 10, {})
    assert len(p["means"]) == 7 and state["pruned"] == 3
    assert torch.allclose(p["opacities"], torch.full((7,), -math.log(1 / 0.99)))
    assert opt["means"].state[p["means"]]["exp_avg"].shape == (7, 3)
    s.step_post_backward(p, opt, state, 11, {})  # not a decay step
    assert torch.allclose(p["opacities"], torch.full((7,), -math.log(1 / 0.99)))
    s.step_post_backward(p, opt, state, 120, {})  # past both thresholds
    assert torch.allclose(p["opacities"], torch.full((7,), -math.log(1 / 0.99)))


# -- configs and checkpoints ---------------------------------------------------------------
@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_config_round_trip(tmp_path, suffix):
    cfg = merge(TrainConfig(), {"steps": 123, "strategy": {"name": "mcmc", "mcmc": {"cap_max": 77}},
                                "init": {"method": "random", "edgs": {"num_references": 3}}, "eval": {"steps": [5, 9]}})
    save_config(cfg, tmp_path / f"c{suffix}")
    back = load_config(tmp_path / f"c{suffix}")
    assert back == cfg and back.strategy.mcmc.cap_max == 77 and back.init.edgs == {"num_references": 3}
    assert from_dict(TrainConfig, to_dict(cfg)) == cfg


def test_config_rejects_unknown_keys(tmp_path):
    (tmp_path / "bad.json").write_text(json.dumps({"optim": {"means_lrr": 1.0}}))
    with pytest.raises(EdgsError, match="means_lrr"):
        load_config(tmp_path / "bad.json")
    partial = tmp_path / "partial.yaml"
    partial.write_text("steps: 42\noptim:\n  scales_lr: 0.01\n")
    cfg = load_config(partial)
    assert cfg.steps == 42 and cfg.optim.scales_lr == 0.01 and cfg.optim.quats_lr == 1e-3


def test_config_reads_yaml_1_1_exponents_as_numbers_and_names_bad_values(tmp_path):
    """PyYAML reads 8e-05 (no dot) as a string: number fields take it as the float it means; a string that is
    no number, a non-integer for an integer field and init.edgs keys InitConfig lacks raise, naming the key."""
    path = tmp_path / "c.yaml"
    path.write_text("optim:\n  means_lr: 8e-05\ninit:\n  edgs:\n    tau_corr: 5e-2\n    num_references: 16\n")
    cfg = load_config(path)
    assert cfg.optim.means_lr == 8e-05 and isinstance(cfg.optim.means_lr, float)
    assert cfg.init.edgs == {"tau_corr": 0.05, "num_references": 16}
    cfg = merge(cfg, {"init": {"edgs": {"samples_per_reference": 4000}}})
    assert cfg.init.edgs == {"tau_corr": 0.05, "num_references": 16, "samples_per_reference": 4000}
    for text, key in [("optim:\n  means_lr: fast\n", "optim.means_lr"), ("steps: 2e3\n", "steps"),
                      ("init:\n  edgs:\n    num_refs: 3\n", "num_refs"),
                      ("init:\n  edgs:\n    num_references: 1e2\n", "init.edgs.num_references")]:
        path.write_text(text)
        with pytest.raises(EdgsError, match=key.replace(".", r"\.")):
            load_config(path)


def test_checkpoint_atomic_and_errors(tmp_path):
    save_checkpoint(tmp_path / "ckpt_0000010.pt", {"step": 10, "x": torch.arange(3)})
    save_checkpoint(tmp_path / "ckpt_0000020.pt", {"step": 20})
    assert latest_checkpoint(tmp_path).name == "ckpt_0000020.pt"
    assert load_checkpoint(tmp_path / "ckpt_0000010.pt")["x"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt_0000010.pt", "ckpt_0000020.pt"]  # no temporaries
    (tmp_path / "broken.pt").write_bytes(b"garbage")
    with pytest.raises(EdgsError, match="broken.pt"):
        load_checkpoint(tmp_path / "broken.pt")
    with pytest.raises(EdgsError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_knn_scales_match_a_brute_force_reference():
    import numpy as np

    from edgs.gaussians import knn_scales

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(300, 3)) * np.array([1.0, 2.0, 0.5])
    pts[1] = pts[0]  # a duplicate pair
    pts[2] = pts[0]
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    expected = np.sqrt((np.sort(d, axis=1)[:, :3] ** 2).mean(axis=1))
    got = knn_scales(pts)
    np.testing.assert_allclose(got[3:], expected[3:], rtol=1e-12)
    # the triple's nearest three include two at distance 0: still positive and above the floor
    extent = np.ptp(pts, axis=0).max()
    np.testing.assert_allclose(got[:3], np.maximum(expected[:3], 1e-7 * extent), rtol=1e-12)
    assert (got > 0).all()
    np.testing.assert_array_equal(knn_scales(pts[:1]), [0.01])
    two = knn_scales(np.array([[0.0, 0, 0], [3.0, 4.0, 0]]))
    np.testing.assert_allclose(two, [5.0, 5.0])


def test_edgs_trains_colours_and_scales_at_its_scaled_rates_and_the_others_at_3dgs_rates():
    """strategy.edgs.sh_lr_scale multiplies sh0/shN learning rates of EDGS runs only, scales_lr_scale their
    scales' rate, means_lr_scale their positions' (1.0: the 3DGS rates)."""
    import pytest
    import torch

    from edgs.errors import EdgsError
    from edgs.train.config import TrainConfig, merge
    from edgs.train.rendering import PARAM_NAMES
    from edgs.train.state import build_optimizers

    base = TrainConfig()
    params = torch.nn.ParameterDict({name: torch.nn.Parameter(torch.zeros(4, 3)) for name in PARAM_NAMES})

    def lrs(cfg):
        return {k: o.param_groups[0]["lr"] for k, o in build_optimizers(params, cfg.strategy_optim(), 1.0).items()}

    edgs = lrs(merge(base, {"strategy": {"name": "edgs"}}))
    gs = lrs(merge(base, {"strategy": {"name": "3dgs"}}))
    paper = lrs(merge(base, {"strategy": {"name": "edgs", "edgs": {"sh_lr_scale": 1.0, "scales_lr_scale": 1.0,
                                                                   "means_lr_scale": 1.0}}}))
    assert edgs["sh0"] == pytest.approx(4 * 2.5e-3) and edgs["shN"] == pytest.approx(4 * 2.5e-3 / 20)
    assert edgs["scales"] == pytest.approx(8 * 5e-3)
    assert gs["sh0"] == paper["sh0"] == 2.5e-3 and gs["shN"] == paper["shN"] == 2.5e-3 / 20
    assert gs["scales"] == paper["scales"] == 5e-3
    assert all(edgs[k] == gs[k] == paper[k] for k in PARAM_NAMES if k not in ("sh0", "shN", "scales", "means"))
    assert gs["means"] == paper["means"] == 1.6e-4 and edgs["means"] == pytest.approx(1.5 * 1.6e-4)
    fast = merge(base, {"strategy": {"name": "edgs", "edgs": {"means_lr_scale": 3.0}}})
    assert lrs(fast)["means"] == pytest.approx(3 * 1.6e-4)
    assert fast.strategy_optim().means_lr_final == pytest.approx(3 * 1.6e-6)
    assert merge(base, {"strategy": {"name": "3dgs", "edgs": {"means_lr_scale": 3.0}}}).strategy_optim() == base.optim
    for name in ("sh_lr_scale", "scales_lr_scale", "means_lr_scale"):
        with pytest.raises(EdgsError, match=name):
            merge(base, {"strategy": {"edgs": {name: 0.0}}}).strategy_optim()
