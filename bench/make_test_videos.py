"""The videos behind docs/results.md, "Phone video in 10 minutes" (inputs for `edgs run VIDEO`).

    .venv/bin/python bench/make_test_videos.py walk OUT.mp4          # generated 1080x1920 portrait walk
    .venv/bin/python bench/make_test_videos.py photos DIR OUT.mp4    # a folder of photos, in name order

walk: edgs.scene.synthetic.make_world(0) seen along a 120-degree arc with a gentle bob, 90 poses rendered at
540x960 and upscaled to 1080x1920, each held for 3 frames at 30 fps, the middle pose for 30 (a 1 s pause):
297 frames. photos: every image of DIR (e.g. ../shared/scenes/dtu_scan24/images) twice, at 10 fps.
"""
from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _writer(path: str, fps: float, quality: int):
    import imageio.v2 as imageio

    return imageio.get_writer(path, format="FFMPEG", fps=fps, codec="libx264", quality=quality, pixelformat="yuv420p",
                              macro_block_size=1, ffmpeg_log_level="error")


def walk_video(out: str, poses: int = 90) -> None:
    import cv2
    from tqdm import tqdm

    from edgs.scene.synthetic import look_at, make_cameras, make_world

    world = make_world(0)
    template = make_cameras(1, 540, 960, seed=0, principal_offset_px=(0, 0))[0]
    writer = _writer(out, 30, 8)
    for i in tqdm(range(poses), desc="walk", unit="pose"):
        t = i / (poses - 1)
        azimuth, elevation = math.radians(10 + 120 * t), math.radians(18 + 4 * math.sin(6 * t))
        radius = 3.2 + 0.1 * math.sin(9 * t)
        centre = radius * np.array([math.cos(elevation) * math.cos(azimuth),
                                    math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
        camera = dataclasses.replace(template, name=f"p{i}", world_to_camera=look_at(centre, np.zeros(3)))
        frame = (np.clip(world.render(camera, supersample=1)[0], 0, 1) * 255 + 0.5).astype(np.uint8)
        frame = cv2.resize(frame, (1080, 1920), interpolation=cv2.INTER_CUBIC)
        for _ in range(30 if i == poses // 2 else 3):
            writer.append_data(frame)
    writer.close()


def photos_video(folder: str, out: str) -> None:
    import imageio.v2 as imageio

    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    writer = _writer(out, 10, 9)
    for path in files:
        image = np.asarray(imageio.imread(path))[..., :3]
        writer.append_data(image)
        writer.append_data(image)
    writer.close()


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "walk":
        walk_video(sys.argv[2])
    elif len(sys.argv) == 4 and sys.argv[1] == "photos":
        photos_video(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)
