"""SfM (pycolmap) against the analytic truth of a generated scene: photos, a video, known poses.

The generated world's default textures are smooth (few SIFT features); these tests swap in
higher-frequency solid textures ("rendered with enough texture"). Geometry and cameras are
the generated ones, so world.distance and the true poses stay the reference.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from edgs.scene.cameras import Camera
from edgs.scene.sfm import SfmConfig, run_sfm, umeyama

pycolmap = pytest.importorskip("pycolmap")

WIDTH, HEIGHT = 256, 192


def textured_world(seed: int = 0, f_max: float = 40.0):
    from edgs.scene.shapes import SolidTexture
    from edgs.scene.synthetic import make_world

    world = make_world(seed)
    rng = np.random.default_rng(seed + 5)
    textures = [SolidTexture.random(rng, n_terms=32, f_min=1.0, f_max=f_max) for _ in world.textures]
    return dataclasses.replace(world, textures=textures)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def write_views(folder, world, cameras):
    import imageio.v2 as imageio

    folder.mkdir(parents=True, exist_ok=True)
    for camera in cameras:
        imageio.imwrite(folder / camera.name, to_uint8(world.render(camera, supersample=1)[0]))


def rotation_errors_deg(reconstruction, true_cameras: dict[str, Camera]) -> np.ndarray:
    """Per registered image: angle between estimated and true rotation after the Umeyama
    similarity that maps estimated camera centres onto the true ones."""
    names, estimated = [], []
    for image in reconstruction.images.values():
        if image.has_pose:
            m = np.eye(4)
            m[:3] = image.cam_from_world().matrix()
            names.append(image.name)
            estimated.append(m)
    truth = [true_cameras[n].world_to_camera for n in names]
    c_est = np.stack([-e[:3, :3].T @ e[:3, 3] for e in estimated])
    c_true = np.stack([-t[:3, :3].T @ t[:3, 3] for t in truth])
    _, R, _ = umeyama(c_est, c_true)  # x_true ~ s R x_est + t
    errors = []
    for e, t in zip(estimated, truth):
        delta = e[:3, :3] @ R.T @ t[:3, :3].T  # identity when the orientation is right
        errors.append(np.degrees(np.arccos(np.clip((np.trace(delta) - 1) / 2, -1, 1))))
    return np.array(errors)


def test_umeyama_recovers_a_known_similarity():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 3))
    R = Rotation.from_rotvec([0.3, -1.1, 0.5]).as_matrix()
    y = 2.5 * x @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = umeyama(x, y)
    assert s == pytest.approx(2.5, rel=1e-10)
    np.testing.assert_allclose(R_est, R, atol=1e-10)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-10)


def test_sfm_on_photos_registers_and_recovers_rotations(tmp_path):
    from edgs.scene.synthetic import make_cameras

    world = textured_world()
    cameras = make_cameras(24, WIDTH, HEIGHT, seed=0)  # principal point 2-4 px off centre
    write_views(tmp_path / "photos", world, cameras)
    out = tmp_path / "scene"
    config = SfmConfig(num_threads=2, refine_principal_point=True)
    report = run_sfm(tmp_path / "photos", out, config)

    assert report.num_registered >= 0.9 * len(cameras), report.summary()
    saved = json.loads((out / "sfm_report.json").read_text())
    assert saved["num_registered"] == report.num_registered
    assert 0 < saved["mean_reprojection_error_px"] < 1.0
    reconstruction = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert reconstruction.num_reg_images() == report.num_registered
    errors = rotation_errors_deg(reconstruction, {c.name: c for c in cameras})
    print(report.summary(), f"\nmax rotation error {errors.max():.3f} deg")
    assert errors.max() < 1.0, errors
    # undistorted pinhole images are what the sparse model describes
    for image in reconstruction.images.values():
        assert (out / "images" / image.name).is_file()
    assert all(cam.model.name in ("PINHOLE", "SIMPLE_PINHOLE") for cam in reconstruction.cameras.values())
    # and it is a scene that training reads
    from edgs.scene.loaders import load_scene

    scene = load_scene(out)
    assert len(scene.cameras) == report.num_registered and len(scene.points) == report.num_points3d
    assert scene.image(0).shape == (scene.cameras[0].height, scene.cameras[0].width, 3)


def _video_cameras(n: int) -> list[Camera]:
    """A smooth 100-degree arc at 20 degrees elevation, like a hand-held walk around."""
    import math

    from edgs.scene.cameras import look_at
    from edgs.scene.synthetic import make_cameras

    template = make_cameras(1, WIDTH, HEIGHT, seed=0, principal_offset_px=(0, 0))[0]
    cams = []
    for i in range(n):
        azimuth = math.radians(10 + 100 * i / (n - 1))
        elevation = math.radians(20)
        centre = 3.2 * np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth),
                                 math.sin(elevation)])
        cams.append(dataclasses.replace(template, name=f"t{i:03d}", world_to_camera=look_at(centre, np.zeros(3))))
    return cams


def test_sfm_on_a_video_skips_blurred_frames(tmp_path):
    import cv2
    import imageio.v2 as imageio

    from edgs.app.video import sfm_from_video

    world = textured_world()
    n_frames, k = 32, 16  # 16 segments of 2 frames
    cameras = _video_cameras(n_frames)
    blurred = {1, 4, 9, 12, 17, 22, 27, 30}  # in 8 different segments
    video = tmp_path / "walk.mp4"
    writer = imageio.get_writer(str(video), format="FFMPEG", fps=10, codec="libx264", quality=10,
                                pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error")
    for i, camera in enumerate(cameras):
        frame = world.render(camera, supersample=1)[0]
        if i in blurred:
            frame = cv2.GaussianBlur(frame, (0, 0), 2.5)
        writer.append_data(to_uint8(frame))
    writer.close()

    out = tmp_path / "scene"
    report = sfm_from_video(video, out, SfmConfig(num_threads=2, matcher="sequential", sequential_overlap=5), k,
                            spread="time")
    info = json.loads((out / "video_frames.json").read_text())
    assert info["num_frames"] == n_frames and info["selected"] == k
    assert len(info["indices"]) == k and not (set(info["indices"]) & blurred), info["indices"]
    # one frame per segment
    assert [i // 2 for i in info["indices"]] == list(range(k))
    assert report.mode == "video" and report.matcher == "sequential"
    assert report.num_registered >= 0.9 * k, report.summary()

    reconstruction = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    truth = {f"frame_{i:05d}.png": cameras[i] for i in info["indices"]}
    errors = rotation_errors_deg(reconstruction, truth)
    print(report.summary(), f"\nmax rotation error {errors.max():.3f} deg")
    assert errors.max() < 1.0, errors


def test_known_poses_points_lie_on_the_true_surface(tmp_path, capsys):
    """`edgs sfm SCENE --known-poses` on a COLMAP scene without points: the triangulated
    points lie on the true surface, the poses and intrinsics are the given ones, and
    load_scene reads the result."""
    from edgs.cli import main
    from edgs.scene.loaders import load_scene
    from edgs.scene.synthetic import make_cameras
    from edgs.scene.formats.colmap import write_colmap

    world = textured_world()
    cameras = make_cameras(16, WIDTH, HEIGHT, seed=0)
    images = [world.render(c, supersample=1)[0] for c in cameras]
    write_colmap(tmp_path / "posed", cameras, images, np.zeros((0, 3)), np.zeros((0, 3), np.uint8),
                 np.zeros((0, len(cameras)), bool))
    out = tmp_path / "triangulated"
    code = main(["sfm", str(tmp_path / "posed"), "--known-poses", "--out", str(out), "--threads", "2"])
    assert code == 0, capsys.readouterr().err
    report = json.loads((out / "sfm_report.json").read_text())
    assert report["mode"] == "known_poses"

    scene = load_scene(out)
    assert len(scene.points) == report["num_points3d"] >= 200
    distance = world.distance(scene.points)
    print(f"{len(distance)} points, distance to surface median {np.median(distance):.5f}, "
          f"90th percentile {np.percentile(distance, 90):.5f} (cameras at ~3.2)")
    scale = 3.2  # camera distance from the objects
    assert np.median(distance) < 0.002 * scale, np.median(distance)
    assert np.mean(distance < 0.01 * scale) > 0.9
    by_name = {c.name: c for c in cameras}
    assert sorted(c.name for c in scene.cameras) == sorted(by_name)
    for camera in scene.cameras:
        truth = by_name[camera.name]
        np.testing.assert_allclose(camera.world_to_camera, truth.world_to_camera, atol=1e-9)
        np.testing.assert_allclose([camera.fx, camera.fy, camera.cx, camera.cy],
                                   [truth.fx, truth.fy, truth.cx, truth.cy], atol=1e-9)
    np.testing.assert_allclose(scene.image(0), images[[c.name for c in cameras].index(scene.cameras[0].name)],
                               atol=1 / 255 + 1e-6)


@pytest.mark.shared
def test_sfm_on_real_photos_matches_the_published_poses(shared_scenes, tmp_path):
    """fern (LLFF, 20 real photos at 504x378): all register, rotations agree with LLFF's poses."""
    from edgs.scene.loaders import load_scene

    fern = shared_scenes / "fern"
    if not (fern / "images_8").is_dir():
        pytest.skip("../shared/scenes/fern/images_8 not present")
    report = run_sfm(fern / "images_8", tmp_path / "fern", SfmConfig(num_threads=2))
    truth = load_scene(fern, data_factor=8)
    assert report.num_registered >= 0.9 * len(truth.cameras), report.summary()
    assert report.mean_reprojection_error_px < 1.5
    reconstruction = pycolmap.Reconstruction(str(tmp_path / "fern" / "sparse" / "0"))
    errors = rotation_errors_deg(reconstruction, {c.name: c for c in truth.cameras})
    print(report.summary(), f"\nmax rotation error vs LLFF poses {errors.max():.3f} deg")
    assert errors.max() < 1.0, errors


def test_global_mapping_recovers_the_video_path(tmp_path):
    """GLOMAP (pycolmap.global_mapping) on ordered frames: every frame registered, rotations < 1 degree."""
    world = textured_world()
    cameras = [dataclasses.replace(c, name=f"{c.name}.png") for c in _video_cameras(16)]
    write_views(tmp_path / "frames", world, cameras)
    out = tmp_path / "scene"
    report = run_sfm(tmp_path / "frames", out, SfmConfig(num_threads=2, mapper="global", matcher="sequential",
                                                          sequential_overlap=5), ordered=True)
    assert report.num_registered >= 15, report.summary()
    reconstruction = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    errors = rotation_errors_deg(reconstruction, {c.name: c for c in cameras})
    assert errors.max() < 1.0, errors
    with pytest.raises(Exception, match="unknown mapper"):
        run_sfm(tmp_path / "frames", tmp_path / "bad", SfmConfig(mapper="hierarchical"))
