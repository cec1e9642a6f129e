"""Alpha masks (NeRF-synthetic), visual-hull carving, hole filling and the kNN scale cap."""
import dataclasses

import cv2
import numpy as np
import pytest
import torch

from edgs.init.config import InitConfig
from edgs.init.matchers.pixelmap_dis import PixelmapDISMatcher
from edgs.init.pipeline import initialize, process_reference
from edgs.init.triangulation import project
from edgs.timing import StageTimer


@pytest.fixture(scope="module")
def generated():
    from edgs.scene.synthetic import generate_scene

    return generate_scene(n_views=16, width=160, height=120, seed=1)


@pytest.fixture(scope="module")
def masked(generated):
    """The generated scene with alpha = 1 on the nearer half of each view's depths (a
    geometric mask: what an object in front of a backdrop gives)."""
    scene, world = generated
    depths = {c.name: world.render(c, supersample=1)[1] for c in scene.cameras}

    def alpha_loader(cam):
        d = depths[cam.name]
        return (d < np.median(d)).astype(np.float32)

    return dataclasses.replace(scene, alpha_loader=alpha_loader, _alpha_cache={})


def _on_background(scene, points):
    """Brute force: (N,) True where a point lands on alpha <= 0.5 in some training view."""
    bad = np.zeros(len(points), bool)
    for i in scene.train_ids:
        cam, alpha = scene.cameras[i], scene.alpha(i)
        for n, X in enumerate(points):
            uv, w = cam.project(X[None])
            x, y = int(np.floor(uv[0, 0])), int(np.floor(uv[0, 1]))
            if w[0] > 0 and 0 <= x < cam.width and 0 <= y < cam.height and alpha[y, x] <= 0.5:
                bad[n] = True
    return bad


def test_alpha_mask_restricts_samples_and_carves_outside_the_hull(masked):
    cfg = InitConfig(num_references=3, samples_per_reference=1500)
    on = initialize(masked, cfg, progress=False)
    off = initialize(masked, dataclasses.replace(cfg, use_alpha_mask=False), progress=False)
    X_on, X_off = on.gaussians.means.double().numpy(), off.gaussians.means.double().numpy()
    pick = np.random.default_rng(0).choice(len(X_off), 300, replace=False)
    assert _on_background(masked, X_off[pick]).mean() > 0.3       # without masks many points are outside
    pick = np.random.default_rng(0).choice(len(X_on), min(300, len(X_on)), replace=False)
    assert not _on_background(masked, X_on[pick]).any()
    assert on.info["outside_alpha_masks"] > 0 and len(X_on) < len(X_off)
    # every sampled reference pixel is foreground (and without the mask some are not)
    ref, nb = masked.train_ids[3], masked.train_ids[4]
    matches = [PixelmapDISMatcher().match(masked.image(ref), masked.image(nb))]
    alpha = masked.alpha(ref).reshape(-1)
    for use, expect_all in ((True, True), (False, False)):
        rp = process_reference(masked, ref, [nb], matches, dataclasses.replace(cfg, use_alpha_mask=use),
                               np.random.default_rng(0), StageTimer())
        assert np.all(alpha[rp.pixels] > 0.5) == expect_all


def test_loader_reads_alpha_at_the_data_factor(tmp_path):
    from edgs.scene.loaders import load_scene
    from edgs.scene.synthetic import write_scene
    from edgs.scene.writers import save_image_atomic

    write_scene(tmp_path / "s", n_views=4, width=64, height=48, formats=("blender", "colmap"))
    root = tmp_path / "s" / "blender"
    scene = load_scene(root)
    cam = scene.cameras[0]
    alpha = np.zeros((48, 64), np.float32)
    alpha[10:30, 5:41] = 1.0
    alpha[30:40, :] = 0.5
    save_image_atomic(cam.image_path, scene.image(0), alpha=alpha)
    half = load_scene(root, data_factor=2)
    got = half.alpha([c.name for c in half.cameras].index(cam.name))
    np.testing.assert_allclose(got, cv2.resize(np.round(alpha * 255) / 255, (32, 24), interpolation=cv2.INTER_AREA),
                               atol=1e-6)
    assert load_scene(tmp_path / "s" / "colmap").alpha(0) is None


def test_hole_samples_continue_the_nearest_matched_depth(generated):
    scene, _ = generated
    ref, nb = scene.train_ids[3], scene.train_ids[4]
    matches = [PixelmapDISMatcher().match(scene.image(ref), scene.image(nb))]
    cfg = InitConfig(samples_per_reference=1000, fill_holes=0.25, tau_proj_px=0.3, scale_knn=None)
    rp = process_reference(scene, ref, [nb], matches, cfg, np.random.default_rng(0), StageTimer())
    n_fill, n_matched = rp.stats["filled"], rp.stats["sampled"]
    holes = rp.stats["pixels"] - rp.stats["passing"]
    assert n_fill == round(0.25 * n_matched * holes / rp.stats["passing"]) and n_fill > 20
    cam = scene.cameras[ref]
    w = cam.width
    matched_pix, fill_pix = rp.pixels[:n_matched], rp.pixels[n_matched:]
    assert len(np.intersect1d(matched_pix, fill_pix)) == 0
    uv, z = project(cam.projection, rp.points[n_matched:])
    centres = np.stack([fill_pix % w + 0.5, fill_pix // w + 0.5], 1)
    np.testing.assert_allclose(uv, centres, atol=1e-6)  # on the pixel's ray
    # depth = that of the nearest passing pixel (brute force over the passing pixels we know)
    full = process_reference(scene, ref, [nb], matches, dataclasses.replace(cfg, samples_per_reference=10**9,
                             fill_holes=0.0), np.random.default_rng(0), StageTimer())
    known = full.pixels
    _, known_z = project(cam.projection, full.points)
    kx, ky = known % w, known // w
    far = np.percentile(known_z, 90)
    for p, zp in list(zip(fill_pix, z))[:25]:
        d2 = (kx - p % w) ** 2 + (ky - p // w) ** 2
        assert np.isclose(zp, np.maximum(known_z[d2 == d2.min()], far), rtol=1e-6).any()
    sigma = rp.scales[n_matched:] * (0.5 * (cam.fx + cam.fy)) / z
    np.testing.assert_allclose(sigma, cfg.scale_k / np.sqrt(0.25), rtol=1e-5)
    assert np.all(rp.sh[n_matched:, 1:] == 0)


def test_knn_scale_is_capped_by_the_pixel_rule(generated):
    scene, _ = generated
    cfg = InitConfig(num_references=2, samples_per_reference=800)
    plain = initialize(scene, dataclasses.replace(cfg, scale_knn=None), progress=False).gaussians
    knn = initialize(scene, dataclasses.replace(cfg, scale_knn=0.5), progress=False).gaussians
    assert torch.equal(plain.means, knn.means)
    X = knn.means.double().numpy()
    d2 = ((X[:, None] - X[None]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    rms3 = np.sqrt(np.sort(d2, axis=1)[:, :3].mean(1))
    expected = np.minimum(torch.exp(plain.log_scales[:, 0]).double().numpy(), 0.5 * rms3)
    np.testing.assert_allclose(torch.exp(knn.log_scales[:, 0]).double().numpy(), expected, rtol=1e-4)
    assert (expected < torch.exp(plain.log_scales[:, 0]).double().numpy() - 1e-9).mean() > 0.2
