"""The bench harness machinery with an injected fake runner: resumability, report numbers
parsed back and compared with the result files, plots, time to target, noise injection,
the motion tracker. (The real trainer is exercised in test_bench_real.py.)"""
from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import torch

from edgs.bench import report as report_mod
from edgs.bench import tables
from edgs.bench.curves import time_to_target
from edgs.bench.initpost import add_noise, duplicate
from edgs.bench.motion import MotionTracker
from edgs.bench.runner import ResultStore, run_suite
from edgs.bench.scenes import SceneSpec
from edgs.bench.suites import BUDGETS, SUITES, select_configs
from edgs.gaussians import Gaussians, sh0_to_rgb


# -- time to target -----------------------------------------------------------------
def test_time_to_target_interpolates_first_crossing():
    curve = [(0.0, 20.0), (10.0, 30.0), (20.0, 28.0), (30.0, 35.0)]
    assert time_to_target(curve, 25.0) == pytest.approx(5.0)
    assert time_to_target(curve, 30.0) == pytest.approx(10.0)
    # 32 is first reached between t=20 (28) and t=30 (35): 20 + 4/7 * 10
    assert time_to_target(curve, 32.0) == pytest.approx(20.0 + 40.0 / 7.0)
    assert time_to_target(curve, 36.0) is None
    assert time_to_target(curve, 10.0) == 0.0  # already reached at the first evaluation
    lpips = [(1.0, 0.5), (3.0, 0.3)]
    assert time_to_target(lpips, 0.4, higher_is_better=False) == pytest.approx(2.0)
    assert time_to_target([], 1.0) is None


# -- init post-processing -----------------------------------------------------------
def _gaussians(n: int, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians.create(torch.rand(n, 3, generator=g) * 4 - 2, torch.rand(n, 3, generator=g),
                            torch.full((n,), 0.01), sh_degree=1)


def test_noise_has_requested_sigma():
    g = _gaussians(100_000)
    world_per_unit = 3.0
    out = add_noise(g, sigma_means=0.05, sigma_colors=0.2, world_per_unit=world_per_unit, seed=1)
    dx = (out.means - g.means).double().flatten()
    dc = (sh0_to_rgb(out.sh0) - sh0_to_rgb(g.sh0)).double().flatten()
    # 300k samples: the std of the sample std is ~ sigma / sqrt(2 * 3e5) ~ 0.13 %
    assert dx.std().item() == pytest.approx(0.05 * world_per_unit, rel=0.01)
    assert abs(dx.mean().item()) < 4 * 0.15 / math.sqrt(dx.numel())
    assert dc.std().item() == pytest.approx(0.2, rel=0.01)
    # Gaussian, not uniform: the excess kurtosis of a normal is 0 (uniform: -1.2)
    z = (dx - dx.mean()) / dx.std()
    assert abs((z ** 4).mean().item() - 3.0) < 0.05
    assert torch.equal(out.log_scales, g.log_scales) and torch.equal(out.shN, g.shN)
    only_pos = add_noise(g, sigma_means=0.1, seed=2)
    assert torch.equal(only_pos.sh0, g.sh0)


def test_duplicate_counts_and_noise():
    g = _gaussians(2000)
    out = duplicate(g, 10, sigma_means=1e-3, world_per_unit=2.0, seed=0)
    assert len(out) == 20_000
    base = g.means.repeat_interleave(10, dim=0)
    assert (out.means - base).std().item() == pytest.approx(2e-3, rel=0.03)
    assert torch.equal(out.sh0, g.sh0.repeat_interleave(10, dim=0))


# -- motion -------------------------------------------------------------------------
def test_motion_tracker_known_paths_through_prune_and_split():
    """Straight-line motion; at step 20 the strategy prunes 50 Gaussians (survivors keep their
    order) and splits 30 others (parent removed, two children appended near it)."""
    rng = np.random.default_rng(0)
    n = 500
    start = rng.uniform(-1, 1, (n, 3))
    colors = rng.uniform(0, 1, (n, 3))
    velocity = rng.normal(size=(n, 3)) * 1e-4
    tracker = MotionTracker(subset=n, every=1, lost_distance=0.02, align_tolerance=0.003, seed=0)
    tracker.start(start, colors)
    steps, split_at = 40, 20
    perm = rng.permutation(n)
    pruned, split = perm[:50], perm[50:80]
    survivors = np.setdiff1d(np.arange(n), np.concatenate([pruned, split]))  # sorted: order kept
    offsets = rng.normal(size=(2, 30, 3)) * 0.005  # children near their parent
    for t in range(1, steps + 1):
        pos = start + velocity * t
        if t < split_at:
            tracker.update(t, pos, colors)
            continue
        parent_pos = start[split] + velocity[split] * split_at
        children = [parent_pos + offsets[c] + velocity[split] * (t - split_at) for c in range(2)]
        tracker.update(t, np.concatenate([pos[survivors], *children]),
                       np.concatenate([colors[survivors], colors[split], colors[split]]))
    res = tracker.result()
    assert res["alive"] == n - 50  # pruned ones dropped, split ones followed to a child
    disp = np.array(res["values"]["displacement_position"])
    path = np.array(res["values"]["trajectory_position"])
    # survivors: straight lines, trajectory == displacement == |v| T
    expected = np.linalg.norm(velocity[survivors] * steps, axis=1)
    kept = np.isin(tracker.index[tracker.alive], np.arange(len(survivors)))
    np.testing.assert_allclose(np.sort(disp[kept]), np.sort(expected), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.sort(path[kept]), np.sort(expected), rtol=1e-9, atol=1e-12)
    # split ones: |v| per step before and after, plus the jump from the parent (step 19) to the
    # nearer child (step 20); displacement = from the start to where the child ends
    speed = np.linalg.norm(velocity[split], axis=1)
    jump = np.linalg.norm(velocity[split][None] + offsets, axis=2)  # (2 children, 30)
    child = jump.argmin(axis=0)
    expected_path = speed * (split_at - 1) + jump.min(axis=0) + speed * (steps - split_at)
    end = start[split] + velocity[split] * steps + offsets[child, np.arange(30)]
    expected_disp = np.linalg.norm(end - start[split], axis=1)
    assert (~kept).sum() == 30
    np.testing.assert_allclose(np.sort(path[~kept]), np.sort(expected_path), rtol=1e-9)
    np.testing.assert_allclose(np.sort(disp[~kept]), np.sort(expected_disp), rtol=1e-9)
    assert max(res["values"]["trajectory_color"]) == 0.0


def test_motion_tracker_zigzag_trajectory_longer_than_displacement():
    tracker = MotionTracker(subset=1, every=1)
    tracker.start(np.zeros((1, 3)), np.zeros((1, 3)))
    for t in range(1, 11):  # +-0.01 zig-zag in x: ends where it started after 10 steps
        tracker.update(t, np.array([[0.01 * (t % 2), 0, 0]]), np.zeros((1, 3)))
    res = tracker.result()
    assert res["values"]["displacement_position"][0] == pytest.approx(0.0)
    assert res["values"]["trajectory_position"][0] == pytest.approx(0.1)


# -- fake runner ------------------------------------------------------------------
class FakeRunner:
    """Deterministic outputs: PSNR(t) = top - 10 exp(-t / tau), per recipe; counts calls."""

    def __init__(self, has_roma: bool = False):
        self.calls: list[str] = []
        self.has_roma = has_roma

    def capabilities(self):
        return {"roma": (self.has_roma, "RoMa weights not found (fake)")}

    def __call__(self, job):
        self.calls.append(f"{job.suite}/{job.scene.name}/{job.config.name}")
        r = job.recipe()
        h = int(job.fingerprint()[:6], 16)
        top = 25.0 + (h % 500) / 100.0 + (2.0 if r["init"] == "edgs" else 0.0)
        tau = 5.0 + (h % 7)
        init_s = 3.0 if r["init"] == "edgs" else 0.1
        steps = job.budget.steps
        curve = []
        for step in range(0, steps + 1, job.budget.eval_every):
            t = init_s + 0.5 * step
            p = top - 10.0 * math.exp(-t / tau)
            curve.append({"step": step, "seconds": t, "loss": 0.1, "psnr": p, "ssim": p / 40.0,
                          "num_gaussians": 1000 + step})
        total = curve[-1]["seconds"]
        return {"metrics": {"psnr": top - 0.3, "ssim": top / 40.0 - 0.01, "lpips": 0.3 - top / 200.0},
                "num_gaussians": 1000 + steps + (h % 100), "steps": steps,
                "seconds": {"init": init_s, "train": total - init_s, "total": total}, "curve": curve}


def _specs():
    return [SceneSpec(name="alpha", path="/nonexistent/alpha"), SceneSpec(name="beta", path="/nonexistent/beta")]


def test_finished_configurations_are_not_recomputed(tmp_path):
    store = ResultStore(tmp_path / "bench")
    budget = BUDGETS["tiny"]
    runner = FakeRunner()
    main = SUITES["main"]
    s1 = run_suite(main, _specs(), budget, store, runner, progress=False)
    n_jobs = len(main.configs) * 2
    assert len(runner.calls) == n_jobs and s1.ran == n_jobs
    s2 = run_suite(main, _specs(), budget, store, runner, progress=False)
    assert len(runner.calls) == n_jobs and s2.kept == n_jobs
    # the 3DGS baseline of another suite has the same recipe: copied, not retrained
    comps = SUITES["components"]
    s3 = run_suite(comps, _specs(), budget, store, runner, progress=False)
    # ("full" is main's "edgs": same recipe once the default options are dropped)
    assert s3.reused == 4 and len(runner.calls) == n_jobs + (len(comps.configs) - 2) * 2
    copied = store.load("components", "alpha", "3dgs")
    original = store.load("main", "alpha", "3dgs")
    assert copied["metrics"] == original["metrics"] and copied["reused_from"] == "main/3dgs"
    # another budget is another result
    before = len(runner.calls)
    run_suite(select_configs(main, ["edgs"]), _specs()[:1], budget.with_steps(20), store, runner, progress=False)
    assert len(runner.calls) == before + 1


def test_failed_and_skipped_are_recorded_and_retried(tmp_path):
    store = ResultStore(tmp_path / "bench")
    budget = BUDGETS["tiny"]

    class Broken(FakeRunner):
        def __call__(self, job):
            if job.config.name == "dis":
                raise RuntimeError("matcher exploded")
            return super().__call__(job)

    runner = Broken()
    summary = run_suite(SUITES["matchers"], _specs()[:1], budget, store, runner, progress=False)
    assert summary.failed == 1 and summary.skipped == 1
    assert store.load("matchers", "alpha", "roma")["reason"] == "RoMa weights not found (fake)"
    assert "matcher exploded" in store.load("matchers", "alpha", "dis")["reason"]
    assert sorted(runner.calls) == ["matchers/alpha/3dgs", "matchers/alpha/default"]
    second = FakeRunner(has_roma=True)
    run_suite(SUITES["matchers"], _specs()[:1], budget, store, second, progress=False)
    assert store.load("matchers", "alpha", "dis")["status"] == "ok"
    assert store.load("matchers", "alpha", "roma")["status"] == "ok"
    assert sorted(second.calls) == ["matchers/alpha/dis", "matchers/alpha/roma"]  # only those retried


def _parse_tables(text: str) -> dict[str, list[list[str]]]:
    """{heading: rows} for the first markdown table under each ### heading."""
    tables, heading = {}, None
    for line in text.splitlines():
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
        elif line.startswith("| ") and heading is not None:
            cells = [c.strip() for c in line.strip("|").split("|")]
            tables.setdefault(heading, []).append(cells)
    return tables


def test_report_numbers_come_from_result_files(tmp_path):
    store = ResultStore(tmp_path / "bench")
    budget = BUDGETS["tiny"]
    for name in ("main", "noise"):
        run_suite(SUITES[name], _specs(), budget, store, FakeRunner(), progress=False, command="edgs bench test")
    md = tmp_path / "docs" / "paper_results.md"
    figures = tmp_path / "docs" / "figures"
    report_mod.write_report(md, [SUITES["main"], SUITES["noise"]], store, ["alpha", "beta"], figures, "edgs bench test")
    text = md.read_text()
    tables = _parse_tables(text)
    # per-scene tables: every cell equals the formatted value of the JSON
    for scene in ("alpha", "beta"):
        key = next(k for k in tables if k.startswith(f"main: {scene}"))
        rows = {re.search(r"`(.+?)`", r[0]).group(1): r for r in tables[key][1:] if "`" in r[0]}
        assert set(rows) == {c.name for c in SUITES["main"].configs}
        for name, row in rows.items():
            rec = json.loads((tmp_path / "bench" / "main" / scene / f"{name}.json").read_text())
            assert float(row[1]) == pytest.approx(rec["metrics"]["psnr"], abs=0.005 + 1e-9)
            assert float(row[2]) == pytest.approx(rec["metrics"]["ssim"], abs=0.0005 + 1e-9)
            assert float(row[3]) == pytest.approx(rec["metrics"]["lpips"], abs=0.0005 + 1e-9)
            assert float(row[4]) == pytest.approx(rec["seconds"]["total"], abs=0.05 + 1e-9)
            assert int(row[6]) == rec["num_gaussians"]
            assert float(row[7]) == pytest.approx(rec["curve"][0]["psnr"], abs=0.005 + 1e-9)
    # mean table (first "Mean over scenes" = main suite)
    mean_rows = tables["main: mean over scenes"]
    edgs_row = next(r for r in mean_rows if "`edgs`" in r[0])
    psnrs = [json.loads((tmp_path / "bench" / "main" / s / "edgs.json").read_text())["metrics"]["psnr"]
             for s in ("alpha", "beta")]
    assert float(edgs_row[2]) == pytest.approx(sum(psnrs) / 2, abs=0.005 + 1e-9)
    # time to target: recomputed independently from the stored curves
    rec = json.loads((tmp_path / "bench" / "main" / "alpha" / "edgs.json").read_text())
    base = json.loads((tmp_path / "bench" / "main" / "alpha" / "3dgs.json").read_text())
    target = base["curve"][-1]["psnr"]
    t = None
    pts = [(p["seconds"], p["psnr"]) for p in rec["curve"]]
    for (t0, v0), (t1, v1) in zip(pts, pts[1:]):
        if v0 < target <= v1:
            t = t0 + (target - v0) / (v1 - v0) * (t1 - t0)
            break
    if pts[0][1] >= target:
        t = pts[0][0]
    fact = next(line for line in text.splitlines() if line.startswith("- main/alpha: EDGS (no densification) "))
    if t is None:
        assert "did not reach" in fact
    else:
        seconds = float(re.search(r"after ([0-9.]+) s", fact).group(1))
        percent = float(re.search(r"s, ([0-9]+)% of", fact).group(1))
        assert seconds == pytest.approx(t, abs=0.05 + 1e-9)
        assert percent == pytest.approx(100 * t / base["seconds"]["total"], abs=0.5)
    # plots exist and are real PNGs with content, and are linked from the report
    import matplotlib.image as mpimg

    for name in ("bench_main_psnr_vs_time.png", "bench_noise_sweep.png"):
        png = figures / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(png)
        assert img.shape[0] > 100 and img.shape[1] > 100 and img[..., :3].std() > 0.01
        assert f"](figures/{name})" in text
    assert "Reading" in text and report_mod.READING_BEGIN in text


def test_reading_section_survives_regeneration(tmp_path):
    store = ResultStore(tmp_path / "bench")
    run_suite(select_configs(SUITES["main"], ["edgs", "3dgs"]), _specs()[:1], BUDGETS["tiny"], store, FakeRunner(),
              progress=False)
    md = tmp_path / "r.md"
    report_mod.write_report(md, [SUITES["main"]], store, ["alpha"], tmp_path / "fig", "cmd")
    text = md.read_text().replace(report_mod.READING_PLACEHOLDER, "EDGS wins here because X.")
    md.write_text(text)
    report_mod.write_report(md, [SUITES["main"]], store, ["alpha"], tmp_path / "fig", "cmd")
    assert "EDGS wins here because X." in md.read_text()


def test_lpips_missing_is_reported_with_reason(tmp_path):
    class NoLpips(FakeRunner):
        def __call__(self, job):
            out = super().__call__(job)
            out["metrics"]["lpips"] = None
            out["metrics"]["lpips_reason"] = "no LPIPS weights offline"
            return out

    store = ResultStore(tmp_path / "bench")
    run_suite(select_configs(SUITES["main"], ["edgs", "3dgs"]), _specs()[:1], BUDGETS["tiny"], store, NoLpips(),
              progress=False)
    md = tmp_path / "r.md"
    report_mod.write_report(md, [SUITES["main"]], store, ["alpha"], tmp_path / "fig", "cmd")
    text = md.read_text()
    assert "| n/a |" in text and "no LPIPS weights offline" in text


def test_cli_plan_and_list(capsys, tmp_path):
    from edgs.cli import main

    assert main(["bench", "quick", "--scenes", "generated", "--list", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "main/generated/edgs" in out and "main/generated/3dgs" in out
    assert "main/generated/mcmc" not in out  # quick preset: EDGS and 3DGS only
    assert "motion/generated" not in out  # quick preset: motion on lego only
    assert main(["bench", "nosuchsuite", "--list"]) == 2


def test_equal_recipes_share_one_fingerprint():
    from pathlib import Path

    from edgs.bench.runner import Job

    spec, budget = _specs()[0], BUDGETS["tiny"]

    def fp(suite, name):
        config = next(c for c in SUITES[suite].configs if c.name == name)
        return Job(suite, spec, config, budget, Path("/x")).fingerprint()

    # the default init has DC colours only: the components' "w/o SH init" is the main run, "EDGS (full)" is not
    same = {fp("main", "edgs"), fp("components", "no_sh"), fp("noise", "pos_0"), fp("noise", "col_0"),
            fp("matchers", "default"), fp("sweeps", "refs_x1"), fp("sweeps", "nn_2"), fp("sweeps", "matches_x1")}
    assert len(same) == 1
    assert fp("main", "3dgs") == fp("inits", "3dgs") == fp("noise", "3dgs")
    assert len({fp("main", "edgs"), fp("components", "full"), fp("noise", "pos_0.01"), fp("motion", "edgs"),
                fp("main", "edgs_adc")}) == 5


def test_the_options_a_recipe_drops_are_the_init_defaults():
    # an option left out of a recipe (edgs.bench.runner.EDGS_OPTION_DEFAULTS) must run as InitConfig's default,
    # or two different inits would share one result
    from edgs.bench.runner import EDGS_OPTION_DEFAULTS
    from edgs.bench.trainer_runner import init_config_overrides
    from edgs.init.config import InitConfig

    for option, value in EDGS_OPTION_DEFAULTS.items():
        assert InitConfig(**init_config_overrides({option: value})) == InitConfig(), option
    flipped = {"confidence_filter": False, "reprojection_filter": False, "sh_init": not InitConfig().fit_sh,
               "sampling": "confidence"}
    for option, value in flipped.items():
        assert InitConfig(**init_config_overrides({option: value})) != InitConfig(), option


def test_sweep_points_use_the_resolved_counts(tmp_path):
    store = ResultStore(tmp_path / "bench")
    budget = BUDGETS["tiny"]
    run_suite(SUITES["sweeps"], _specs()[:1], budget, store, FakeRunner(), progress=False)
    assert store.load("sweeps", "alpha", "refs_x2")["x"] == 2 * budget.num_refs
    assert store.load("sweeps", "alpha", "matches_x0.5")["x"] == round(0.5 * budget.matches_per_ref)
    assert store.load("sweeps", "alpha", "nn_3")["x"] == 3
    assert store.load("sweeps", "alpha", "nn_3")["recipe"]["edgs"]["neighbours"] == 3
    # the sweep's x=1 points are one run (the default recipe), copied, not retrained
    assert store.load("sweeps", "alpha", "nn_2")["reused_from"] == "sweeps/refs_x1"


def test_stale_results_are_flagged_and_recomputed_on_request(tmp_path):
    store = ResultStore(tmp_path / "bench")
    suite = select_configs(SUITES["main"], ["edgs", "3dgs"])
    runner = FakeRunner()
    run_suite(suite, _specs()[:1], BUDGETS["tiny"], store, runner, progress=False)
    record = store.load("main", "alpha", "edgs")
    record["code_version"] = "0ld0ld0ld0ld"
    store.save(record)
    md = tmp_path / "r.md"
    report_mod.write_report(md, [suite], store, ["alpha"], tmp_path / "fig", "cmd")
    assert "**Warning:** these results come from 2 code version(s)" in md.read_text()
    run_suite(suite, _specs()[:1], BUDGETS["tiny"], store, runner, progress=False)
    assert len(runner.calls) == 2  # kept: a finished configuration is not recomputed by default
    run_suite(suite, _specs()[:1], BUDGETS["tiny"], store, runner, progress=False, stale=True)
    assert runner.calls[2:] == ["main/alpha/edgs"]
    report_mod.write_report(md, [suite], store, ["alpha"], tmp_path / "fig", "cmd")
    assert "**Warning:**" not in md.read_text()


def test_sparse_groups_share_one_panel_and_are_compared(tmp_path):
    store = ResultStore(tmp_path / "bench")
    run_suite(SUITES["sparse"], _specs()[:1], BUDGETS["tiny"], store, FakeRunner(), progress=False)
    records = store.records("sparse", ["alpha"])
    lines = tables.sweep_lines(records, tables.sweep_panels(SUITES["sparse"]))
    # EDGS and 3DGS over the number of training views: one panel, two lines of two points
    assert list(lines) == ["training views"]
    assert sorted(lines["training views"]) == [("alpha", "3DGS"), ("alpha", "EDGS")]
    assert [x for x, _ in lines["training views"][("alpha", "EDGS")]] == [12, 24]
    # without the mapping each group is its own panel
    assert sorted(tables.sweep_lines(records)) == ["3DGS", "EDGS"]
    md = tmp_path / "r.md"
    report_mod.write_report(md, [SUITES["sparse"]], store, ["alpha"], tmp_path / "fig", "cmd")
    text = md.read_text()
    for views in (12, 24):
        edgs = store.load("sparse", "alpha", f"edgs_{views}v")["metrics"]["psnr"]
        base = store.load("sparse", "alpha", f"3dgs_{views}v")["metrics"]["psnr"]
        fact = next(line for line in text.splitlines() if line.startswith(f"- sparse/alpha, {views} training views:"))
        assert float(re.search(r"EDGS minus 3DGS ([+-][0-9.]+) dB", fact).group(1)) == pytest.approx(edgs - base, abs=0.005)


def test_estimate_counts_runs_left_and_not_the_skipped_ones(tmp_path):
    from edgs.bench.runner import Job, estimate_seconds

    store = ResultStore(tmp_path / "bench")
    budget = BUDGETS["tiny"]
    suite = SUITES["matchers"]
    run_suite(select_configs(suite, ["default", "3dgs"]), _specs()[:1], budget, store, FakeRunner(), progress=False)
    jobs = [Job(suite.name, _specs()[0], c, budget, tmp_path / c.name) for c in suite.configs]
    finished = [r for r in store.records("matchers", ["alpha"]) if r.get("status") == "ok"]
    per_run = [r["seconds"]["init"] + r["seconds"]["train"] / r["steps"] * budget.steps for r in finished]
    # dis and roma are left; with the fake runner's timings one run costs the median of the two finished
    median = sum(per_run) / 2
    available = estimate_seconds(jobs, store, {"roma": (True, "")})
    missing = estimate_seconds(jobs, store, {"roma": (False, "no weights")})
    assert available[1] == missing[1] == 0
    assert available[0] == pytest.approx(2 * median, rel=0.02)
    assert missing[0] == pytest.approx(median, rel=0.02)


def test_materialize_writes_a_generated_scene_once_and_atomically(tmp_path):
    from edgs.bench.scenes import materialize, resolve_scene

    spec = resolve_scene("generated", generated=(4, 24, 18, 0))
    cache = tmp_path / "scenes"
    leftover = cache / "generated_4v_24x18_s0"
    leftover.mkdir(parents=True)
    (leftover / "half_written.txt").write_text("an interrupted earlier write (no .complete)")
    done = materialize(spec, cache)
    assert done.path == str(leftover / "colmap") and (leftover / ".complete").is_file()
    assert not (leftover / "half_written.txt").exists()
    assert sorted(p.name for p in cache.iterdir()) == ["generated_4v_24x18_s0"]  # no staging folder left
    stamp = (leftover / ".complete").stat().st_mtime_ns
    assert materialize(spec, cache) == done and (leftover / ".complete").stat().st_mtime_ns == stamp  # kept
