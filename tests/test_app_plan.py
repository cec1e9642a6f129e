"""`edgs run` plans for the machine: a CPU gets a budget and settings that fit it, CUDA the paper's,
and anything the user gave wins."""
from __future__ import annotations

from edgs.app.plan import data_factor_for, init_size_for, plan_run


def test_a_cpu_run_gets_a_budget_and_a_reduced_resolution():
    plan = plan_run("cpu")
    assert plan.budget_seconds == 600 and plan.long_side == 512 and plan.video_matcher == "sequential"
    assert plan.sift_max_image_size == 1024 and plan.num_frames == 40
    assert all("CPU" in line or "device" in line for line in plan.lines()[:7])


def test_cuda_keeps_the_papers_settings():
    plan = plan_run("cuda")
    assert plan.budget_seconds is None and plan.long_side is None and plan.num_frames == 60
    assert init_size_for(plan, 1920, 1080, 50) == (None, None)  # the library's defaults: 180 x 20k


def test_what_the_user_gave_wins_and_is_marked():
    plan = plan_run("cpu", {"budget_seconds": 0, "long_side": 800, "num_frames": None, "num_references": 8})
    assert plan.budget_seconds is None and plan.long_side == 800 and plan.num_frames == 40
    assert plan.reasons["long_side"] == "given" and plan.reasons["num_frames"].startswith("CPU")
    refs, samples = init_size_for(plan, 480, 270, 40)
    assert refs == 8 and samples == 6500  # 0.4 x 480 x 270 / 8, rounded up to hundreds


def test_data_factor_brings_the_long_side_near_the_target():
    assert data_factor_for(1920, 1080, 512) == 4  # 480 px
    assert data_factor_for(1080, 1920, 512) == 4
    assert data_factor_for(640, 480, 512) == 1
    assert data_factor_for(4032, 3024, 512) == 8  # 504 px
    assert data_factor_for(4032, 3024, None) == 1


def test_the_cpu_init_follows_the_image_size():
    plan = plan_run("cpu")
    refs, samples = init_size_for(plan, 480, 270, 35)
    assert refs == 8 and abs(refs * samples - 0.4 * 480 * 270) < 8 * 100
    small = plan_run("cpu")
    assert init_size_for(small, 480, 270, 6)[0] == 6


def test_a_longer_budget_affords_more_frames_and_references():
    long = plan_run("cpu", {"budget_seconds": 1800})
    assert long.num_frames == 120
    assert init_size_for(long, 480, 270, 100)[0] == 24
    short = plan_run("cpu", {"budget_seconds": 120})
    assert short.num_frames == 20 and init_size_for(short, 480, 270, 100)[0] == 4
    given = plan_run("cpu", {"budget_seconds": 1800, "num_frames": 30})
    assert given.num_frames == 30
