"""`edgs run` on a posed scene: every stage runs and leaves its outputs; the video path
renders the run's own cameras."""
from __future__ import annotations

import json

import numpy as np
import pytest


def test_run_on_a_posed_scene_trains_and_renders(tmp_path, capsys):
    import imageio.v2 as imageio

    from edgs.cli import main
    from edgs.scene.synthetic import write_scene

    pytest.importorskip("edgs.train.trainer")
    write_scene(tmp_path / "gen", n_views=10, width=64, height=48, seed=0, formats=("colmap",))
    run = tmp_path / "run"
    code = main(["run", str(tmp_path / "gen" / "colmap"), "--out", str(run), "--init", "sfm", "--steps", "15",
                 "--eval-steps", "15", "--video-frames", "5", "--fps", "5", "--quiet", "--device", "cpu"])
    out = capsys.readouterr().out
    assert code == 0
    assert "no SfM needed" in out and "summary" in out and "PSNR" in out
    assert not (run / "scene").exists()  # posed input: no SfM
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["steps"] == 15 and metrics["init"] == "sfm"
    from edgs.io.ply import read_ply

    assert len(read_ply(run / "point_cloud.ply")) == metrics["num_gaussians"]
    reader = imageio.get_reader(str(run / "video.mp4"), format="FFMPEG")
    frames = [np.asarray(f) for f in reader]
    reader.close()
    assert len(frames) == 5 and frames[0].shape == (48, 64, 3)
    assert frames[0].std() > 1  # something was rendered (not a blank frame)
    # the plan for a CPU: printed, recorded, and the trainer ran under what was left of the 10 minutes
    assert "run plan:" in out and "budget_seconds: 600.0 (CPU" in out and "held out" in out
    summary = json.loads((run / "run_summary.json").read_text())
    assert summary["plan"]["budget_seconds"] == 600 and summary["plan"]["video_frames"] == 5
    assert metrics["time_budget"]["limited_by"] == "steps" and metrics["time_budget"]["budget_seconds"] < 600
    assert set(summary["seconds"]) >= {"init", "training", "evaluation", "video", "total"}


def test_has_poses_tells_scenes_from_photo_folders(tmp_path):
    from edgs.app.run import has_poses
    from edgs.scene.synthetic import write_scene

    write_scene(tmp_path / "gen", n_views=3, width=16, height=12, seed=0, formats=("colmap", "blender"))
    assert has_poses(tmp_path / "gen" / "colmap") and has_poses(tmp_path / "gen" / "blender")
    assert not has_poses(tmp_path / "gen" / "colmap" / "images")  # photos only
    assert not has_poses(tmp_path / "missing")


def test_run_on_photos_goes_through_sfm(tmp_path, capsys):
    """A folder of photos without poses: SfM into RUN/scene, then training on that scene."""
    from edgs.cli import main
    from test_app_sfm import _video_cameras, textured_world, write_views

    pytest.importorskip("edgs.train.trainer")
    world = textured_world()
    cameras = _video_cameras(12)
    import dataclasses

    photos = [dataclasses.replace(c, name=f"{c.name}.png") for c in cameras]
    write_views(tmp_path / "photos", world, photos)
    run = tmp_path / "run"
    code = main(["run", str(tmp_path / "photos"), "--out", str(run), "--init", "sfm", "--steps", "5",
                 "--eval-steps", "5", "--video-frames", "2", "--quiet", "--device", "cpu", "--threads", "2"])
    captured = capsys.readouterr()
    out = captured.out
    assert code == 0, captured.err
    assert "structure from motion" in out and "registered" in out
    report = json.loads((run / "scene" / "sfm_report.json").read_text())
    assert report["num_registered"] >= 11
    config_text = (run / "config.yaml").read_text()
    assert str(run / "scene") in config_text  # the trainer used the SfM scene
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["steps"] == 5 and metrics["initial_gaussians"] == report["num_points3d"]
    assert (run / "video.mp4").is_file()


def test_the_cpu_plan_sets_resolution_init_size_and_budget_unless_given(tmp_path):
    from edgs.app.plan import plan_run
    from edgs.app.run import RunClock, _train_config
    from edgs.scene.synthetic import write_scene
    from edgs.train.config import TrainConfig

    write_scene(tmp_path / "gen", n_views=10, width=64, height=48, seed=0, formats=("colmap",))
    scene_dir = tmp_path / "gen" / "colmap"
    plan = plan_run("cpu")
    plan.long_side = 32  # as if the images were 16x the CPU's 512 px
    config = _train_config(TrainConfig(), scene_dir, "colmap", tmp_path / "run", plan, RunClock(600, 3), "orbit")
    assert config.data_factor == 2 and plan.reasons["data_factor"].startswith("2 (training at 32x24)")
    train_views = 8  # 10 views, every 8th held out
    assert config.init.edgs["num_references"] == train_views
    assert config.init.edgs["samples_per_reference"] == 100  # 0.4 x 32 x 24 / 8 = 38.4 -> a hundred
    assert 540 <= float(config.time_budget.rstrip("s")) <= 600  # what is left of the 600 s (imports count)
    assert config.time_budget_renders == plan.video_frames  # the trainer keeps time for the video
    given = _train_config(TrainConfig(data_factor=1), scene_dir, "colmap", tmp_path / "run",
                          plan_run("cpu", {"budget_seconds": 0}), RunClock(None, 3), None)
    assert given.data_factor == 1 and given.time_budget == ""
