"""Loaders on the generated scene written in every format, checked against the analytic truth."""
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from edgs.scene import load_scene
from edgs.scene.loaders import detect_format
from edgs.scene.synthetic import write_scene


def _truth_by_stem(gen):
    return {Path(c.name).stem: c for c in gen.cameras}


def _surface_points(gen, n=400):
    return gen.world.sample_surface(n, seed=11, objects_only=True)[0]


def _check_projections(scene, gen, offset=(0.0, 0.0), scale=1.0, tol=1e-3):
    truth = _truth_by_stem(gen)
    points = _surface_points(gen)
    assert len(scene.cameras) == len(truth)
    for cam in scene.cameras:
        true_cam = truth[Path(cam.name).stem]
        uv, z = cam.project(points)
        uv_true, z_true = true_cam.project(points)
        expected = (uv_true - np.asarray(offset)) * scale
        assert np.abs(uv - expected).max() < tol, cam.name
        np.testing.assert_allclose(cam.world_to_camera, true_cam.world_to_camera, atol=1e-9)
        np.testing.assert_allclose(z, z_true, rtol=1e-9)
        assert cam.distortion_model == "none"


@pytest.mark.parametrize("fmt", ["colmap", "blender", "transforms"])
def test_each_format_projects_like_the_true_cameras(generated_scene_dir, fmt):
    folder = generated_scene_dir.root / fmt
    assert detect_format(folder) == fmt
    scene = load_scene(folder)
    assert scene.format == fmt
    _check_projections(scene, generated_scene_dir)
    # split: every 8th view in name order, from the dataset's own test file for blender
    test_stems = sorted(Path(scene.cameras[i].name).stem for i in scene.test_ids)
    assert test_stems == ["view_000", "view_008", "view_016"]
    assert len(scene.train_ids) == 21
    # images: the written renders (8-bit) of the true cameras
    i = scene.train_ids[2]
    truth = _truth_by_stem(generated_scene_dir)[Path(scene.cameras[i].name).stem]
    expected = generated_scene_dir.world.render(truth)[0]
    assert np.abs(scene.image(i) - expected).max() <= 0.5 / 255 + 1e-6
    assert scene.image(i) is scene.image(i)
    if fmt in ("colmap", "transforms"):
        assert scene.points is not None and len(scene.points) > 1000
        assert generated_scene_dir.world.distance(scene.points).max() < 1e-5


def test_llff_projects_like_the_true_cameras_after_its_crop(generated_scene_dir):
    folder = generated_scene_dir.root / "llff"
    crop = json.loads((folder / "crop.json").read_text())
    scene = load_scene(folder)
    assert scene.format == "llff"
    cam = scene.cameras[0]
    assert (cam.cx, cam.cy) == (cam.width / 2, cam.height / 2)
    assert cam.width == 128 - crop["left"] - crop["right"] and cam.height == 96 - crop["top"] - crop["bottom"]
    _check_projections(scene, generated_scene_dir, offset=(crop["left"], crop["top"]))
    assert [Path(scene.cameras[i].name).stem for i in scene.test_ids] == ["view_000", "view_008", "view_016"]
    assert generated_scene_dir.world.distance(scene.points).max() < 1e-9  # sparse/0/points3D.bin alone


def test_data_factor_two_projects_to_half_pixels(generated_scene_dir):
    scene = load_scene(generated_scene_dir.root / "colmap", data_factor=2)
    assert (scene.cameras[0].width, scene.cameras[0].height) == (64, 48)
    _check_projections(scene, generated_scene_dir, scale=0.5)
    for fmt in ("blender", "transforms"):
        _check_projections(load_scene(generated_scene_dir.root / fmt, data_factor=2), generated_scene_dir, scale=0.5)
    full = load_scene(generated_scene_dir.root / "colmap")
    i = scene.train_ids[0]
    box_mean = full.image(i).reshape(48, 2, 64, 2, 3).mean(axis=(1, 3))  # area filter, independent of cv2
    np.testing.assert_allclose(scene.image(i), box_mean, atol=1e-5)


def test_data_factor_uses_existing_images_n(generated_scene_dir, tmp_path):
    root = tmp_path / "llff"
    shutil.copytree(generated_scene_dir.root / "llff", root)
    (root / "images_2").mkdir()
    for p in sorted((root / "images").iterdir()):
        img = cv2.imread(str(p))
        cv2.imwrite(str(root / "images_2" / p.name), cv2.resize(img, (61, 46), interpolation=cv2.INTER_AREA))
    shutil.rmtree(root / "images")
    crop = json.loads((root / "crop.json").read_text())
    scene = load_scene(root, data_factor=2)
    cam = scene.cameras[0]
    assert (cam.width, cam.height) == (61, 46)
    w_full, h_full = 128 - crop["left"] - crop["right"], 96 - crop["top"] - crop["bottom"]
    sx, sy = 61 / w_full, 46 / h_full
    truth = _truth_by_stem(generated_scene_dir)["view_003"]
    points = _surface_points(generated_scene_dir)
    uv = scene.cameras[3].project(points)[0]
    uv_true = (truth.project(points)[0] - [crop["left"], crop["top"]]) * [sx, sy]
    assert np.abs(uv - uv_true).max() < 1e-3


def test_colmap_text_and_rig_frame_layouts(generated_scene_dir, tmp_path):
    import pycolmap

    recon = pycolmap.Reconstruction(str(generated_scene_dir.root / "colmap" / "sparse" / "0"))
    for kind in ("text", "binary"):
        root = tmp_path / kind
        (root / "sparse" / "0").mkdir(parents=True)
        (root / "images").symlink_to(generated_scene_dir.root / "colmap" / "images")
        (recon.write_text if kind == "text" else recon.write_binary)(str(root / "sparse" / "0"))
        written = {p.name for p in (root / "sparse" / "0").iterdir()}
        assert ({"rigs.txt", "frames.txt"} if kind == "text" else {"rigs.bin", "frames.bin"}) <= written
        scene = load_scene(root)
        _check_projections(scene, generated_scene_dir)
        assert len(scene.points) == recon.num_points3D()


def test_background_composites_alpha(generated_scene_dir, tmp_path):
    root = tmp_path / "blender"
    shutil.copytree(generated_scene_dir.root / "blender", root)
    path = root / "train" / "view_001.png"
    rgba = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    rgba[:10, :10, 3] = 0
    rgba[10:20, :10, 3] = 128
    cv2.imwrite(str(path), rgba)
    for background in ((1.0, 1.0, 1.0), (0.0, 0.0, 0.0)):
        scene = load_scene(root, background=background)
        i = [c.name for c in scene.cameras].index("train/view_001.png")
        img = scene.image(i)
        np.testing.assert_allclose(img[:10, :10], np.broadcast_to(background, (10, 10, 3)))
        rgb = rgba[10:20, :10, 2::-1] / 255.0
        np.testing.assert_allclose(img[10:20, :10], rgb * 128 / 255 + np.asarray(background) * 127 / 255, atol=1e-6)


@pytest.fixture(scope="module")
def distorted_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("distorted")
    write_scene(root, n_views=8, width=128, height=96, seed=0, formats=("colmap", "transforms"),
                distortion=(-0.18, 0.04, 0.002, -0.003))
    return root


@pytest.mark.parametrize("fmt", ["colmap", "transforms"])
def test_undistortion_matches_the_pinhole_rendering(distorted_scene, generated_scene_dir, fmt, tmp_path):
    from edgs.scene.synthetic import load_true_cameras, load_world

    world = load_world(distorted_scene)
    truth = {c.name: c for c in load_true_cameras(distorted_scene)}
    scene = load_scene(distorted_scene / fmt, cache_dir=tmp_path / "cache")
    for k in (1, 5):
        cam = scene.cameras[k]
        true_cam = truth[Path(cam.name).name]
        assert cam.distortion_model == "none" and (cam.width, cam.height) == (128, 96)
        np.testing.assert_allclose(cam.world_to_camera, true_cam.world_to_camera, atol=1e-9)
        # the undistorted image is the analytic pinhole rendering of the loaded camera
        img = scene.image(k)
        reference = world.render(cam)[0]
        inner = (slice(4, -4), slice(4, -4))
        err = np.abs(img - reference)[inner].mean()
        assert err < 0.03, err
        shift, _ = cv2.phaseCorrelate(img.mean(2)[inner].astype(np.float64), reference.mean(2)[inner].astype(np.float64))
        assert np.hypot(*shift) < 0.5, shift
        # locally too: each quadrant is aligned with the pinhole projection within 0.5 px
        gray, ref = img.mean(2).astype(np.float64), reference.mean(2).astype(np.float64)
        for ys in (slice(2, 48), slice(48, 94)):
            for xs in (slice(2, 64), slice(64, 126)):
                shift, _ = cv2.phaseCorrelate(gray[ys, xs], ref[ys, xs])
                assert np.hypot(*shift) < 0.5, (ys, xs, shift)
    # cached on disk; a second load reads the cache and gives the same pixels
    cached = list((tmp_path / "cache").glob("*.png"))
    assert len(cached) == 2
    again = load_scene(distorted_scene / fmt, cache_dir=tmp_path / "cache")
    np.testing.assert_allclose(again.image(5), scene.image(5), atol=1e-4)
    if fmt == "colmap":  # data factor 2: the lens is rescaled, then undistorted at 64x48
        half = load_scene(distorted_scene / fmt, cache_dir=tmp_path / "cache", data_factor=2)
        cam, full = half.cameras[5], scene.cameras[5]
        np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], np.array([full.fx, full.fy, full.cx, full.cy]) / 2)
        img, reference = half.image(5), world.render(cam)[0]
        assert img.shape == (48, 64, 3) and np.abs(img - reference)[3:-3, 3:-3].mean() < 0.04
        shift, _ = cv2.phaseCorrelate(img.mean(2).astype(np.float64), reference.mean(2).astype(np.float64))
        assert np.hypot(*shift) < 0.25  # 0.5 px at full resolution


def test_fisheye_and_full_opencv_models_are_undistorted(tmp_path):
    """OPENCV_FISHEYE (rendered through the fisheye model) and FULL_OPENCV (same lens as OPENCV)."""
    import pycolmap

    from edgs.scene.synthetic import load_true_cameras, load_world

    root = tmp_path / "fisheye"
    write_scene(root, n_views=3, width=96, height=72, formats=("colmap",), n_points=50,
                distortion=(0.05, -0.01, 0.002, 0.0), distortion_model="fisheye")
    world = load_world(root)
    scene = load_scene(root / "colmap", cache_dir=tmp_path / "cache", test_every=0)
    cam = scene.cameras[1]
    np.testing.assert_allclose(cam.world_to_camera, load_true_cameras(root)[1].world_to_camera, atol=1e-9)
    img, reference = scene.image(1), world.render(cam)[0]
    assert np.abs(img - reference)[3:-3, 3:-3].mean() < 0.03
    shift, _ = cv2.phaseCorrelate(img.mean(2).astype(np.float64), reference.mean(2).astype(np.float64))
    assert np.hypot(*shift) < 0.5

    # FULL_OPENCV with k3..k6 = 0 is the same lens as OPENCV: same undistorted camera
    opencv_root = tmp_path / "opencv"
    write_scene(opencv_root, n_views=3, width=96, height=72, formats=("colmap",), n_points=50,
                distortion=(-0.1, 0.02, 0.001, 0.001))
    recon = pycolmap.Reconstruction(str(opencv_root / "colmap" / "sparse" / "0"))
    base = load_scene(opencv_root / "colmap", cache_dir=tmp_path / "cache", test_every=0)
    cam0 = recon.cameras[1]
    recon.cameras[1] = pycolmap.Camera(model="FULL_OPENCV", width=cam0.width, height=cam0.height,
                                       params=list(cam0.params) + [0.0] * 4, camera_id=1)
    full = tmp_path / "full"
    (full / "sparse" / "0").mkdir(parents=True)
    (full / "images").symlink_to(opencv_root / "colmap" / "images")
    recon.write(str(full / "sparse" / "0"))
    assert "FULL_OPENCV" in str(pycolmap.Reconstruction(str(full / "sparse" / "0")).cameras[1])
    other = load_scene(full, cache_dir=tmp_path / "cache", test_every=0)
    c1, c2 = base.cameras[2], other.cameras[2]
    np.testing.assert_allclose([c1.fx, c1.fy, c1.cx, c1.cy], [c2.fx, c2.fy, c2.cx, c2.cy], rtol=1e-9)
    np.testing.assert_allclose(base.image(2), other.image(2), atol=1e-4)


def test_transforms_per_frame_intrinsics_and_camera_angle(generated_scene_dir, tmp_path):
    root = tmp_path / "transforms"
    shutil.copytree(generated_scene_dir.root / "transforms", root)
    meta = json.loads((root / "transforms.json").read_text())
    fx = meta.pop("fl_x")
    meta.pop("fl_y")
    meta["camera_angle_x"] = 2 * np.arctan(128 / (2 * fx))  # instant-ngp style
    meta["frames"][4].update(fl_x=150.0, fl_y=151.0, cx=60.0, cy=50.0)
    (root / "transforms.json").write_text(json.dumps(meta))
    scene = load_scene(root)
    by_name = {c.name: c for c in scene.cameras}
    c4, c5 = by_name["images/view_004.png"], by_name["images/view_005.png"]
    assert (c4.fx, c4.fy, c4.cx, c4.cy) == (150.0, 151.0, 60.0, 50.0)
    np.testing.assert_allclose([c5.fx, c5.fy], fx, rtol=1e-12)
    assert (c5.cx, c5.cy) == (generated_scene_dir.cameras[5].cx, generated_scene_dir.cameras[5].cy)


def test_colmap_split_file_is_honoured(generated_scene_dir, tmp_path):
    """`edgs sfm --known-poses` writes split.json; the COLMAP loader must use it instead of every-8th."""
    import json
    import shutil

    from edgs.scene import load_scene

    root = tmp_path / "colmap"
    shutil.copytree(generated_scene_dir.root / "colmap", root)
    names = sorted(c.name for c in load_scene(root).cameras)
    test = names[1:4]
    (root / "split.json").write_text(json.dumps({"train": [n for n in names if n not in test], "test": test}))
    scene = load_scene(root)
    assert [scene.cameras[i].name for i in scene.test_ids] == test
    assert len(scene.train_ids) == len(names) - 3
    (root / "split.json").write_text("{not json")
    with pytest.raises(Exception, match="split.json"):
        load_scene(root)
