"""The multi-view colour consistency test of the matches (edgs/init/consistency.py) on a generated scene with
analytic geometry: matches moved along their epipolar lines (they pass the epipolar and reprojection tests,
their points float off the surface) are rejected; true matches are kept."""
import numpy as np
import pytest

from edgs.init.config import InitConfig
from edgs.init.consistency import check_views, colour_votes, blurred
from edgs.init.matchers.pixelmap_dis import PixelmapDISMatcher
from edgs.init.reference import consistent_passes, passing_matches, process_reference, triangulate_reference
from edgs.init.triangulation import project
from edgs.timing import StageTimer


@pytest.fixture(scope="module")
def generated():
    from edgs.scene.synthetic import generate_scene

    return generate_scene(n_views=24, width=256, height=192, seed=0)


@pytest.fixture(scope="module")
def moved_matches(generated):
    """One reference, its two neighbours' dense matches with 25 % of the pixels moved along their epipolar
    line (their point pushed to 1.35x its depth), and the (J, H*W) mask of the moved ones."""
    scene, _ = generated
    ref, nbs = scene.train_ids[3], [scene.train_ids[4], scene.train_ids[2]]
    cam, nb_cams = scene.cameras[ref], [scene.cameras[j] for j in nbs]
    matcher = PixelmapDISMatcher()
    clean = [matcher.match(scene.image(ref), scene.image(j)) for j in nbs]
    tri = triangulate_reference(cam, nb_cams, clean, 0.05)
    rng = np.random.default_rng(3)
    matches, moved = [], []
    for j, (warp, conf) in enumerate(clean):
        points = tri["points"][j]
        pick = rng.random(len(points)) < 0.25
        pick &= np.all(np.isfinite(points), axis=1)
        far = cam.center + (points[pick] - cam.center) * 1.35
        warp = warp.reshape(-1, 2).copy()
        warp[pick] = project(nb_cams[j].projection, far)[0]
        matches.append((warp.reshape(conf.shape + (2,)).astype(np.float32), conf))
        moved.append(pick)
    return ref, nbs, matches, np.stack(moved)


def test_check_views_are_the_nearest_others(generated):
    scene, _ = generated
    ref = scene.train_ids[3]
    views = check_views(scene.cameras, scene.train_ids, ref, [scene.train_ids[4]], 5, "scale_aware")
    assert len(views) == 5 and ref not in views and scene.train_ids[4] not in views
    assert set(views) <= set(scene.train_ids)
    more = check_views(scene.cameras, scene.train_ids, ref, [scene.train_ids[4]], 8, "scale_aware")
    assert more[:5] == views  # closest first


def test_colour_votes_count_views_that_see_the_point(generated):
    scene, world = generated
    cam = scene.cameras[scene.train_ids[0]]
    points = np.stack([cam.center + 1e3 * cam.camera_to_world[:3, 2],    # far in front of the camera
                       cam.center - cam.camera_to_world[:3, 2]])         # behind it
    image = blurred(scene.image(scene.train_ids[0]))
    agree, seen = colour_votes(points, np.full((2, 3), 2.0), [cam], [image], 0.1)
    assert seen.tolist() == [1, 0] and agree.tolist() == [0, 0]  # colours 2.0 agree with nothing in [0, 1]


def test_moved_matches_are_rejected_and_true_ones_kept(generated, moved_matches):
    scene, world = generated
    ref, nbs, matches, moved = moved_matches
    cam = scene.cameras[ref]
    config = InitConfig(consistency_views=16)  # tolerance 0.1, fraction 0.5, 45 degrees
    tri = triangulate_reference(cam, [scene.cameras[j] for j in nbs], matches, config.tau_corr)
    passes = passing_matches(tri, config, config.reprojection_threshold_px(cam.width, cam.height), None)
    off = np.abs(world.distance(tri["points"].reshape(-1, 3))).reshape(passes.shape) > 0.01 * scene.extent
    floating = passes & moved & off
    true = passes & ~moved & ~off
    assert floating.sum() > 1000  # the epipolar and reprojection tests let the moved matches through
    kept = consistent_passes(scene, ref, nbs, tri, passes, config)
    assert not (kept & ~passes).any()
    assert kept[floating].mean() < 0.3  # (0.16; the rest land on a similar colour: smooth regions)
    # without the angle limit, views from the far side (occluded, other faces) reject true points
    wide = consistent_passes(scene, ref, nbs, tri, passes, InitConfig(consistency_views=16, consistency_max_angle=180.0))
    assert wide[true].mean() < kept[true].mean() - 0.2  # (0.46)
    assert kept[true].mean() > 0.75  # (0.83: occlusion and shading differences cost some true ones)


def test_process_reference_samples_fewer_floating_points(generated, moved_matches):
    scene, world = generated
    ref, nbs, matches, _ = moved_matches
    share = {}
    for views in (0, 16):
        config = InitConfig(samples_per_reference=3000, consistency_views=views, fill_holes=0.0)
        part = process_reference(scene, ref, nbs, matches, config, np.random.default_rng(0), StageTimer())
        share[views] = float((np.abs(world.distance(part.points)) > 0.01 * scene.extent).mean())
        assert (part.stats["inconsistent"] > 0) == (views > 0)
    assert share[0] > 0.25 and share[16] < 0.75 * share[0]  # (0.34 -> 0.22)


def test_nearest_other_is_the_nearest_point_of_another_owner_in_the_cell():
    from edgs.init.consistency import nearest_other

    rng = np.random.default_rng(0)
    cells, depth, owner = rng.integers(0, 30, 400), rng.uniform(1, 5, 400), rng.integers(0, 3, 400)
    got = nearest_other(cells, depth, owner)
    for i in range(400):
        others = np.flatnonzero((cells == cells[i]) & (owner != owner[i]))
        assert got[i] == (others[np.argmin(depth[others])] if len(others) else -1)


def _surface_points(scene, world, view, count, rng, with_pixels=False):
    """(count, 3) points on the true surface seen by `view` and their colours there (and the pixels)."""
    cam = scene.cameras[view]
    depth = world.render(cam, supersample=1)[1].reshape(-1)
    pix = rng.choice(np.flatnonzero(np.isfinite(depth) & (depth > 0)), count, replace=False)
    from edgs.init.holes import pixel_rays

    colours = scene.image(view).reshape(-1, 3)[pix].astype(np.float64)
    points = cam.center + pixel_rays(cam, pix) * depth[pix, None]
    return (points, colours, pix) if with_pixels else (points, colours)


def test_free_space_test_drops_floaters_and_keeps_true_points(generated):
    from edgs.init.consistency import free_space_floaters

    scene, world = generated
    rng = np.random.default_rng(1)
    refs = [scene.train_ids[i] for i in (3, 8, 13, 18)]
    surface = [_surface_points(scene, world, r, 8000, rng) for r in refs]
    true, true_colours = np.concatenate([p for p, _ in surface]), np.concatenate([c for _, c in surface])
    n = len(true)
    centre = scene.cameras[refs[0]].center
    floaters = centre + (surface[0][0][:300] - centre) * 0.5  # on the first reference's rays, nearer: its colours
    points = np.concatenate([true, floaters])
    colours = np.concatenate([true_colours, surface[0][1][:300]])
    owner = np.r_[np.repeat(np.arange(4), 8000), np.zeros(300, int)]
    views = list(scene.train_ids)
    cams, images = [scene.cameras[v] for v in views], [scene.image(v) for v in views]
    bad = free_space_floaters(points, colours, owner, cams, images, 0.1, 0.25)
    assert bad[n:].mean() > 0.6 and bad[:n].mean() < 0.01, (bad[n:].mean(), bad[:n].mean())  # (0.76, 0.0)
    # the colour test alone (a view votes on colour wherever the point lands) rejects many more true points
    agree, seen = colour_votes(points[:n], colours[:n], cams, [blurred(i) for i in images], 0.1)
    assert ((seen >= 2) & (agree < 0.5 * seen)).mean() > 3 * bad[:n].mean() + 0.05  # (0.27)
    # a single owner has no other surface to hide: nothing is condemned
    assert not free_space_floaters(points, colours, np.zeros(len(points), int), cams, images, 0.1, 0.25).any()


def test_drop_floaters_hands_their_pixels_to_the_hole_gate(generated):
    from edgs.init.holes import MatchedDepth, gate_holes
    from edgs.init.pipeline import drop_floaters
    from edgs.init.splats import ReferencePoints

    scene, world = generated
    rng = np.random.default_rng(2)
    refs = [scene.train_ids[i] for i in (3, 8, 13, 18)]
    parts = []
    for k, ref in enumerate(refs):
        points, colours, pix = _surface_points(scene, world, ref, 8000, rng, with_pixels=True)
        if k == 0:  # 300 of the first reference's samples float at half their depth
            centre = scene.cameras[ref].center
            points[:300] = centre + (points[:300] - centre) * 0.5
        parts.append(ReferencePoints(ref, points, pix, colours.astype(np.float32), np.zeros((8000, 16, 3), np.float32),
                                     np.ones(8000, np.float32), np.zeros((8000, 0), bool), {"sampled": 8000}))
    before_points, before_pixels = parts[0].points.copy(), parts[0].pixels.copy()
    drop_floaters(scene, parts, InitConfig())
    first = parts[0]
    assert first.stats["floaters"] > 200 and sum(p.stats["floaters"] for p in parts[1:]) < 0.01 * 24000
    assert first.stats["sampled"] == 8000 - first.stats["floaters"] == len(first.points)
    assert np.array_equal(first.points, before_points[np.isin(before_pixels, first.pixels)])  # the kept, in order
    holes = first.holes
    assert len(holes.pixels) == first.stats["floaters"] and not np.isin(holes.pixels, first.pixels).any()
    # the hole gate puts most of them back on the true surface
    depth = world.render(scene.cameras[refs[0]], supersample=1)[1].reshape(-1)
    matched = MatchedDepth(scene.cameras, np.concatenate([p.points for p in parts]))
    kept, points = gate_holes(holes, [v for v in scene.train_ids if v != refs[0]], scene.cameras, scene.image,
                              matched, 0.1)
    z = project(scene.cameras[refs[0]].projection, points)[1]
    assert kept.mean() > 0.5 and np.median(np.abs(z / depth[holes.pixels[kept]] - 1)) < 0.03
