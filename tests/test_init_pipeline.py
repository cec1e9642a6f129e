"""Whole EDGS initialisation on a generated scene with analytic ground truth."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from edgs.gaussians import rgb_to_sh0, sh0_to_rgb
from edgs.init.config import InitConfig
from edgs.init.matchers.pixelmap_dis import PixelmapDISMatcher
from edgs.init.pipeline import initialize
from edgs.init.pixels import sample_image
from edgs.init.reference import process_reference
from edgs.init.sh_fit import eval_sh, fit_sh
from edgs.init.triangulation import reprojection_error
from edgs.timing import StageTimer


@pytest.fixture(scope="module")
def generated():
    from edgs.scene.synthetic import generate_scene

    scene, world = generate_scene(n_views=24, width=256, height=192, seed=0)
    return scene, world


@pytest.fixture(scope="module")
def init_result(generated):
    scene, _ = generated
    # the references' points, holes and colours only: the other views' hole samples and the colours from all
    # views have tests of their own (test_init_view_fill.py, test_init_appearance.py and below)
    return initialize(scene, InitConfig(num_references=3, samples_per_reference=3000, fill_views=0, colour_views=0,
                                        fit_sh=True), progress=False)


def _diag(world):
    lo, hi = world.bounds
    return float(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))


def test_points_lie_on_the_true_surface(generated, init_result):
    scene, world = generated
    g = init_result.gaussians
    stats = init_result.info["per_reference"].values()
    # matched samples (less the free-space test's floaters), plus the hole fill (default on)
    assert sum(s["sampled"] + s["floaters"] for s in stats) == 3 * 3000
    m = init_result.info["matching"]
    assert len(g) == 3 * 3000 - m["floaters"] + m["filled"] and m["view_filled"] == 0
    X = g.means.double().numpy()
    d = np.abs(world.distance(X))
    assert (d < 0.005 * _diag(world)).mean() >= 0.90  # 0.5 % of the world's extent
    # objects (near the cameras' target) are held to 0.5 % of the camera extent (3DGS's scene extent)
    lo, hi = world.object_bounds
    on_objects = np.all((X > np.asarray(lo) - 0.05) & (X < np.asarray(hi) + 0.05), axis=1)
    assert on_objects.mean() > 0.3
    assert (d[on_objects] < 0.005 * scene.extent).mean() >= 0.90
    info = init_result.info
    assert info["num_gaussians"] == len(g) and info["pairs_matched"] <= 6
    assert set(init_result.seconds) >= {"matching", "triangulation", "sampling", "colour_sh", "total"}
    stages = sum(v for k, v in init_result.seconds.items() if k != "total")
    assert 0 < stages <= init_result.seconds["total"] + 1e-6


def test_colours_match_unseen_test_views(generated, init_result):
    scene, world = generated
    _check_colours_against_test_views(scene, world, init_result.gaussians, dc_median=0.03, sh_median=0.03, sh_p75=0.08)


def test_colours_from_the_views_stay_close_and_the_alpha_boost_fills_the_step_0_render(generated, init_result):
    from edgs.init.appearance import balance_appearance
    from edgs.init.report import render_quality
    from edgs.train.rendering import gaussians_to_params

    scene, world = generated
    views = list(scene.train_ids)
    balanced, stats = balance_appearance(init_result.gaussians, scene, views, InitConfig(colour_refine_passes=0))
    assert stats["recoloured"] > 0.8 * len(balanced) and stats["boosted"] > 0.5 * len(balanced)
    assert 0 < stats["colour_floaters"] < 0.02 * len(init_result.gaussians)  # measured 85 of 9.6k
    # a Lambertian scene with exact points: the reference pixel was right; the views' mean is a little off
    # (docs: 0.004 -> 0.017), and the SH bands keep the reference's view dependence about the new DC
    _check_colours_against_test_views(scene, world, balanced, dc_median=0.025, sh_median=0.03, sh_p75=0.08)
    refined, _ = balance_appearance(init_result.gaussians, scene, views, InitConfig())  # + one refinement pass
    before, after, final = (render_quality(gaussians_to_params(g, "cpu"), scene, list(scene.test_ids), np.zeros(3))
                            for g in (init_result.gaussians, balanced, refined))
    assert after["mean_alpha"] > before["mean_alpha"] + 0.1  # measured 0.391 -> 0.581
    assert after["psnr"] > before["psnr"] + 0.6  # measured 10.11 -> 11.22 dB (the colours alone: 10.06)
    # the refinement fits the blend to the training views: the held-out views render closer too
    assert final["psnr"] > after["psnr"] + 0.05  # measured 11.22 -> 11.34 dB


def _check_colours_against_test_views(scene, world, g, dc_median, sh_median, sh_p75):
    X = g.means.double().numpy()
    accurate = np.abs(world.distance(X)) < 0.002 * scene.extent
    dc_err, sh_err = [], []
    coefs = torch.cat([g.sh0, g.shN], 1).double().numpy()
    for t in scene.test_ids:
        cam = scene.cameras[t]
        sel = accurate & world.visible(cam, X, tolerance=1e-3)
        uv, _ = cam.project(X[sel])
        truth = sample_image(scene.image(t), uv)
        dc_err.append(np.abs(sh0_to_rgb(g.sh0[sel, 0]).numpy() - truth).mean(1))
        dirs = X[sel] - cam.center
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        sh_err.append(np.abs(np.clip(eval_sh(coefs[sel], dirs), 0, 1) - truth).mean(1))
    dc_err, sh_err = np.concatenate(dc_err), np.concatenate(sh_err)
    assert len(dc_err) > 1000
    assert np.median(dc_err) < dc_median and np.median(sh_err) < sh_median
    assert np.percentile(sh_err, 75) < sh_p75


def test_gaussian_parameters(generated, init_result):
    scene, _ = generated
    g = init_result.gaussians
    assert g.sh_degree == 3 and g.shN.shape[1:] == (15, 3)
    np.testing.assert_allclose(torch.sigmoid(g.opacity_logits).numpy(), 0.5, atol=1e-6)
    assert torch.all(g.quats == torch.tensor([1.0, 0.0, 0.0, 0.0]))
    assert torch.allclose(g.log_scales[:, 0], g.log_scales[:, 1]) and torch.allclose(g.log_scales[:, 0], g.log_scales[:, 2])
    # sigma <= k * depth / focal in the reference view (the kNN rule may shrink it, tests/test_init_coverage.py):
    # the first points are the first reference's matched samples (3000 less the free-space test's floaters)
    ref = init_result.info["references"][0]
    n = init_result.info["per_reference"][str(ref)]["sampled"]
    assert 2900 < n <= 3000
    cam = scene.cameras[ref]
    _, z = cam.project(g.means[:n].double().numpy())
    cap = InitConfig().scale_k * z / (0.5 * (cam.fx + cam.fy))
    sigma = torch.exp(g.log_scales[:n, 0]).numpy()
    assert np.all(sigma <= cap * (1 + 1e-4))
    assert np.isclose(sigma, cap, rtol=1e-4).mean() > 0.05


@pytest.fixture(scope="module")
def one_reference(generated):
    scene, _ = generated
    ref, nbs = scene.train_ids[3], [scene.train_ids[4], scene.train_ids[2]]
    matcher = PixelmapDISMatcher()
    matches = [matcher.match(scene.image(ref), scene.image(j)) for j in nbs]
    return ref, nbs, matches


def _violations(scene, ref, nbs, matches, rp, config):
    """Per sampled point: (min over used neighbours of conf <= tau_corr, max error over used views >= tau_proj)."""
    cam = scene.cameras[ref]
    tau = config.reprojection_threshold_px(cam.width, cam.height)
    pix = rp.pixels
    uv_ref = np.stack([pix % cam.width + 0.5, pix // cam.width + 0.5], 1)
    err_ref = reprojection_error(cam.projection, rp.points, uv_ref)
    bad_conf = np.zeros(len(pix), bool)
    bad_err = err_ref >= tau
    for j, (warp, conf) in enumerate(matches):
        used = rp.neighbour_used[:, j]
        c = conf.reshape(-1)[pix]
        e = reprojection_error(scene.cameras[nbs[j]].projection, rp.points, warp.reshape(-1, 2)[pix])
        bad_conf |= used & (c <= config.tau_corr)
        bad_err |= used & (e >= tau)
    assert rp.neighbour_used.any(axis=1).all()
    return bad_conf, bad_err


def test_no_sampled_point_violates_an_active_threshold(generated, one_reference):
    scene, _ = generated
    ref, nbs, matches = one_reference
    cfg = InitConfig(samples_per_reference=4000, multiview_refine=True)
    rp = process_reference(scene, ref, nbs, matches, cfg, np.random.default_rng(0), StageTimer())
    assert len(rp.points) == 4000 and len(np.unique(rp.pixels)) == 4000
    bad_conf, bad_err = _violations(scene, ref, nbs, matches, rp, cfg)
    assert not bad_conf.any() and not bad_err.any()
    assert rp.stats["multiview_refined"] > 0
    # the ablation switches really switch the tests off (so the check above can fail)
    tight = InitConfig(samples_per_reference=4000, tau_proj_px=0.05)
    for off, index in ((dict(use_reprojection_filter=False), 1), (dict(use_confidence_filter=False), 0)):
        cfg_off = InitConfig(samples_per_reference=4000, tau_proj_px=0.05, **off)
        rp_off = process_reference(scene, ref, nbs, matches, cfg_off, np.random.default_rng(0), StageTimer())
        assert _violations(scene, ref, nbs, matches, rp_off, tight)[index].any()


def test_confidence_proportional_sampling_prefers_confident_pixels(generated, one_reference):
    scene, _ = generated
    ref, nbs, matches = one_reference
    best = np.max([m[1].reshape(-1) for m in matches], axis=0)
    means = {}
    for mode in ("uniform", "confidence"):
        cfg = InitConfig(samples_per_reference=2000, sampling=mode, use_confidence_filter=False, multiview_refine=False)
        rp = process_reference(scene, ref, nbs, matches, cfg, np.random.default_rng(0), StageTimer())
        means[mode] = best[rp.pixels].mean()
    assert means["confidence"] > means["uniform"] + 0.02


def test_normalized_scene_gives_the_same_points_in_its_frame(generated):
    scene, _ = generated
    cfg = InitConfig(num_references=1, num_neighbours=1, samples_per_reference=500)
    world = initialize(scene, cfg, progress=False)
    norm = initialize(scene.normalized(), cfg, progress=False)
    expected = scene.normalization.apply_points(world.gaussians.means.double().numpy())
    got = norm.gaussians.means.double().numpy()
    assert np.median(np.linalg.norm(got - expected, axis=1)) < 1e-4
    ls_shift = norm.gaussians.log_scales - world.gaussians.log_scales
    assert torch.allclose(ls_shift, torch.full_like(ls_shift, float(np.log(scene.normalization.scale))), atol=1e-3)


def test_cli_writes_ply_json_and_png(generated_scene_dir, tmp_path):
    from edgs.cli import main
    from edgs.io.ply import read_ply

    out = tmp_path / "init"
    rc = main(["init", str(generated_scene_dir.root / "colmap"), "--out", str(out), "--refs", "1",
               "--neighbours", "1", "--samples", "500", "--fill-views", "0", "--quiet"])
    assert rc == 0
    summary = json.loads((out / "init.json").read_text())
    filled = summary["matching"]["filled"]
    appearance = summary["info"]["appearance"]  # colours from every training view by default, floaters dropped
    assert summary["num_gaussians"] == 500 + filled - appearance["colour_floaters"]
    assert summary["config"]["fill_views"] == 0
    assert "matching" in summary["seconds"]
    assert summary["config"]["samples_per_reference"] == 500
    assert appearance["views"] == 21 and appearance["recoloured"] > 0  # 24 views, every 8th held out
    g = read_ply(out / "init.ply")
    assert len(g) == summary["num_gaussians"] and g.shN.shape[1] == 15
    d = np.abs(generated_scene_dir.world.distance(g.means.double().numpy()))
    lo, hi = generated_scene_dir.world.bounds
    assert np.median(d) < 0.005 * np.linalg.norm(np.asarray(hi) - np.asarray(lo))  # world frame
    assert (out / "init_matches.png").stat().st_size > 10_000
    assert not list(out.glob("*.tmp*"))
    # matching report: coverage and epipolar error per reference and in total (exact poses: tiny error)
    (ref_stats,) = summary["info"]["per_reference"].values()
    assert summary["matching"]["coverage"] == pytest.approx(ref_stats["coverage"])
    assert 0.2 < ref_stats["coverage"] <= 1.0 and ref_stats["passing"] / ref_stats["pixels"] == pytest.approx(
        ref_stats["coverage"])
    assert summary["matching"]["epipolar_median_px"] < 0.3 and summary["matching"]["epipolar_p90_px"] < 2.0
    # step-0 quality on training views: the PSNR of the init.ply rendered independently here
    from edgs.scene.loaders import load_scene
    from edgs.train.rendering import gaussians_to_params, render_image

    step0 = summary["step0_train"]
    scene = load_scene(generated_scene_dir.root / "colmap")
    params = gaussians_to_params(g, "cpu")
    for view, psnr in zip(step0["views"], step0["psnr_per_view"]):
        image = render_image(params, scene.cameras[view], 0, np.zeros(3)).numpy()
        assert psnr == pytest.approx(-10 * np.log10(np.mean((image - scene.image(view)) ** 2)), abs=0.02)
    assert 0.0 < step0["mean_alpha"] < 1.0 and len(step0["views"]) == 8
    assert main(["init", str(tmp_path / "missing"), "--out", str(out)]) == 2
    # the coverage options reach the config
    out2 = tmp_path / "init2"
    assert main(["init", str(generated_scene_dir.root / "colmap"), "--out", str(out2), "--refs", "1", "--neighbours",
                 "1", "--samples", "500", "--quiet", "--fill-holes", "0.5", "--scale-knn", "0", "--no-alpha-mask",
                 "--alpha-target", "0", "--alpha-boost", "opacity", "--alpha-max-boost", "2",
                 "--max-colour-spread", "0", "--colour-refine-passes", "2", "--pixelmap-max-side", "96", "--sh"]) == 0
    cfg = json.loads((out2 / "init.json").read_text())["config"]
    assert cfg["pixelmap_max_side"] == 96 and cfg["fit_sh"] is True
    assert cfg["fill_holes"] == 0.5 and cfg["scale_knn"] is None and cfg["use_alpha_mask"] is False
    assert cfg["alpha_target"] is None and cfg["alpha_boost"] == "opacity" and cfg["alpha_max_boost"] == 2.0
    assert cfg["max_colour_spread"] is None and cfg["colour_refine_passes"] == 2
    out3 = tmp_path / "init3"
    assert main(["init", str(generated_scene_dir.root / "colmap"), "--out", str(out3), "--refs", "1", "--neighbours",
                 "1", "--samples", "500", "--quiet", "--colour-views", "0"]) == 0
    report = json.loads((out3 / "init.json").read_text())
    assert "appearance" not in report["info"] and report["config"]["fit_sh"] is False  # DC only by default


def test_point_cloud_instead_of_matching(generated, tmp_path):
    from plyfile import PlyData, PlyElement

    scene, world = generated
    pts, rgb = world.sample_surface(1500, seed=5)
    data = np.empty(len(pts), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, k in enumerate("xyz"):
        data[k] = pts[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        data[k] = np.round(rgb[:, i] * 255)
    path = tmp_path / "cloud.ply"
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))
    res = initialize(scene, InitConfig(matcher="pointcloud", point_cloud=str(path)), progress=False)
    g = res.gaussians
    np.testing.assert_allclose(g.means.numpy(), pts.astype(np.float32), atol=1e-6)
    np.testing.assert_allclose(sh0_to_rgb(g.sh0[:, 0]).numpy(), np.round(rgb * 255) / 255, atol=1e-5)
    # scale from the nearest training view that sees the point (brute force with the true visibility)
    X = pts.astype(np.float32).astype(np.float64)
    seen = np.full(len(X), np.inf)
    for cam in scene.train_cameras:
        vis = world.visible(cam, X, tolerance=1e-3)
        _, z = cam.project(X)
        seen = np.where(vis, np.minimum(seen, z / cam.fx), seen)
    ok = np.isfinite(seen)
    ratio = torch.exp(g.log_scales[:, 0]).numpy()[ok] / (InitConfig().scale_k * seen[ok])
    assert np.median(np.abs(ratio - 1)) < 1e-3 and (np.abs(ratio - 1) < 0.05).mean() > 0.9


def test_sample_image_is_bilinear_for_more_points_than_cv2_remap_takes_in_one_row():
    """70 000 points (cv2.remap maps must stay under 32 767 per side) against a float64 bilinear reference."""
    import numpy as np

    rng = np.random.default_rng(0)
    image = rng.random((20, 30, 3)).astype(np.float32)
    uv = rng.uniform([0.5, 0.5], [29.5, 19.5], size=(70_000, 2))
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, 29), np.minimum(y0 + 1, 19)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    im = image.astype(np.float64)
    truth = ((1 - fx) * (1 - fy) * im[y0, x0] + fx * (1 - fy) * im[y0, x1]
             + (1 - fx) * fy * im[y1, x0] + fx * fy * im[y1, x1])
    out = sample_image(image, uv)
    assert out.shape == (70_000, 3)
    assert np.abs(out - truth).max() < 2e-3  # cv2 uses 5-bit sub-pixel interpolation weights
    assert sample_image(image, np.zeros((0, 2))).shape == (0, 3)


def test_match_stats_known_answers():
    from edgs.init.reference import match_stats

    passes = np.array([[True, False, False, True], [True, True, False, False]])
    epipolar = np.array([[0.1, 9.0, 9.0, 0.3], [0.2, 0.5, 9.0, 9.0]])
    st = match_stats(passes, epipolar, None)
    assert st["coverage"] == pytest.approx(0.75)
    assert st["epipolar_median_px"] == pytest.approx(0.25)  # of 0.1, 0.3, 0.2, 0.5
    assert st["epipolar_p90_px"] == pytest.approx(np.percentile([0.1, 0.3, 0.2, 0.5], 90))
    foreground = np.array([True, True, False, False])
    assert match_stats(passes & foreground, epipolar, foreground)["coverage"] == pytest.approx(1.0)


def test_point_cloud_path_follows_sh_rest_mode(generated):
    """sh_rest_mode="paper" (the supplement's SH rule) reaches the point-cloud path as it does the matched one."""
    from edgs.init.pointcloud_path import cloud_observations, nearest_views, pointcloud_gaussians

    scene, world = generated
    points, colours = world.sample_surface(400, seed=2)
    colours = colours.astype(np.float32)
    sh = {}
    for mode in ("residual", "paper"):
        config = InitConfig(sh_rest_mode=mode, fit_sh=True)
        (part,), _ = pointcloud_gaussians(scene, points, colours, config, StageTimer())
        sh[mode] = part.sh
    order, depth_over_focal = nearest_views(scene.train_cameras, points, 8)
    dirs, seen_colours, used = cloud_observations(scene, points, order, depth_over_focal)
    dc = rgb_to_sh0(colours)
    assert used.sum(1).max() >= 2
    np.testing.assert_array_equal(sh["paper"][:, 0], dc)
    np.testing.assert_array_equal(sh["residual"][:, 0], dc)
    np.testing.assert_array_equal(sh["paper"][:, 1:], fit_sh(dirs, seen_colours, used, 3)[:, 1:])
    np.testing.assert_array_equal(sh["residual"], fit_sh(dirs, seen_colours, used, 3, dc=dc))
    assert not np.allclose(sh["paper"][:, 1:], sh["residual"][:, 1:])


class _TrueFlowMatcher:
    """match_views from the generated world's ray-cast geometry (tests/_init_helpers.true_flow)."""

    def __init__(self, world):
        self.world, self.calls = world, []

    def match_views(self, scene, a, b):
        from _init_helpers import true_flow

        self.calls.append((a, b))
        out = []
        for i, j in ((a, b), (b, a)):
            uv, visible = true_flow(self.world, scene.cameras[i], scene.cameras[j])
            out.append((uv.astype(np.float32), visible.astype(np.float32)))
        return tuple(out)


def test_a_matcher_object_with_views_gets_the_pairs_and_sets_the_points(generated):
    """initialize(matcher=...) uses the given object's match_views(scene, a, b) once per planned pair; with
    exact matches the sampled points lie on the analytic surface far tighter than with the dense matcher."""
    from edgs.init.pipeline import neighbour_views, reference_views
    from edgs.init.tasks import MatchPlan

    scene, world = generated
    config = InitConfig(num_references=3, samples_per_reference=2000, fill_holes=0.0)
    matcher = _TrueFlowMatcher(world)
    result = initialize(scene, config, progress=False, matcher=matcher)
    refs = reference_views(scene, config)
    assert matcher.calls == MatchPlan(refs, neighbour_views(scene, refs, config.num_neighbours, config)).pairs()
    d = np.abs(world.distance(result.gaussians.means.double().numpy()))
    assert (d < 0.001 * _diag(world)).mean() >= 0.97
    assert result.info["matching"]["epipolar_p90_px"] < 1e-3
    with pytest.raises(Exception, match="this process only"):
        initialize(scene, dataclasses.replace(config, workers=2), progress=False, matcher=matcher)
