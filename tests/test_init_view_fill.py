"""Hole filling of the training views that the references leave uncovered (edgs/init/coverage.py)."""
import dataclasses

import numpy as np
import pytest

from edgs.init.config import InitConfig
from edgs.init.coverage import COVER_RADIUS, coverage, covered_pixels, fill_radius, hole_density, split_points
from edgs.init.holes import wanted_pixels
from edgs.init.pipeline import matched_gaussians
from edgs.init.triangulation import project
from edgs.scene.cameras import Camera, look_at
from edgs.timing import StageTimer


@pytest.fixture(scope="module")
def generated():
    from edgs.scene.synthetic import generate_scene

    return generate_scene(n_views=16, width=160, height=120, seed=1)


def test_covered_pixels_is_the_box_around_each_projected_point():
    world_to_camera = look_at(np.zeros(3), np.array([0.0, 0.0, 4.0]), up=(0.0, -1.0, 0.0))
    cam = Camera("c", 40, 30, 50.0, 50.0, 20.0, 15.0, world_to_camera)
    rng = np.random.default_rng(0)
    rays = np.stack([(rng.uniform(0, 40, 12) - cam.cx) / cam.fx, (rng.uniform(0, 30, 12) - cam.cy) / cam.fy,
                     np.ones(12)], 1) @ cam.camera_to_world[:3, :3].T
    points = np.concatenate([cam.center + rays * rng.uniform(1, 6, (12, 1)), [cam.center - rays[0] * 2.0]])
    for radius in (0, 1, 2):
        expected = np.zeros((30, 40), bool)
        uv, z = project(cam.projection, points)
        for (u, v), depth in zip(uv, z):
            if depth > 0:  # the last point is behind the camera: it covers nothing
                x, y = int(np.floor(u)), int(np.floor(v))
                expected[max(y - radius, 0):y + radius + 1, max(x - radius, 0):x + radius + 1] = True
        np.testing.assert_array_equal(covered_pixels(cam, points, radius).reshape(30, 40), expected)


def test_wanted_pixels_drops_background_colour_and_masked_pixels():
    image = np.zeros((2, 3, 3), np.float32)
    image[0, 0] = 0.5
    image[1, 2] = 0.05  # within the tolerance of a black background
    image[0, 1] = 0.9
    fg = np.array([True, False, True, True, True, True])
    np.testing.assert_array_equal(wanted_pixels(image, None, np.zeros(3), 0.1), [1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(wanted_pixels(image, fg, np.zeros(3), 0.1), [1, 0, 0, 0, 0, 0])
    assert wanted_pixels(image, None, None, 0.1).all()


def _uncovered(scene, view, parts, radius, background, config):
    wanted = wanted_pixels(scene.image(view), None, background, config.fill_colour_tolerance)
    for part in parts:
        wanted &= ~coverage(scene.cameras[view], *split_points([part]), radius)
    return int(wanted.sum())


def test_coverage_takes_the_wider_box_around_hole_samples():
    from edgs.init.splats import ReferencePoints

    cam = Camera("c", 40, 30, 50.0, 50.0, 20.0, 15.0, look_at(np.zeros(3), np.array([0.0, 0.0, 4.0]), up=(0, -1, 0)))
    centre = cam.center + cam.camera_to_world[:3, :3] @ np.array([0.0, 0.0, 3.0])  # pixel (20, 15)
    part = ReferencePoints(0, np.stack([centre, centre]), np.zeros(2, np.int64), np.zeros((2, 3)), np.zeros((2, 16, 3)),
                           np.ones(2), np.zeros((2, 0), bool), {"sampled": 1})
    assert coverage(cam, *split_points([part]), 4).sum() == 81 and covered_pixels(cam, part.points[:1]).sum() == 25
    part.stats["sampled"] = 2
    assert coverage(cam, *split_points([part]), 4).sum() == 25
    assert fill_radius(0.027) == 4 and fill_radius(1.0) == COVER_RADIUS  # half of 1 / sqrt(density), rounded up


def test_fill_views_covers_the_least_covered_views_on_the_true_surface(generated):
    scene, world = generated
    cfg = InitConfig(num_references=2, samples_per_reference=1500, fill_holes=0.5, tau_proj_px=0.3, scale_knn=None,
                     use_alpha_mask=False, fill_views=0)
    background = np.zeros(3)
    base, _, _ = matched_gaussians(scene, cfg, False, StageTimer(), background)
    parts, _, _ = matched_gaussians(scene, dataclasses.replace(cfg, fill_views=3), False, StageTimer(), background)
    assert len(parts) == len(base) + 3
    for a, b in zip(base, parts):  # the references' parts are unchanged
        assert a.reference == b.reference and np.array_equal(a.points, b.points)
    refs = {p.reference for p in base}
    radius = fill_radius(hole_density(base, cfg))
    done = list(base)
    others = [v for v in scene.train_ids if v not in refs]
    errors = []
    for part in parts[len(base):]:
        # views in the order of the most uncovered pixels, each counted with the points before it
        counts = {v: _uncovered(scene, v, done, radius, background, cfg) for v in others}
        assert part.reference == max(others, key=lambda v: (counts[v], -v))
        others.remove(part.reference)
        cam = scene.cameras[part.reference]
        uv, z = project(cam.projection, part.points)
        np.testing.assert_allclose(uv, np.stack([part.pixels % cam.width + 0.5, part.pixels // cam.width + 0.5], 1),
                                   atol=1e-5)
        true_depth = world.render(cam, supersample=1)[1].reshape(-1)
        errors.append(np.abs(z / true_depth[part.pixels] - 1))
        assert len(z) > 20
        points = np.concatenate([p.points for p in done])
        assert not covered_pixels(cam, points, COVER_RADIUS)[part.pixels].any()  # only on uncovered pixels
        assert np.all(part.sh[:, 1:] == 0) and part.stats["view_filled"] == len(z)
        before = _uncovered(scene, part.reference, done, radius, background, cfg)
        done.append(part)
        after = _uncovered(scene, part.reference, done, radius, background, cfg)
        assert before - after > 0.4 * min(before, len(z) * (2 * radius + 1) ** 2)  # spread over the holes
    # on the true surface as the references' hole samples are (their gate, a sweep of 16 depths): the median
    # within 4 % of the true depth, most within 10 % (random depths in the sweep: ~30 % median)
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.04 and np.mean(errors < 0.1) > 0.65, (np.median(errors), np.mean(errors < 0.1))


def test_fill_views_in_the_init_report(generated):
    from edgs.init.pipeline import initialize

    scene, _ = generated
    cfg = InitConfig(num_references=2, samples_per_reference=800, fill_views=2)
    result = initialize(scene, cfg, progress=False, background=np.zeros(3))
    added = [s for s in result.info["per_reference"].values() if "view_filled" in s]
    assert len(added) == 2
    assert result.info["matching"]["view_filled"] == sum(s["view_filled"] for s in added) > 0
    with pytest.raises(Exception, match="fill_views"):
        InitConfig(fill_views=-1).validate()
