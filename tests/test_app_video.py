"""Frames from a video: spread along the camera's image motion, so a pause does not take the frames a
walk needs; the sharpest frame of each stretch."""
from __future__ import annotations

import numpy as np

from edgs.app.video import extract_video_frames, image_motion, motion_segments, pick_frames


def test_motion_segments_follow_the_cumulative_motion():
    motion = np.array([0.0] + [0.0] * 9 + [0.1] * 10)  # 10 still frames, then 10 moving ones
    segments = motion_segments(motion, 5)
    assert set(segments[:10]) == {0}  # the whole pause is one segment
    assert list(segments[10:]) == [0, 1, 1, 2, 2, 3, 3, 4, 4, 4]  # frame i sits at the motion up to i
    still = motion_segments(np.zeros(20), 4)  # a video that never moves: equal time segments
    assert list(still) == [0] * 5 + [1] * 5 + [2] * 5 + [3] * 5
    assert pick_frames(np.arange(20.0), segments) == [10, 12, 14, 16, 19]


def test_image_motion_measures_a_known_shift():
    gen = np.random.default_rng(0)
    import cv2

    texture = cv2.GaussianBlur((gen.random((120, 160)) * 255).astype(np.uint8), (0, 0), 2.0)
    shifted = np.roll(texture, 8, axis=1)  # 8 px of 160
    assert abs(image_motion(texture, shifted) - 8 / 160) < 0.01
    assert image_motion(texture, texture) < 1e-3


def _write_video(path, frames):
    import imageio.v2 as imageio

    writer = imageio.get_writer(str(path), format="FFMPEG", fps=10, codec="libx264", quality=10,
                                pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error")
    for frame in frames:
        writer.append_data(frame)
    writer.close()


def test_a_pause_in_the_video_does_not_take_the_frames_of_the_walk(tmp_path):
    import cv2

    gen = np.random.default_rng(1)
    panorama = cv2.GaussianBlur((gen.random((96, 600, 3)) * 255).astype(np.uint8), (0, 0), 1.5)
    frames = [panorama[:, :128]] * 16 + [panorama[:, 8 * i: 8 * i + 128] for i in range(1, 25)]
    video = tmp_path / "pan.mp4"
    _write_video(video, frames)
    by_time = extract_video_frames(video, tmp_path / "time", 8, spread="time")
    by_motion = extract_video_frames(video, tmp_path / "motion", 8, spread="motion")
    assert by_time["num_frames"] == by_motion["num_frames"] == 40
    assert sum(i < 16 for i in by_time["indices"]) >= 3  # time segments spend 3 of 8 frames on the pause
    assert sum(i < 16 for i in by_motion["indices"]) <= 1, by_motion["indices"]
    assert by_motion["selected"] >= 7
    assert sorted(p.name for p in (tmp_path / "motion").iterdir()) == [f"frame_{i:05d}.png"
                                                                      for i in by_motion["indices"]]


def _path_cameras(centres, targets):
    from edgs.scene.cameras import Camera
    from edgs.scene.synthetic import look_at

    return [Camera(name=f"frame_{i:05d}.png", width=160, height=120, fx=120.0, fy=120.0, cx=80.0, cy=60.0,
                   world_to_camera=look_at(np.asarray(c, float), np.asarray(t, float)))
            for i, (c, t) in enumerate(zip(centres, targets))]


def test_a_pan_from_one_spot_is_reported_and_a_walk_around_is_not():
    from edgs.app.capture_check import capture_report, low_parallax_stretches

    gen = np.random.default_rng(0)
    points = gen.normal(size=(500, 3)) * 0.5  # a subject around the origin, ~4 units away
    angles = np.linspace(0, np.pi / 2, 20)
    walk = _path_cameras([(4 * np.cos(a), 4 * np.sin(a), 1.0) for a in angles], [(0, 0, 0)] * 20)
    assert low_parallax_stretches(walk, points) == []
    assert capture_report(walk, points)["warnings"] == []
    # walk 8 frames, then turn on the spot for 12 frames (looking across the subject), then walk again
    centres = [(4 * np.cos(a), 4 * np.sin(a), 1.0) for a in angles[:8]]
    spot = centres[-1]
    targets = [(0, 0, 0)] * 8 + [(0.3 * k - 1.5, 0.2 * k, 0.0) for k in range(12)]
    cameras = _path_cameras(centres + [spot] * 12, targets)
    stretches = low_parallax_stretches(cameras, points)
    assert len(stretches) == 1 and stretches[0].first in (7, 8) and stretches[0].last == 19, stretches
    assert stretches[0].baseline_over_depth < 0.02 and stretches[0].rotation_degrees > 10
    report = capture_report(cameras, points)
    assert not report["rotation_only"] and "frame_00019.png" in report["warnings"][0]
    pan = _path_cameras([(4.0, 0.0, 1.0)] * 20, [(0.0, 0.3 * k - 3.0, 0.0) for k in range(20)])
    assert capture_report(pan, points)["rotation_only"]


def test_frames_are_saved_whole_or_downscaled_to_the_long_side(tmp_path):
    import imageio.v3 as iio

    gen = np.random.default_rng(2)
    frames = [(gen.random((96, 128, 3)) * 255).astype(np.uint8) for _ in range(6)]
    video = tmp_path / "v.mp4"
    _write_video(video, frames)
    info = extract_video_frames(video, tmp_path / "small", 3, max_side=64)
    shapes = {iio.imread(p).shape for p in (tmp_path / "small").iterdir()}
    assert shapes == {(48, 64, 3)} and info["max_side"] == 64
    extract_video_frames(video, tmp_path / "full", 3)
    assert {iio.imread(p).shape for p in (tmp_path / "full").iterdir()} == {(96, 128, 3)}
