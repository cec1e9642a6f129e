"""The bench harness with the real trainer on a tiny generated scene (16 views 64x48, tens of
steps): result files agree with the trainer's own metrics.json / convergence.csv, the CLI
writes the report and resumes, harness-side noise reaches the trainer with the requested
sigma, sparse views thin the training split, motion is recorded."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pytest.importorskip("edgs.train.trainer")

from edgs.bench.runner import Job, ResultStore, run_suite  # noqa: E402
from edgs.bench.scenes import materialize, resolve_scene  # noqa: E402
from edgs.bench.suites import BUDGETS, SUITES, BenchConfig, Suite, select_configs  # noqa: E402
from edgs.bench.trainer_runner import TrainerRunner, uniform_subset  # noqa: E402

TINY_SCENE = (16, 64, 48, 0)


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    return materialize(resolve_scene("generated", generated=TINY_SCENE), tmp_path_factory.mktemp("bench_scenes"))


@pytest.fixture(scope="module")
def budget():
    return BUDGETS["tiny"].with_steps(30)


def test_cli_runs_reports_and_resumes(tmp_path, tiny_scene, capsys):
    from edgs.cli import main

    out, md = tmp_path / "bench", tmp_path / "docs" / "paper_results.md"
    argv = ["bench", "main", "--scenes", "generated", "--generated", ",".join(map(str, TINY_SCENE)),
            "--budget", "tiny", "--steps", "30", "--configs", "edgs,3dgs", "--out", str(out), "--report", str(md),
            "--no-progress"]
    assert main(argv) == 0
    assert "ran 2, kept 0" in capsys.readouterr().out
    text = md.read_text()
    # the report's numbers are the trainer's own (metrics.json of each run folder)
    for name in ("edgs", "3dgs"):
        record = json.loads((out / "main" / "generated" / f"{name}.json").read_text())
        metrics = json.loads((out / "runs" / "main" / "generated" / name / "train" / "metrics.json").read_text())
        assert record["metrics"]["psnr"] == pytest.approx(metrics["test"]["psnr"])
        assert record["num_gaussians"] == metrics["num_gaussians"]
        assert record["seconds"]["total"] == pytest.approx(metrics["seconds"]["total"])
        row = next(line for line in text.splitlines() if line.startswith("| ") and f"(`{name}`)" in line
                   and "generated" not in line)
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert float(cells[1]) == pytest.approx(metrics["test"]["psnr"], abs=0.005)
        assert float(cells[2]) == pytest.approx(metrics["test"]["ssim"], abs=0.0005)
        assert int(cells[6]) == metrics["num_gaussians"]
        with open(out / "runs" / "main" / "generated" / name / "train" / "convergence.csv") as f:
            rows = list(csv.DictReader(f))
        assert [p["step"] for p in record["curve"]] == [float(r["step"]) for r in rows]
        assert record["curve"][-1]["step"] == 30
    assert "Command: `edgs bench main --scenes generated" in text
    assert (md.parent / "figures" / "bench_main_psnr_vs_time.png").is_file()
    # rerun: nothing is retrained
    assert main(argv) == 0
    assert "ran 0, kept 2" in capsys.readouterr().out


def test_noise_reaches_the_trainer_with_the_requested_sigma(tmp_path, tiny_scene, budget, monkeypatch):
    """SfM init (deterministic) + position and colour noise applied by the harness: the
    initial Gaussians handed to the trainer differ from the clean init by N(0, sigma)."""
    import torch

    from edgs.gaussians import sh0_to_rgb
    from edgs.io.run_folder import load_world_scene
    from edgs.train import trainer as trainer_module
    from edgs.train.initial import initial_gaussians

    given = []
    real_trainer = trainer_module.Trainer

    def spy(*args, **kwargs):
        given.append(kwargs.get("initial"))
        return real_trainer(*args, **kwargs)

    monkeypatch.setattr(trainer_module, "Trainer", spy)

    sigma_pos, sigma_col = 0.02, 0.1
    config = BenchConfig("sfm_noise", "SfM + noise", init="sfm", strategy="none",
                         noise_means=sigma_pos, noise_colors=sigma_col)
    suite = Suite("custom", "custom", "-", (config,), baseline="")
    store = ResultStore(tmp_path / "bench")
    summary = run_suite(suite, [tiny_scene], budget.with_steps(5), store, TrainerRunner(), progress=False)
    assert summary.ran == 1, store.load("custom", "generated", "sfm_noise")
    job = Job("custom", tiny_scene, config, budget.with_steps(5),
              tmp_path / "bench" / "runs" / "custom" / "generated" / "sfm_noise")
    noisy = given[0]
    cfg = TrainerRunner().train_config(job)
    world = load_world_scene(cfg)
    clean, _ = initial_gaussians(cfg, world.normalized(), world, progress=False)
    clean_world = world.normalization.invert_gaussians(clean)
    assert len(noisy) == len(clean_world) >= 1000
    dx = (noisy.means.double() - clean_world.means.double()).flatten()
    world_sigma = sigma_pos / world.normalization.scale
    n = dx.numel()  # >= 3000 samples: sample std within ~1.3 % (1 sd)
    assert dx.std().item() == pytest.approx(world_sigma, rel=6 / np.sqrt(2 * n))
    dc = (sh0_to_rgb(noisy.sh0.double()) - sh0_to_rgb(clean_world.sh0.double())).flatten()
    assert dc.std().item() == pytest.approx(sigma_col, rel=6 / np.sqrt(2 * n) + 1e-3)
    assert torch.allclose(noisy.log_scales, clean_world.log_scales, atol=1e-5)
    record = store.load("custom", "generated", "sfm_noise")
    assert record["seconds"]["init"] > 0 and "post-processed by the harness" in record["notes"][0]
    assert record["num_init_gaussians"] == len(noisy) and not (job.run_dir / "init.ply").exists()


def test_sparse_views_thin_the_training_split(tmp_path, tiny_scene, budget):
    from edgs.scene import load_scene

    picked = uniform_subset(list(range(100, 114)), 12)
    assert len(set(picked)) == 12 and picked[0] == 100 and picked[-1] == 113
    assert set(np.diff(picked)) <= {1, 2}  # spread evenly: gaps differ by at most one
    scene = load_scene(tiny_scene.path)
    store = ResultStore(tmp_path / "bench")
    suite = select_configs(SUITES["sparse"], ["3dgs_12v", "3dgs_24v"])
    summary = run_suite(suite, [tiny_scene], budget.with_steps(5), store, TrainerRunner(), progress=False)
    assert summary.ran == 1 and summary.skipped == 1
    assert f"{len(scene.train_ids)} training views" in store.load("sparse", "generated", "3dgs_24v")["reason"]
    record = store.load("sparse", "generated", "3dgs_12v")
    expected = [scene.cameras[i].name for i in uniform_subset(scene.train_ids, 12)]
    assert record["train_view_names"] == expected
    assert not set(expected) & {scene.cameras[i].name for i in scene.test_ids}


def test_motion_is_recorded_for_edgs_and_3dgs(tmp_path, tiny_scene, budget):
    store = ResultStore(tmp_path / "bench")
    run_suite(SUITES["motion"], [tiny_scene], budget, store, TrainerRunner(), progress=False)
    for name in ("edgs", "3dgs"):
        record = store.load("motion", "generated", name)
        assert record["status"] == "ok", record.get("reason")
        m = record["motion"]
        assert 0 < m["alive"] <= m["tracked"] and m["snapshots"] == budget.steps + 1
        disp = np.array(m["values"]["displacement_position"])
        path = np.array(m["values"]["trajectory_position"])
        assert np.all(path >= disp - 1e-9)  # a path is never shorter than its chord
        assert path.max() > 0
