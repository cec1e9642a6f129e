"""Camera paths (orbit, spiral, train interpolation) and `edgs render` to an mp4 + PNGs."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from edgs.app.camera_paths import focus_point, interpolate_path, look_at, orbit_path, spiral_path, up_vector
from edgs.gaussians import Gaussians
from edgs.scene.cameras import Camera


def ring_cameras(n: int = 8, radius: float = 4.0, height: float = 1.0, target=(0.3, -0.2, 0.1), size=(64, 48)):
    """Cameras on a horizontal ring (world up = +z) looking at `target`."""
    w, h = size
    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        centre = np.asarray(target) + np.array([radius * np.cos(a), radius * np.sin(a), height])
        cams.append(Camera(f"c{i:02d}.png", w, h, 50.0, 50.0, w / 2, h / 2, look_at(centre, target, np.array([0, 0, 1.0]))))
    return cams


def test_focus_point_and_up_vector():
    cams = ring_cameras()
    np.testing.assert_allclose(focus_point(cams), [0.3, -0.2, 0.1], atol=1e-9)
    np.testing.assert_allclose(up_vector(cams), [0.0, 0.0, 1.0], atol=0.25)  # cameras look slightly down
    assert np.dot(up_vector(cams), [0, 0, 1]) > 0.97


@pytest.mark.parametrize("make", [orbit_path, spiral_path])
def test_orbit_and_spiral_look_at_the_centre(make):
    cams = ring_cameras()
    target = np.array([0.3, -0.2, 0.1])
    path = make(cams, 30, width=32, height=24)
    assert len(path) == 30 and all((c.width, c.height) == (32, 24) for c in path)
    assert path[0].fx == pytest.approx(25.0)  # intrinsics scaled with the size
    horizontal = []
    for c in path:
        uv, z = c.project(target[None])
        np.testing.assert_allclose(uv[0], [c.cx, c.cy], atol=1e-6)  # the centre stays in the middle
        assert z[0] > 0
        offset = c.center - target
        horizontal.append(np.linalg.norm(offset[:2]))
        R = c.world_to_camera[:3, :3]
        assert R[1] @ np.array([0, 0, 1.0]) < 0  # image "down" points down in the world
    np.testing.assert_allclose(horizontal, 4.0, rtol=1e-6)  # the cameras' radius
    heights = [c.center[2] - target[2] for c in path]
    if make is orbit_path:
        np.testing.assert_allclose(heights, 1.0, atol=1e-9)
    # the first frame starts at the first camera's azimuth
    first = path[0].center - target
    np.testing.assert_allclose(first[:2] / np.linalg.norm(first[:2]), [1.0, 0.0], atol=1e-9)


def test_train_path_interpolates_the_cameras_smoothly():
    from scipy.spatial.transform import Rotation

    cams = ring_cameras(6)[:4]  # a quarter... of a hexagon: 4 cameras, 60 degrees apart
    path = interpolate_path(cams, 61)
    np.testing.assert_allclose(path[0].world_to_camera, cams[0].world_to_camera, atol=1e-9)
    np.testing.assert_allclose(path[-1].world_to_camera, cams[-1].world_to_camera, atol=1e-9)
    # every key camera is passed through (equal gaps -> at frames 0, 20, 40, 60)
    for k, frame in zip(range(4), (0, 20, 40, 60)):
        np.testing.assert_allclose(path[frame].world_to_camera, cams[k].world_to_camera, atol=1e-6)
    steps = [Rotation.from_matrix(a.world_to_camera[:3, :3] @ b.world_to_camera[:3, :3].T).magnitude()
             for a, b in zip(path[:-1], path[1:])]
    np.testing.assert_allclose(steps, np.radians(3.0), rtol=1e-6)  # slerp: constant angular speed
    for c in path:
        R = c.world_to_camera[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def splats_at(points, colours, scale=0.25) -> Gaussians:
    means = torch.tensor(np.asarray(points), dtype=torch.float32)
    rgb = torch.tensor(np.asarray(colours), dtype=torch.float32)
    return Gaussians.create(means, rgb, torch.full((len(means),), scale), opacity=0.99, sh_degree=1)


def write_run(run_dir, gaussians, cameras) -> None:
    from edgs.io.ply import write_ply
    from edgs.scene.writers import camera_to_dict

    write_ply(run_dir / "point_cloud.ply", gaussians)
    (run_dir / "cameras.json").write_text(json.dumps({"cameras": [camera_to_dict(c) for c in cameras]}))


def test_render_command_writes_video_and_frames(tmp_path):
    import imageio.v2 as imageio

    from edgs.cli import main

    target = np.array([0.3, -0.2, 0.1])
    cams = ring_cameras(target=target)
    run = tmp_path / "run"
    run.mkdir()
    write_run(run, splats_at([target], [[1.0, 1.0, 1.0]]), cams)  # one white blob at the centre
    out = tmp_path / "videos" / "orbit.mp4"
    code = main(["render", str(run), "--path", "orbit", "--out", str(out), "--frames", "12", "--fps", "10",
                 "--png-dir", str(tmp_path / "frames"), "--width", "64", "--height", "48", "--device", "cpu"])
    assert code == 0
    reader = imageio.get_reader(str(out), format="FFMPEG")
    frames = [np.asarray(f) for f in reader]
    assert reader.get_meta_data()["fps"] == pytest.approx(10)
    reader.close()
    assert len(frames) == 12 and all(f.shape == (48, 64, 3) for f in frames)
    pngs = sorted((tmp_path / "frames").glob("frame_*.png"))
    assert len(pngs) == 12
    assert not list(tmp_path.glob("videos/.*tmp*")) and not list(tmp_path.glob(".frames.tmp-*"))
    for png, frame in zip(pngs, frames):
        image = np.asarray(imageio.imread(png)).astype(float)
        assert image.shape == (48, 64, 3)
        assert np.abs(image - frame).mean() < 6  # the mp4 holds the same pictures (lossy)
        # the orbit looks at the scene centre: the white blob is in the image centre
        weight = image.mean(axis=2)
        ys, xs = np.mgrid[0:48, 0:64] + 0.5
        centroid = np.array([(weight * xs).sum(), (weight * ys).sum()]) / weight.sum()
        np.testing.assert_allclose(centroid, [32, 24], atol=1.5)
        assert weight.max() > 200 and weight[0, 0] < 5  # black background around a bright blob


def test_render_train_path_starts_at_the_first_camera(tmp_path):
    import imageio.v2 as imageio

    from edgs.app.render_video import render_frame, render_run

    cams = ring_cameras(6)
    rng = np.random.default_rng(0)
    gaussians = splats_at(rng.normal(size=(40, 3)) * 0.6, rng.random((40, 3)), scale=0.15)
    run = tmp_path / "run"
    run.mkdir()
    write_run(run, gaussians, cams)
    result = render_run(run, path="train", out=tmp_path / "train.mp4", frames=7, fps=5, png_dir=tmp_path / "png")
    assert result["frames"] == 7 and (result["width"], result["height"]) == (64, 48)
    first = np.asarray(imageio.imread(tmp_path / "png" / "frame_00000.png"))
    last = np.asarray(imageio.imread(tmp_path / "png" / "frame_00006.png"))
    expected_first = render_frame(gaussians, sorted(cams, key=lambda c: c.name)[0])
    expected_last = render_frame(gaussians, sorted(cams, key=lambda c: c.name)[-1])
    assert np.abs(first.astype(int) - expected_first).max() <= 1
    assert np.abs(last.astype(int) - expected_last).max() <= 1
    assert np.abs(first.astype(int) - last).mean() > 3  # different views, not a constant image


@pytest.mark.parametrize("make", [orbit_path, spiral_path])
def test_forward_facing_paths_stay_in_front_of_the_scene(make):
    from edgs.app.camera_paths import is_forward_facing

    # an LLFF-like capture: a 3x3 grid of cameras in the plane z = -5 looking at the origin
    grid = [np.array([x, y, -5.0]) for x in (-0.5, 0.0, 0.5) for y in (-0.3, 0.0, 0.3)]
    cams = [Camera(f"f{i}.png", 64, 48, 50, 50, 32, 24, look_at(c, np.zeros(3), np.array([0, -1.0, 0])))
            for i, c in enumerate(grid)]
    assert is_forward_facing(cams) and not is_forward_facing(ring_cameras())
    path = make(cams, 24)
    for c in path:
        assert c.center[2] < -4.0  # never behind or beside the scene
        assert abs(c.center[0]) <= 0.5 + 1e-9 and abs(c.center[1]) <= 0.3 + 1e-9
        uv, z = c.project(np.zeros((1, 3)))
        np.testing.assert_allclose(uv[0], [32, 24], atol=1e-6)  # looking at the focus point
        assert z[0] > 0
    xs = [c.center[0] for c in path]
    assert max(xs) - min(xs) > 0.8  # it does move across the captured range


@pytest.mark.parametrize("spec, expected", [("white", 255), ("black", 0), ("0.5,0.5,0.5", 128), ("auto", 0)])
def test_render_uses_the_runs_background(tmp_path, spec, expected):
    import imageio.v2 as imageio

    from edgs.app.render_video import render_run

    cams = ring_cameras(4)
    run = tmp_path / "run"
    run.mkdir()
    write_run(run, splats_at([[0.3, -0.2, 0.1]], [[1.0, 0.0, 0.0]], scale=0.05), cams)
    (run / "config.json").write_text(json.dumps({"background": spec}))  # trainer's setting, no scene
    render_run(run, path="orbit", out=tmp_path / "v.mp4", frames=1, png_dir=tmp_path / "png", progress=False)
    frame = np.asarray(imageio.imread(tmp_path / "png" / "frame_00000.png"))
    assert np.abs(frame[0, 0].astype(int) - expected).max() <= 1


def test_png_frames_replace_only_earlier_frames(tmp_path):
    """The frame folder is replaced when it holds only earlier frames; a folder with other files (or a
    file of that name) is left as it is, with nothing written and no temporary left behind."""
    from edgs.app.render_video import write_video
    from edgs.errors import EdgsError

    cams = ring_cameras(3)
    gaussians = splats_at([[0.3, -0.2, 0.1]], [[1.0, 0.0, 0.0]], scale=0.05)
    frames = tmp_path / "png"
    frames.mkdir()
    (frames / "frame_00009.png").write_bytes(b"old frame")
    write_video(gaussians, cams, tmp_path / "v.mp4", png_dir=frames, progress=False)
    assert sorted(p.name for p in frames.iterdir()) == [f"frame_{i:05d}.png" for i in range(3)]
    for name, make in (("user", lambda p: (p.mkdir(), (p / "notes.txt").write_text("mine"))),
                       ("plain_file", lambda p: p.write_text("mine"))):
        make(tmp_path / name)
        before = sorted(p.name for p in tmp_path.iterdir())
        with pytest.raises(EdgsError, match="exists and holds other files; PNG frames not written"):
            write_video(gaussians, cams, tmp_path / f"{name}.mp4", png_dir=tmp_path / name, progress=False)
        assert sorted(p.name for p in tmp_path.iterdir()) == before  # no video, no staging folder
    assert (tmp_path / "user" / "notes.txt").read_text() == "mine" and (tmp_path / "plain_file").read_text() == "mine"
