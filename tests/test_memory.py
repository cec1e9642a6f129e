"""edgs.memory: the peak estimates against peaks measured in fresh interpreters (bench/bench_memory.py's
children, the kernel's VmHWM), and the guard that stops init and training before they start."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from edgs import memory
from edgs.errors import EdgsError

BENCH = Path(__file__).resolve().parents[1] / "bench" / "bench_memory.py"
# On small sizes the estimate may be above the measured peak by up to this factor (it is built to be
# conservative: the guard must never let a run through that then gets killed), never below 0.85 x.
LOW, HIGH = 0.85, 1.6


def measure(*argv: str) -> dict:
    out = subprocess.run([sys.executable, str(BENCH), "--child", *argv], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_training_estimate_tracks_the_measured_peak():
    rows = [measure("train", "--size", str(n), "--width", str(w), "--height", str(h), "--sh-degree", str(sh),
                    "--steps", "2", "--cached-images", str(k))
            for n, w, h, sh, k in [(100_000, 320, 240, 3, 0), (500_000, 320, 240, 3, 0), (500_000, 320, 240, 0, 0),
                                   (100_000, 640, 480, 3, 40)]]
    estimates = [memory.estimate_training(r["size"], r["width"], r["height"], r["sh_degree"], r["cached_images"]).total
                 for r in rows]
    for row, est in zip(rows, estimates):
        assert LOW <= est / row["peak_bytes"] <= HIGH, (row, est / row["peak_bytes"])
    # the per-Gaussian term alone (SH degree 3): the measured growth from 100k to 500k Gaussians
    grown, predicted = rows[1]["peak_bytes"] - rows[0]["peak_bytes"], estimates[1] - estimates[0]
    assert 0.8 <= predicted / grown <= 1.4, (predicted, grown)
    # 40 cached 640x480 images (141 MiB) are seen in the peak: it is above the 320x240 run with as many Gaussians
    assert rows[3]["peak_bytes"] - rows[0]["peak_bytes"] > 0.8 * 40 * 640 * 480 * 12


@pytest.mark.slow
def test_init_estimate_tracks_the_measured_peak(tmp_path):
    from edgs.init.config import InitConfig
    from edgs.scene.synthetic import write_scene

    write_scene(tmp_path / "scene", n_views=18, width=256, height=192, seed=0, formats=("colmap",), supersample=1)
    rows = [measure("init", "--scene-dir", str(tmp_path / "scene" / "colmap"), "--refs", str(refs),
                    "--samples", str(samples)) for refs, samples in [(4, 5000), (15, 20_000)]]
    configs = [InitConfig(num_references=r["refs"], samples_per_reference=r["samples"]) for r in rows]
    estimates = [memory.init_config_estimate(c, r["width"], r["height"], r["train_images"]).total
                 for c, r in zip(configs, rows)]
    for row, est in zip(rows, estimates):
        assert row["size"] >= 0.9 * row["refs"] * row["samples"]  # the budget was met: the samples are there
        assert row["size"] <= row["refs"] * row["samples"] * (1 + row["fill_holes"])  # holes as the estimate counts
        assert LOW <= est / row["peak_bytes"] <= HIGH, (row, est / row["peak_bytes"])
    grown, predicted = rows[1]["peak_bytes"] - rows[0]["peak_bytes"], estimates[1] - estimates[0]
    assert 0.7 <= predicted / grown <= 1.5, (predicted, grown)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    from edgs.scene.synthetic import write_scene

    root = tmp_path_factory.mktemp("memscene")
    write_scene(root, n_views=9, width=64, height=48, seed=0, formats=("colmap",))
    return root / "colmap"


def test_the_guard_stops_train_and_init_before_they_start(small_scene, tmp_path, monkeypatch, capsys):
    from edgs.cli import main

    monkeypatch.setenv("EDGS_MEMORY_LIMIT", "200M")
    assert main(["train", str(small_scene), "--out", str(tmp_path / "run"), "--steps", "2", "--quiet"]) == 2
    err = capsys.readouterr().err
    for words in ("edgs train: error: not enough memory", "needs about", "training step", "Gaussians",
                  "0.20 GiB is available (EDGS_MEMORY_LIMIT)", "--data-factor", "--init-refs", "--init-samples"):
        assert words in err, (words, err)
    assert not (tmp_path / "run" / "point_cloud.ply").exists()
    assert main(["init", str(small_scene), "--out", str(tmp_path / "init"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "edgs init: error: not enough memory" in err and "EDGS init" in err and "--refs" in err and "--samples" in err and "--data-factor" in err
    assert not (tmp_path / "init").exists()
    # the same run fits once the budget is lowered far enough ... or when the check is switched off
    monkeypatch.setenv("EDGS_MEMORY_LIMIT", "600M")
    assert main(["init", str(small_scene), "--out", str(tmp_path / "init"), "--refs", "2", "--samples", "200",
                 "--quiet"]) == 0
    monkeypatch.setenv("EDGS_MEMORY_LIMIT", "1M")
    monkeypatch.setenv("EDGS_MEMORY_CHECK", "0")
    assert main(["init", str(small_scene), "--out", str(tmp_path / "init2"), "--refs", "2", "--samples", "200",
                 "--quiet"]) == 0


def test_the_trainer_checks_before_caching_any_image(small_scene, tmp_path, monkeypatch):
    from edgs.scene import load_scene
    from edgs.train.config import TrainConfig
    from edgs.train.trainer import Trainer

    monkeypatch.setenv("EDGS_MEMORY_LIMIT", "100M")
    scene = load_scene(small_scene)
    trainer = Trainer(TrainConfig(scene=str(small_scene), out=str(tmp_path / "run")), scene=scene, progress=False)
    with pytest.raises(EdgsError, match="needs about"):
        trainer.setup()
    assert scene._cache == {}


def test_the_counts_the_guard_uses(small_scene):
    from edgs.init.config import InitConfig
    from edgs.scene import load_scene
    from edgs.train.config import TrainConfig, merge

    scene = load_scene(small_scene)
    base = TrainConfig(scene=str(small_scene))
    n_train = len(scene.train_ids)
    fill = InitConfig().fill_holes  # hole samples: up to this fraction of the matched ones
    assert memory.training_gaussians(base, scene)[0] == int(min(180, n_train) * 20_000 * (1 + fill))
    edgs = merge(base, {"init": {"edgs": {"num_references": 3, "samples_per_reference": 100, "fill_holes": 0.5}}})
    assert memory.training_gaussians(edgs, scene)[0] == 450
    assert memory.training_gaussians(merge(base, {"init": {"method": "sfm"}}), scene)[0] == len(scene.points)
    assert memory.training_gaussians(merge(base, {"init": {"method": "random", "num_random": 777}}), scene)[0] == 777
    mcmc = merge(base, {"init": {"method": "sfm"}, "strategy": {"name": "mcmc", "mcmc": {"cap_max": 5000}}})
    assert memory.training_gaussians(mcmc, scene) == (5000, "strategy.mcmc.cap_max in --config")
    # the estimate grows by exactly the per-Gaussian bytes, and images by 12 bytes a pixel
    one = memory.estimate_training(1000, 64, 48, 3, 0).total
    assert memory.estimate_training(2000, 64, 48, 3, 0).total - one == 1000 * (16 * 59 + memory.TRAIN_EXTRA_PER_GAUSSIAN)
    assert memory.estimate_training(1000, 64, 48, 3, 5).total - one == 5 * 64 * 48 * 12


def test_available_memory_sources(monkeypatch):
    monkeypatch.delenv("EDGS_MEMORY_LIMIT", raising=False)
    available, source = memory.available_memory()
    meminfo = {line.split(":")[0]: int(line.split()[1]) * 1024 for line in Path("/proc/meminfo").read_text().splitlines()}
    assert 0 < available <= 1.1 * meminfo["MemTotal"], (available, source)
    if source.startswith("MemAvailable"):
        assert abs(available - meminfo["MemAvailable"]) < 0.2 * meminfo["MemTotal"]
    monkeypatch.setenv("EDGS_MEMORY_LIMIT", "1.5G")
    assert memory.available_memory() == (int(1.5 * 1024 ** 3), "EDGS_MEMORY_LIMIT")
    assert [memory.parse_size(t) for t in ("512M", "2GiB", "3gb", "1000", "4 K")] == [
        512 * 1024 ** 2, 2 * 1024 ** 3, 3 * 1024 ** 3, 1000, 4096]
    with pytest.raises(EdgsError, match="EDGS_MEMORY_LIMIT"):
        memory.parse_size("lots")
