"""Loaders on the real scenes in ../shared/scenes (skipped when absent)."""
import numpy as np
import pytest

from edgs.scene import load_scene

pytestmark = pytest.mark.shared


def test_lego_blender(shared_scenes):
    scene = load_scene(shared_scenes / "lego")
    assert scene.format == "blender" and len(scene.train_ids) == 100 and len(scene.test_ids) == 200
    assert all(scene.cameras[i].name.startswith("test/") for i in scene.test_ids)
    cam = scene.cameras[scene.train_ids[0]]
    assert (cam.width, cam.height) == (800, 800)
    np.testing.assert_allclose(cam.fx, 400 / np.tan(0.6911112070083618 / 2), rtol=1e-12)
    assert (cam.cx, cam.cy) == (400.0, 400.0)
    # every camera looks at the origin (the object): it projects near the image centre, in front
    for cam in scene.cameras:
        uv, z = cam.project(np.zeros((1, 3)))
        assert z[0] > 2.0 and np.abs(uv[0] - 400).max() < 40
    # transparent background composited onto white; the object is not white
    img = scene.image(scene.train_ids[0])
    assert img.shape == (800, 800, 3)
    np.testing.assert_allclose(img[:5, :5], 1.0)
    assert img[350:450, 350:450].mean() < 0.9
    black = load_scene(shared_scenes / "lego", background=(0, 0, 0))
    assert black.image(black.train_ids[0])[:5, :5].max() == 0.0


def test_fern_llff(shared_scenes):
    scene = load_scene(shared_scenes / "fern", data_factor=8)
    assert scene.format == "llff" and len(scene.cameras) == 20
    assert [scene.cameras[i].name for i in scene.test_ids] == ["image000.png", "image008.png", "image016.png"]
    cam = scene.cameras[0]
    assert (cam.width, cam.height) == (504, 378) and scene.image(0).shape == (378, 504, 3)
    np.testing.assert_allclose([cam.fx, cam.fy], 3260.5263 * 504 / 4032, rtol=1e-5)
    assert (cam.cx, cam.cy) == (252.0, 189.0)
    four = load_scene(shared_scenes / "fern", data_factor=4)
    assert (four.cameras[0].width, four.cameras[0].height) == (1008, 756)
    np.testing.assert_allclose(four.cameras[0].fx, 2 * cam.fx, rtol=1e-12)
    # forward facing: the sparse points (same world frame as the poses) are in front of every camera
    # and mostly project inside the images
    assert len(scene.points) == 10091
    for cam in scene.cameras:
        uv, z = cam.project(scene.points)
        assert np.mean(z > 0) > 0.99
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 504) & (uv[:, 1] >= 0) & (uv[:, 1] < 378) & (z > 0)
        assert inside.mean() > 0.5


def test_dtu_colmap_reprojection(shared_scenes):
    import pycolmap

    root = shared_scenes / "dtu_scan24"
    scene = load_scene(root)
    assert scene.format == "colmap" and len(scene.cameras) == 49 and len(scene.test_ids) == 7
    assert len(scene.points) == 2660
    assert all((c.width, c.height) == (384, 384) for c in scene.cameras)
    centre = np.array([43.0, -19.0, 614.0])  # the documented object location (mm, SOURCE.txt)
    for cam in scene.cameras:  # ... projects to about (200, 198) px in every view (SOURCE.txt)
        uv, z = cam.project(centre[None])
        assert z[0] > 0 and np.abs(uv[0] - [200, 198]).max() < 8
    by_name = {c.name: c for c in scene.cameras}
    recon = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    errors = []
    for image in recon.images.values():
        cam = by_name[image.name]
        obs = [(p.xy, recon.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        xy = np.array([o[0] for o in obs])
        uv, z = cam.project(np.array([o[1] for o in obs]))
        assert (z > 0).all() and (uv >= 0).all() and (uv < 384).all()
        errors.append(np.linalg.norm(uv - xy, axis=1))
    errors = np.concatenate(errors)
    assert np.mean(errors) < 1.0 and np.percentile(errors, 99) < 4.0
