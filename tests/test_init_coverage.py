"""Alpha masks (NeRF-synthetic), visual-hull carving, hole filling and the kNN scale cap."""
import dataclasses

import cv2
import numpy as np
import pytest
import torch

from edgs.init.config import InitConfig
from edgs.init.matchers.pixelmap_dis import PixelmapDISMatcher
from edgs.init.pipeline import initialize
from edgs.init.reference import process_reference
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


def test_hole_candidates_start_at_the_nearest_matched_depth(generated):
    from edgs.init.holes import hole_candidates

    scene, _ = generated
    cam = scene.cameras[scene.train_ids[3]]
    rng = np.random.default_rng(0)
    h, w = cam.height, cam.width
    covered = np.zeros(h * w, bool)
    covered[rng.choice(h * w, 2000, replace=False)] = True
    depth = np.where(covered, rng.uniform(2.0, 4.0, h * w), 0.0)
    c = hole_candidates(cam, scene.image(scene.train_ids[3]), covered, depth, None, 300, rng)
    assert len(c.pixels) == 300 and not covered[c.pixels].any()
    ky, kx = np.divmod(np.flatnonzero(covered), w)
    for p, z0 in list(zip(c.pixels, c.depths[:, 0]))[:40]:
        d2 = (kx - p % w) ** 2 + (ky - p // w) ** 2
        assert np.isclose(z0, depth[np.flatnonzero(covered)][d2 == d2.min()]).any()
    # every candidate lies on the pixel's ray at its camera depth
    for k in (0, 5, c.depths.shape[1] - 1):
        uv, z = project(cam.projection, c.points(c.depths[:, k]))
        np.testing.assert_allclose(uv, np.stack([c.pixels % w + 0.5, c.pixels // w + 0.5], 1), atol=1e-6)
        np.testing.assert_allclose(z, c.depths[:, k], rtol=1e-9)
    assert c.depths[:, 1:].min() < 2.0 and c.depths[:, 1:].max() > 4.0  # the sweep spans the matched range


def _plane_world(texture):
    """Cameras around the plane z = 5 (normal towards -z) and exact renders of `texture(x, y)`."""
    from edgs.scene.cameras import Camera, look_at

    cams = {}
    for i, (x, y) in enumerate([(0, 0), (0.8, 0.1), (-0.7, 0.3), (0.2, -0.8)]):
        w2c = look_at(np.array([x, y, 0.0]), np.array([0.0, 0.0, 5.0]), up=(0.0, -1.0, 0.0))
        cams[i] = Camera(f"v{i}", 64, 48, 60.0, 60.0, 32.0, 24.0, w2c)

    def image(i):
        cam = cams[i]
        gx, gy = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        d = np.stack([(gx - cam.cx) / cam.fx, (gy - cam.cy) / cam.fy, np.ones_like(gx)], -1) @ cam.camera_to_world[:3, :3].T
        t = (5.0 - cam.center[2]) / d[..., 2]
        X = cam.center + d * t[..., None]
        return texture(X[..., 0], X[..., 1]).astype(np.float32)

    return cams, image


def test_view_votes_front_behind_and_colour():
    from edgs.init.holes import view_votes

    cams, image = _plane_world(lambda x, y: np.full(x.shape + (3,), 0.3))
    cam = cams[0]
    zbuf = np.full((48, 64), np.inf, np.float32)
    zbuf[:, :32] = 2.0  # matched surface at depth 2 on the left half
    rays = {"left": np.array([-0.2, 0.0, 1.0]), "right": np.array([0.2, 0.0, 1.0])}
    points = np.array([rays["left"] * 1.0, rays["left"] * 3.0, rays["right"] * 1.0, [5.0, 0.0, 1.0], [0, 0, -1.0]])
    points = points @ cam.camera_to_world[:3, :3].T + cam.center
    colours = np.array([[0.3] * 3, [0.3] * 3, [0.5] * 3, [0.3] * 3, [0.3] * 3])
    votes = view_votes(cam, image(0), zbuf, points, colours, 0.05)
    assert votes[0] == 1.0                    # hides the matched surface
    assert np.isnan(votes[1])                 # occluded by it: no vote
    assert votes[2] == pytest.approx(0.2, abs=1e-6)  # free: colour difference
    assert np.isnan(votes[3]) and np.isnan(votes[4])  # outside the image, behind the camera


def test_gate_holes_finds_the_plane_on_texture_and_follows_the_prior_on_flat_colour():
    from edgs.init.holes import HoleCandidates, MatchedDepth, gate_holes, pixel_rays

    stripes = lambda x, y: np.stack([0.5 + 0.4 * np.sin(7 * x), 0.5 + 0.4 * np.cos(5 * y), 0.5 + 0 * x], -1)  # noqa: E731
    for texture, flat in ((stripes, False), (lambda x, y: np.full(x.shape + (3,), 0.8), True)):
        cams, image = _plane_world(texture)
        ref = cams[0]
        rng = np.random.default_rng(0)
        pix = rng.choice(64 * 48, 200, replace=False)
        rays = pixel_rays(ref, pix)
        true_z = (5.0 - ref.center[2]) / rays[:, 2]  # camera depth of the plane along each ray
        sweep = np.geomspace(2.0, 12.0, 25)
        prior = true_z * 0.7
        depths = np.concatenate([prior[:, None], np.broadcast_to(sweep, (200, 25)), true_z[:, None]], 1)
        colours = image(0).reshape(-1, 3)[pix]
        c = HoleCandidates(pix, rays, depths, colours.astype(np.float64), ref.center, 60.0)
        nothing = MatchedDepth(cams, np.zeros((0, 3)))
        kept, points = gate_holes(c, [1, 2, 3], cams, image, nothing, colour_tolerance=0.05)
        z = project(ref.projection, points)[1]
        if flat:  # every depth is consistent with a flat colour: the prior (the surroundings) decides
            # (near the border the prior's point leaves some views: too few votes, the next depth wins)
            assert kept.all() and np.mean(np.isclose(z, prior)) > 0.8
        else:
            assert kept.mean() > 0.9 and np.median(np.abs(z / true_z[kept] - 1)) < 0.02
    # a flat colour with the prior at depth 2: the prior wins, unless view 1 has matched surface at depth 3
    # that those points would hide; then no kept point may lie in front of that surface in view 1
    cams, image = _plane_world(lambda x, y: np.full(x.shape + (3,), 0.8))
    prior = np.full(200, 2.0)
    c = HoleCandidates(pix, rays, np.concatenate([prior[:, None], np.broadcast_to(sweep, (200, 25))], 1),
                       np.full((200, 3), 0.8), ref.center, 60.0)
    kept, points = gate_holes(c, [1, 2, 3], cams, image, MatchedDepth(cams, np.zeros((0, 3))), colour_tolerance=0.05)
    assert np.mean(np.isclose(project(ref.projection, points)[1], 2.0)) > 0.8
    wall = MatchedDepth(cams, np.zeros((0, 3)))
    wall.maps[1] = np.full((48, 64), 3.0, np.float32)
    kept, points = gate_holes(c, [1, 2, 3], cams, image, wall, colour_tolerance=0.05)
    uv, z1 = project(cams[1].projection, points)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 64) & (uv[:, 1] >= 0) & (uv[:, 1] < 48) & (z1 > 0)
    assert kept.sum() > 50 and not np.any(inside & (z1 < 3.0 * 0.95))


def test_fill_holes_in_the_pipeline_keeps_points_near_the_true_surface(generated):
    from edgs.init.pipeline import matched_gaussians

    scene, world = generated
    cfg = InitConfig(num_references=3, samples_per_reference=1000, fill_holes=0.5, tau_proj_px=0.3, scale_knn=None,
                     fill_views=0)  # the references' holes only (the other views': test_init_view_fill.py)
    parts, _, _ = matched_gaussians(scene, cfg, False, StageTimer())
    errors, filled = [], 0
    for part in parts:
        n_matched, n_fill = part.stats["sampled"], part.stats["filled"]
        assert n_fill + part.stats["fill_rejected"] > 0 and len(part.points) == n_matched + n_fill
        filled += n_fill
        cam = scene.cameras[part.reference]
        true_depth = world.render(cam, supersample=1)[1].reshape(-1)
        uv, z = project(cam.projection, part.points[n_matched:])
        pix = part.pixels[n_matched:]
        np.testing.assert_allclose(uv, np.stack([pix % cam.width + 0.5, pix // cam.width + 0.5], 1), atol=1e-5)
        errors.append(np.abs(z / true_depth[pix] - 1))
        sigma = part.scales[n_matched:] * (0.5 * (cam.fx + cam.fy)) / z
        np.testing.assert_allclose(sigma, cfg.scale_k / np.sqrt(0.5), rtol=1e-5)
        assert np.all(part.sh[n_matched:, 1:] == 0) and not part.neighbour_used[n_matched:].any()
    errors = np.concatenate(errors)
    assert filled > 50 and np.median(errors) < 0.03, (filled, np.median(errors))


def test_knn_scale_is_capped_by_the_pixel_rule(generated):
    scene, _ = generated
    cfg = InitConfig(num_references=2, samples_per_reference=800, fill_views=0, colour_views=0)  # the union's rule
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


def test_flat_pixels_is_the_box_standard_deviation():
    from edgs.init.holes import flat_pixels

    rng = np.random.default_rng(3)
    image = np.full((30, 40, 3), 0.7, np.float32)
    image[:, 20:] = rng.random((30, 20, 3), dtype=np.float32)  # texture on the right half
    image[5, 5] = 0.0  # one dark pixel: its 9 x 9 box is not flat
    got = flat_pixels(image, 0.05).reshape(30, 40)
    padded = np.pad(image.astype(np.float64), ((4, 4), (4, 4), (0, 0)), mode="edge")
    for y, x in [(0, 0), (15, 10), (5, 9), (5, 10), (29, 15), (15, 16), (15, 25), (29, 39)]:
        box = padded[y:y + 9, x:x + 9].reshape(-1, 3)
        assert got[y, x] == (box.std(axis=0).mean() < 0.05), (y, x)
    assert got[15, 8] and not got[5, 5] and not got[5, 9] and got[5, 10] and not got[15, 16] and not got[:, 24:].any()


def test_hole_samples_on_flat_colour_take_the_knn_scale_alone(generated):
    from edgs.gaussians import knn_scales
    from edgs.init.pipeline import matched_gaussians
    from edgs.init.splats import assemble

    scene, _ = generated
    base = InitConfig(num_references=2, samples_per_reference=800, fill_holes=0.5, scale_knn=0.5)
    runs = {}
    for tolerance in (None, 1e-12, 10.0):  # off, nothing flat, everything flat
        cfg = dataclasses.replace(base, fill_flat_tolerance=tolerance)
        parts, _, _ = matched_gaussians(scene, cfg, False, StageTimer())
        runs[tolerance] = (parts, [p.scales.copy() for p in parts], assemble(parts, cfg))
    none_parts, none_scales, none_g = runs[None]
    assert torch.equal(runs[1e-12][2].log_scales, none_g.log_scales)  # no flat sample: the same init
    parts, scales, g = runs[10.0]
    hole = np.concatenate([np.arange(len(p.points)) >= p.stats["sampled"] for p in parts])
    flat = np.concatenate(scales) == np.inf
    assert hole.sum() > 20 and np.array_equal(flat, hole)
    assert sum(p.stats["filled_flat"] for p in parts) == hole.sum()
    assert torch.equal(g.means, none_g.means)
    rms3 = knn_scales(g.means.numpy())
    pixel_rule = np.concatenate(none_scales)
    sigma = torch.exp(g.log_scales[:, 0]).double().numpy()
    np.testing.assert_allclose(sigma[hole], 0.5 * rms3[hole], rtol=1e-5)
    np.testing.assert_allclose(sigma[~hole], np.minimum(pixel_rule, 0.5 * rms3)[~hole], rtol=1e-5)
    assert (0.5 * rms3[hole] > pixel_rule[hole] * 1.01).any()  # the rule made some of them wider
