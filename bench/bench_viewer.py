"""Frame times of the viewer's server-side rendering (`edgs view --render server`).

    python bench/bench_viewer.py --sizes 1e5,5e5,1e6,3e6 --width 1280 --height 720 --repeats 5

For N random Gaussians (SH degree 3, in the view, 1-5 px; bench_memory.random_gaussians) the time of one
frame as the viewer makes it: render_image (the training renderer, no gradients), conversion to 8 bits and
the JPEG encoding viser does, at the full canvas size and at the sizes the viewer drops to while the camera
moves (scale 0.5 and 0.25 per axis). Medians over --repeats after one warm-up frame: wall ms / process CPU ms
(all threads; time-slicing with other processes inflates the first, not the second).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import edgs  # noqa: E402,F401  (OMP_WAIT_POLICY before torch)


def frame_seconds(params, camera, repeats: int) -> tuple[float, float]:
    """Median (wall, process CPU) seconds of a frame."""
    import cv2
    import numpy as np

    from edgs.train.rendering import render_image

    wall, cpu = [], []
    for k in range(repeats + 1):
        start, start_cpu = time.perf_counter(), time.process_time()
        image = render_image(params, camera, 3, (0.0, 0.0, 0.0))
        pixels = (image.numpy() * 255.0 + 0.5).astype(np.uint8)
        cv2.imencode(".jpeg", pixels[..., ::-1], [int(cv2.IMWRITE_JPEG_QUALITY), 92])
        if k:
            wall.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    from bench_memory import camera_for, random_gaussians

    from edgs.app.server_render import render_params

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--sizes", default="1e5,5e5,1e6,3e6", help="Gaussian counts")
    p.add_argument("--width", type=int, default=1280, help="canvas width (px)")
    p.add_argument("--height", type=int, default=720, help="canvas height (px)")
    p.add_argument("--repeats", type=int, default=5, help="frames timed per size")
    args = p.parse_args()
    scales = (1.0, 0.5, 0.25)
    print(f"{'gaussians':>10} " + " ".join(f"{f'{round(args.width * s)}x{round(args.height * s)}':>16}" for s in scales)
          + "   (wall ms / CPU ms)")
    for size in (int(float(s)) for s in args.sizes.split(",")):
        params = render_params(random_gaussians(size, args.width, args.height))
        row = []
        for s in scales:
            w, h = round(args.width * s), round(args.height * s)
            camera = camera_for(args.width, args.height).scaled(1 / s, width=w, height=h)
            row.append(frame_seconds(params, camera, args.repeats))
        print(f"{size:>10} " + " ".join(f"{f'{1000 * w:.0f} / {1000 * c:.0f}':>16}" for w, c in row), flush=True)
        del params


if __name__ == "__main__":
    main()
