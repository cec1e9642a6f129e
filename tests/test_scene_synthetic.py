"""The generated scene: analytic ray casting, depth, textures, cameras, in-memory Scene."""
import numpy as np
import pytest

from edgs.scene.raycast import first_hit, first_hit_reference
from edgs.scene.synthetic import (
    generate_scene,
    load_true_cameras,
    load_world,
    make_cameras,
    make_world,
)


@pytest.fixture(scope="module")
def world():
    return make_world(0)


@pytest.fixture(scope="module")
def cameras():
    return make_cameras(16, 96, 72, seed=0)


def test_numba_ray_cast_matches_numpy_reference(world):
    rng = np.random.default_rng(1)
    origins = rng.uniform(-4, 4, (5000, 3)) * [1, 1, 0.6] + [0, 0, 1]  # inside the room, some inside objects
    directions = rng.normal(size=(5000, 3)) * rng.uniform(0.1, 3.0, (5000, 1))  # not unit on purpose
    t_fast, obj_fast, _ = first_hit(world.objects, origins, directions)
    t_ref, obj_ref = first_hit_reference(world.objects, origins, directions)
    assert np.isfinite(t_fast).all()  # the room encloses every ray
    np.testing.assert_allclose(t_fast, t_ref, rtol=1e-10, atol=1e-10)
    assert np.mean(obj_fast == obj_ref) > 0.999  # ties only at object contacts (none here)


def test_depth_back_projects_onto_the_true_surface(world, cameras):
    for cam in cameras[:3]:
        rgb, depth = world.render(cam)
        assert rgb.shape == (72, 96, 3) and depth.shape == (72, 96) and rgb.dtype == np.float32
        assert np.isfinite(depth).all() and (depth > 0).all()
        v, u = np.mgrid[0:72, 0:96]
        cam_pts = np.stack([(u + 0.5 - cam.cx) / cam.fx * depth, (v + 0.5 - cam.cy) / cam.fy * depth, depth], -1).reshape(-1, 3)
        R, t = cam.world_to_camera[:3, :3], cam.world_to_camera[:3, 3]
        world_pts = (cam_pts - t) @ R
        # float32 depth of up to ~9 units: 1e-6 relative
        assert world.distance(world_pts).max() < 2e-5 * depth.max()
        uv, z = cam.project(world_pts)
        np.testing.assert_allclose(uv.reshape(72, 96, 2)[..., 0], u + 0.5, atol=1e-3)


def test_raycast_colour_is_view_independent(world):
    points, rgb = world.sample_surface(500, seed=3, objects_only=True)
    assert world.distance(points).max() < 1e-9
    # look at the same points from two directions (each ray starts 1e-3 off the surface, outside)
    rng = np.random.default_rng(0)
    for _ in range(2):
        d = rng.normal(size=(500, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        start = points + 0.3 * d
        t, col, hit = world.raycast(start, -d)
        hit_pts = start - t[:, None] * d
        same = hit & (np.linalg.norm(hit_pts - points, axis=1) < 1e-7)
        assert same.sum() > 100
        np.testing.assert_allclose(col[same], rgb[same], atol=1e-9)


def test_textures_are_rich_and_colourful(world, cameras):
    rgb, _ = world.render(cameras[0])
    gray = rgb.mean(2)
    grad = np.hypot(np.diff(gray, axis=1)[:-1], np.diff(gray, axis=0)[:, :-1])
    assert np.mean(grad > 0.02) > 0.5  # texture nearly everywhere
    corr = np.corrcoef(rgb.reshape(-1, 3).T)
    assert np.max(np.abs(corr[np.triu_indices(3, 1)])) < 0.9  # channels differ: colourful
    # non-repeating: a 9x9 patch matches itself far better than any other place in the image
    patch = gray[30:39, 40:49]
    scores = []
    for y in range(0, 72 - 9):
        for x in range(0, 96 - 9):
            if abs(y - 30) > 3 or abs(x - 40) > 3:
                scores.append(np.mean((gray[y : y + 9, x : x + 9] - patch) ** 2))
    assert min(scores) > 1e-3


def test_deterministic_from_seed():
    a = make_world(5).render(make_cameras(2, 32, 24, seed=5)[1])[0]
    b = make_world(5).render(make_cameras(2, 32, 24, seed=5)[1])[0]
    c = make_world(6).render(make_cameras(2, 32, 24, seed=5)[1])[0]
    assert np.array_equal(a, b) and not np.allclose(a, c, atol=0.05)


def test_cameras_look_at_the_objects_with_offset_principal_point(cameras):
    names = [c.name for c in cameras]
    assert names == sorted(names) and names[0] == "view_000.png"
    elevations = []
    for cam in cameras:
        assert abs(cam.cx - cam.width / 2) >= 2 and abs(cam.cy - cam.height / 2) >= 2
        uv, z = cam.project(np.zeros((1, 3)))
        assert z[0] > 0 and 0 < uv[0, 0] < cam.width and 0 < uv[0, 1] < cam.height
        cam.validate()
        elevations.append(np.degrees(np.arcsin(cam.center[2] / np.linalg.norm(cam.center))))
    assert max(elevations) - min(elevations) > 20


def test_supersampling_keeps_centre_depth(world, cameras):
    rgb1, d1 = world.render(cameras[2], supersample=1)
    rgb2, d2 = world.render(cameras[2], supersample=2)
    assert np.array_equal(d1, d2)
    assert np.abs(rgb1 - rgb2).mean() < 0.05 and not np.array_equal(rgb1, rgb2)


def test_generate_scene():
    scene, world = generate_scene(n_views=17, width=48, height=36, seed=2)
    assert scene.format == "generated" and scene.test_ids == [0, 8, 16] and len(scene.train_ids) == 14
    assert world.distance(scene.points).max() < 1e-9 and scene.point_colors.dtype == np.uint8
    # every sparse point is seen by at least two training cameras
    seen = np.stack([world.visible(c, scene.points) for c in scene.train_cameras], 1).sum(1)
    assert seen.min() >= 2
    img = scene.image(3)
    assert img.shape == (36, 48, 3) and scene.image(3) is img  # cached
    lo, hi = world.object_bounds
    assert np.all(lo > world.bounds[0]) and np.all(hi < world.bounds[1])


def test_written_scene_metadata(generated_scene_dir):
    root = generated_scene_dir.root
    world = load_world(root)
    cams = load_true_cameras(root)
    assert len(cams) == 24 and cams[5].name == "view_005.png"
    depth = np.load(root / "depth" / "view_005.npy")
    np.testing.assert_array_equal(depth, world.render(cams[5])[1])


def test_scene_make_cli(tmp_path, capsys):
    from edgs.cli import main
    from edgs.scene import load_scene

    out = tmp_path / "made"
    assert main(["scene", "make", str(out), "--views", "9", "--width", "40", "--height", "30", "--seed", "3",
                 "--formats", "colmap,llff", "transforms"]) == 0
    assert {p.name for p in out.iterdir()} >= {"colmap", "llff", "transforms", "depth", "world.json", "cameras.json"}
    truth = load_true_cameras(out)
    scene = load_scene(out / "transforms")
    assert [c.name for c in scene.cameras] == ["images/" + c.name for c in truth]
    assert load_world(out).seed == 3 and len(list((out / "depth").glob("*.npy"))) == 9
    assert main(["scene", "make", str(tmp_path / "bad"), "--formats", "mesh"]) == 2
    assert "mesh" in capsys.readouterr().err
