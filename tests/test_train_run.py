"""Training on tiny generated scenes: loss falls, PSNR floor, .ply round trip, resume equivalence,
strategy behaviour, divergence handling, Ctrl-C, and the train/eval commands."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from edgs.errors import EdgsError
from edgs.train.config import TrainConfig, merge
from edgs.train.trainer import Trainer, TrainingDiverged

W, H = 64, 48
# measured on this scene (docs/results.md): sfm init, strategy edgs, black background, 150 steps ->
# 13.37 dB on the 2 test views; the floor leaves ~0.9 dB for platform / rasteriser differences.
PSNR_FLOOR_150 = 12.5


def _config(tmp_path, **over):
    base = {"out": str(tmp_path / "run"), "steps": 60, "init": {"method": "sfm"}, "checkpoint_every": 0,
            "eval": {"steps": [], "every": 0, "save_renders": True}, "log_every": 1}
    cfg = merge(TrainConfig(), base)
    return merge(cfg, over)


def _run(cfg, scene, counts=None, stop_after=None, resume=False):
    callbacks = [lambda s, p: counts.append(len(p["means"]))] if counts is not None else []
    trainer = Trainer(cfg, scene=scene, progress=False, log=lambda *a: None, callbacks=callbacks)
    trainer.setup(resume=resume)
    return trainer, trainer.train(stop_after=stop_after)


def test_loss_falls_and_reaches_psnr_floor(tiny_scene, tmp_path):
    cfg = _config(tmp_path, steps=150, eval={"every": 25})
    trainer, metrics = _run(cfg, tiny_scene)
    rows = trainer.history
    assert [r["step"] for r in rows] == [0, 25, 50, 75, 100, 125, 150]
    losses = [r["loss"] for r in rows[1:]]
    assert all(b < a for a, b in zip(losses, losses[1:])), losses
    assert losses[-1] < 0.92 * losses[0], losses  # measured 0.333 -> 0.286
    assert rows[-1]["psnr"] > rows[0]["psnr"] + 1.2  # measured 11.52 -> 13.37 dB
    assert metrics["test"]["psnr"] >= PSNR_FLOOR_150, metrics["test"]
    assert metrics["test"]["lpips"] is None and "lpips_reason" in metrics
    # outputs of a finished run
    out = tmp_path / "run"
    for name in ("config.yaml", "metrics.json", "convergence.csv", "point_cloud.ply", "psnr_over_time.png"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "metrics.json").read_text())
    assert set(saved["seconds"]) >= {"init", "train", "total"} and saved["steps"] == 150
    assert len(list((out / "test" / "renders").glob("*.png"))) == len(tiny_scene.test_ids)
    with open(out / "convergence.csv") as fh:
        header = next(csv.reader(fh))
    assert header == ["step", "seconds", "loss", "psnr", "ssim", "num_gaussians"]
    # the final protocol PSNR (from the PNG files) equals the in-memory one of the last row
    assert abs(saved["test"]["psnr"] - rows[-1]["psnr"]) < 1e-6


def test_zero_steps_evaluates_and_exports_the_init(tiny_scene, tmp_path):
    """--steps 0: the run ends at once with the init as its model; the curve's one row and the protocol
    evaluation agree, and the .ply holds the initial Gaussians."""
    from edgs.io.ply import read_ply

    trainer, metrics = _run(_config(tmp_path, steps=0), tiny_scene)
    assert [r["step"] for r in trainer.history] == [0]
    assert metrics["steps"] == 0 and metrics["num_gaussians"] == metrics["initial_gaussians"]
    assert abs(metrics["test"]["psnr"] - trainer.history[0]["psnr"]) < 1e-6
    exported = tiny_scene.normalization.apply_gaussians(read_ply(tmp_path / "run" / "point_cloud.ply"))
    assert torch.allclose(exported.means, trainer.export_gaussians().means, atol=1e-5)
    assert (tmp_path / "run" / "psnr_over_time.png").is_file()


def test_ply_round_trip_world_frame(tiny_scene, tmp_path):
    from edgs.io.ply import read_ply
    from edgs.train.rendering import gaussians_to_params, render_image

    trainer, _ = _run(_config(tmp_path, steps=20), tiny_scene)
    world = read_ply(tmp_path / "run" / "point_cloud.ply")
    back = tiny_scene.normalization.apply_gaussians(world)
    live = trainer.export_gaussians()
    assert torch.allclose(back.means, live.means, atol=1e-5)
    assert torch.allclose(back.log_scales, live.log_scales, atol=1e-5)
    for name in ("quats", "opacity_logits", "sh0", "shN"):
        assert torch.equal(getattr(back, name), getattr(live, name)), name
    # the world-frame model seen by the world-frame camera = the normalised render
    cam_w = tiny_scene.cameras[tiny_scene.test_ids[0]]
    cam_n = trainer.scene.cameras[tiny_scene.test_ids[0]]
    a = render_image(gaussians_to_params(world, "cpu"), cam_w, 3, np.zeros(3))
    b = render_image(trainer.params, cam_n, trainer.active_sh_degree(), np.zeros(3))
    assert float((a - b).abs().max()) < 2e-3


@pytest.mark.parametrize("strategy", ["mcmc", "3dgs", "edgs"])
def test_resume_equals_uninterrupted_run(tiny_scene, tmp_path, strategy):
    over = {"steps": 24, "random_background": True, "checkpoint_every": 0,
            "strategy": {"name": strategy,
                         "mcmc": {"refine_start_iter": 5, "refine_every": 6, "cap_max": 1000},
                         "default": {"refine_start_iter": 5, "refine_every": 6, "reset_every": 18}}}
    full, _ = _run(_config(tmp_path / "a", **over), tiny_scene)
    cfg_b = _config(tmp_path / "b", **over)
    part, result = _run(cfg_b, tiny_scene, stop_after=13)
    assert result is None and part.step == 13
    del part
    torch.manual_seed(12345)  # whatever happens in between must not matter
    np.random.seed(999)
    resumed, _ = _run(cfg_b, tiny_scene, resume=True)
    assert resumed.step == 24
    for name, p in full.params.items():
        q = resumed.params[name]
        assert p.shape == q.shape, name
        assert torch.equal(p, q), (name, float((p - q).abs().max()))  # bit-identical


def test_strategy_edgs_only_shrinks(tiny_scene, tmp_path):
    counts = []
    # init opacity 0.1; the logit decay (0.01 every 10 steps) takes idle Gaussians below 0.095 in 60 steps
    cfg = _config(tmp_path, steps=60, strategy={"name": "edgs", "edgs": {"prune_opacity": 0.095}})
    trainer, metrics = _run(cfg, tiny_scene, counts)
    assert all(b <= a for a, b in zip(counts, counts[1:]))
    assert counts[-1] < trainer.initial_count  # some pruning happened
    assert metrics["num_gaussians"] == counts[-1]


def test_strategy_3dgs_grows_then_prunes(tiny_scene, tmp_path):
    counts, events = [], []
    cfg = _config(tmp_path, steps=125, scale_schedule=False, strategy={"name": "3dgs", "default": {
        "refine_start_iter": 30, "refine_every": 30, "refine_stop_iter": 122, "reset_every": 60,
        "prune_opa": 0.05}})
    trainer = Trainer(cfg, scene=tiny_scene, progress=False, log=lambda *a: None,
                      callbacks=[lambda s, p: counts.append(len(p["means"]))])
    trainer.setup()
    grow, prune = trainer.strategy._grow_gs, trainer.strategy._prune_gs
    trainer.strategy._grow_gs = lambda *a, **k: events.append(("grow", a[-1], sum(grow(*a, **k)))) or (0, 0)
    trainer.strategy._prune_gs = lambda *a, **k: events.append(("prune", a[-1], prune(*a, **k))) or 0
    trainer.train()
    grown = [(s, n) for kind, s, n in events if kind == "grow" and n > 0]
    pruned = [(s, n) for kind, s, n in events if kind == "prune" and n > 0]
    assert [s for kind, s, _ in events if kind == "grow"] == [60, 90, 120]  # refine steps only
    assert grown and pruned and grown[0][0] <= pruned[-1][0], events
    assert max(counts) > 1.3 * trainer.initial_count
    # every change of the count happened at a refinement step (callbacks see step + 1)
    c = np.array([trainer.initial_count] + counts)
    assert set((np.flatnonzero(np.diff(c)) % 30).tolist()) <= {0}


def test_strategy_mcmc_stays_at_cap(tiny_scene, tmp_path):
    counts = []
    cfg = _config(tmp_path, steps=90, strategy={"name": "mcmc", "mcmc": {
        "refine_start_iter": 10, "refine_every": 10, "cap_max": 850}})
    trainer, _ = _run(cfg, tiny_scene, counts)
    assert trainer.initial_count < 850
    assert max(counts) == 850 and counts[-1] == 850
    first = counts.index(850)
    assert all(c == 850 for c in counts[first:])
    assert all(b >= a for a, b in zip(counts, counts[1:]))


def test_initial_gaussians_given_directly_equal_a_ply_init(tiny_scene, tmp_path):
    """Trainer(initial=world-frame Gaussians) starts exactly where --init ply:PATH of the same Gaussians
    starts (the .ply is float32; the given ones may be float64) and trains to the same model."""
    from edgs.gaussians import Gaussians
    from edgs.io.ply import write_ply
    from edgs.train.initial import initial_gaussians

    cfg = _config(tmp_path / "a", steps=12, strategy={"name": "mcmc", "mcmc": {"refine_start_iter": 2,
                                                                                 "refine_every": 4}})
    normalized, _ = initial_gaussians(cfg, tiny_scene.normalized(), tiny_scene, progress=False)
    world = tiny_scene.normalization.invert_gaussians(normalized)
    write_ply(tmp_path / "init.ply", world)
    from_ply, _ = _run(merge(cfg, {"init": {"method": "ply", "ply_path": str(tmp_path / "init.ply")}}), tiny_scene)
    given = Trainer(merge(cfg, {"out": str(tmp_path / "b")}), scene=tiny_scene, progress=False, log=lambda *a: None,
                    initial=Gaussians(**{k: v.double() for k, v in world.as_dict().items()}))
    given.setup()
    assert given.initial_count == from_ply.initial_count == len(world)
    given.train()
    for name, p in from_ply.params.items():
        assert torch.equal(p, given.params[name]), name
    assert (tmp_path / "a" / "run" / "point_cloud.ply").read_bytes() == (tmp_path / "b" / "point_cloud.ply").read_bytes()


def test_non_finite_stops_with_last_good_checkpoint(tiny_scene, tmp_path):
    cfg = _config(tmp_path, steps=30, checkpoint_every=10)

    def poison(step, params):
        if step == 15:
            with torch.no_grad():
                params["means"][0, 0] = float("nan")

    trainer = Trainer(cfg, scene=tiny_scene, progress=False, log=lambda *a: None, callbacks=[poison])
    trainer.setup()
    with pytest.raises(TrainingDiverged, match="ckpt_0000010.pt"):
        trainer.train()
    ckpts = sorted((tmp_path / "run" / "checkpoints").glob("ckpt_*.pt"))
    assert [p.name for p in ckpts] == ["ckpt_0000010.pt"]


def test_interrupt_writes_checkpoint_and_resumes(tiny_scene, tmp_path):
    cfg = _config(tmp_path, steps=30)
    holder = {}

    def interrupt(step, params):
        if step == 12:
            holder["trainer"]._stop_requested = True

    trainer = Trainer(cfg, scene=tiny_scene, progress=False, log=lambda *a: None, callbacks=[interrupt])
    holder["trainer"] = trainer
    trainer.setup()
    with pytest.raises(KeyboardInterrupt):
        trainer.train()
    assert (tmp_path / "run" / "checkpoints" / "ckpt_0000012.pt").is_file()
    resumed, metrics = _run(cfg, tiny_scene, resume=True)
    assert metrics["steps"] == 30 and math.isfinite(metrics["test"]["psnr"])


def test_random_init_and_errors(tiny_scene, tmp_path):
    from edgs.train.initial import initial_gaussians

    cfg = _config(tmp_path, init={"method": "random", "num_random": 500})
    norm = tiny_scene.normalized()
    g, info = initial_gaussians(cfg, norm, tiny_scene, progress=False)
    lo, hi = np.array(info["box"][0]), np.array(info["box"][1])
    m = g.means.numpy()
    assert len(g) == 500 and (m >= lo - 1e-6).all() and (m <= hi + 1e-6).all()
    centres = np.stack([c.center for c in norm.cameras])
    assert np.allclose(lo, np.minimum(centres.min(0), norm.points.min(0)))
    no_points = norm.__class__(**{**norm.__dict__, "points": None})
    with pytest.raises(EdgsError, match="sparse points"):
        initial_gaussians(_config(tmp_path), no_points, tiny_scene, progress=False)
    with pytest.raises(EdgsError, match="unknown strategy"):
        Trainer(_config(tmp_path, strategy={"name": "bogus"}), scene=tiny_scene, progress=False).setup()


def test_train_and_eval_commands(tmp_path, capsys):
    from edgs.cli import main
    from edgs.scene.synthetic import write_scene

    scene_dir = write_scene(tmp_path / "scene", n_views=9, width=48, height=32, seed=1,
                            formats=("colmap", "blender"))
    (tmp_path / "cfg.yaml").write_text("optim:\n  scales_lr: 0.004\neval:\n  convergence_views: 1\n")
    out = tmp_path / "run"
    rc = main(["train", str(scene_dir / "colmap"), "--out", str(out), "--init", "sfm", "--steps", "25",
               "--eval-steps", "10,25", "--eval-every", "0", "--seed", "3", "--config", str(tmp_path / "cfg.yaml"), "--quiet"])
    assert rc == 0
    saved = (out / "config.yaml").read_text()
    assert "scales_lr: 0.004" in saved and "steps: 25" in saved and "seed: 3" in saved
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 25 and metrics["test"]["psnr"] > 5
    rows = list(csv.DictReader(open(out / "convergence.csv")))
    assert [int(r["step"]) for r in rows] == [0, 10, 25]
    capsys.readouterr()
    assert main(["eval", str(out)]) == 0
    again = json.loads((out / "metrics.json").read_text())
    # world-frame re-render of the exported .ply scores the same as the training-time evaluation
    assert abs(again["test"]["psnr"] - metrics["test"]["psnr"]) < 0.05
    assert again["seconds"] == metrics["seconds"]
    # one metrics.json layout: eval updates the trainer's keys, adds no second name for them
    assert again["num_test_views"] == metrics["num_test_views"] == len(again["per_view"]) > 0
    assert "num_views" not in again
    assert set(metrics) <= set(again) and {"reason", "test_reason"}.isdisjoint(again)
    assert again["test"]["lpips"] is None and "lpips_reason" in again
    # with (random) LPIPS weights supplied the metric becomes a number per view and on average
    from test_eval_lpips import _write_random_weights

    weights = tmp_path / "lpips"
    weights.mkdir()
    _write_random_weights(weights)
    assert main(["eval", str(out), "--lpips-weights", str(weights)]) == 0
    scored = json.loads((out / "metrics.json").read_text())
    assert scored["test"]["lpips"] > 0 and "lpips_reason" not in scored
    assert all(v["lpips"] > 0 for v in scored["per_view"])
    # --init sfm on a scene without sparse points: a clear message and exit code 2
    rc = main(["train", str(scene_dir / "blender"), "--out", str(tmp_path / "r2"), "--init", "sfm",
               "--steps", "5", "--quiet"])
    assert rc == 2 and "sparse points" in capsys.readouterr().err


def test_edgs_init_beats_random_init_at_equal_steps(tmp_path):
    """EDGS vs random init (same trainer, same 200 steps) on a 12-view 128x96 generated scene.

    Measured (docs/results.md): SSIM 0.246 (EDGS, 6 references x 3000 samples) vs 0.160 (5000 random
    points). PSNR is not compared: at this size and step count the blurry random init is ahead
    (12.5 vs 11.8 dB) while EDGS is still rising; in the 800-step demo EDGS leads on both.
    """
    pytest.importorskip("edgs.init.pipeline")
    from edgs.scene.synthetic import generate_scene

    scene, _ = generate_scene(n_views=12, width=128, height=96, seed=0, n_points=1000)
    results = {}
    for name, init in {"edgs": {"method": "edgs", "edgs": {"num_references": 6, "samples_per_reference": 3000}},
                       "random": {"method": "random", "num_random": 5000}}.items():
        cfg = _config(tmp_path / name, steps=200, init=init, eval={"save_renders": False})
        _, metrics = _run(cfg, scene)
        results[name] = metrics["test"]
    assert results["edgs"]["ssim"] > results["random"]["ssim"] + 0.04, results


def test_demo_command_small(tmp_path, capsys):
    """`edgs demo` wiring at a toy size (the real demo's timing is in docs/results.md)."""
    from edgs.cli import main

    rc = main(["demo", "--out", str(tmp_path / "demo"), "--views", "9", "--width", "48", "--height", "32",
               "--steps", "20", "--init", "sfm", "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "test PSNR" in out
    metrics = json.loads((tmp_path / "demo" / "run" / "metrics.json").read_text())
    assert metrics["steps"] == 20 and metrics["test"]["psnr"] > 5
