"""The DLT triangulation of this tree against edgs/init/triangulation.py of an earlier git revision, side by side.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_triangulation.py [--baseline 63b3a37] [--points 190512]

One reference pixel grid's worth of pairs (504 x 378 = 190 512 points by default, fern at data factor 8): points
of the generated world seen by two of its cameras, the second view's pixels with 0.3 px of noise. Both versions
run alternately (`--repeats` times each, after a warm-up that also compiles numba), and the medians, their ratio
and the largest difference between the two results are printed. The baseline is imported from `git show REV:...`.
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from edgs.init import triangulation  # noqa: E402
from edgs.scene.synthetic import generate_scene  # noqa: E402


def baseline_module(revision: str):
    """edgs/init/triangulation.py of `revision`, imported under another name."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{revision}:edgs/init/triangulation.py"],
                            check=True, capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp(prefix="edgs-tri-")) / "triangulation_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("triangulation_baseline", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def case(points: int, seed: int = 0):
    """(projections (2, 3, 4), intrinsics (2, 3, 3), uv (points, 2, 2)) of two generated cameras."""
    scene, _ = generate_scene(n_views=8, width=128, height=96, seed=seed)
    a, b = scene.cameras[0], scene.cameras[1]
    rng = np.random.default_rng(seed)
    depth = rng.uniform(2.0, 5.0, points)
    ray = np.stack([rng.uniform(-0.4, 0.4, points), rng.uniform(-0.3, 0.3, points), np.ones(points)], 1)
    world = a.center + (ray * depth[:, None]) @ a.camera_to_world[:3, :3].T
    uv_a, _ = triangulation.project(a.projection, world)
    uv_b, _ = triangulation.project(b.projection, world)
    uv = np.stack([uv_a, uv_b + rng.normal(0.0, 0.3, uv_b.shape)], 1)
    return np.stack([a.projection, b.projection]), np.stack([a.K, b.K]), uv


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", default="63b3a37", help="git revision (default: before the numba kernel)")
    p.add_argument("--points", type=int, default=504 * 378)
    p.add_argument("--repeats", type=int, default=9)
    args = p.parse_args()
    base = baseline_module(args.baseline)
    P, K, uv = case(args.points)
    sides = {"current": triangulation.triangulate_views, args.baseline: base.triangulate_views}
    results = {name: fn(P, K, uv) for name, fn in sides.items()}  # warm-up (numba compiles or loads its cache)
    times: dict = {name: [] for name in sides}
    for _ in range(args.repeats):
        for name, fn in sides.items():
            t0 = time.perf_counter()
            fn(P, K, uv)
            times[name].append(time.perf_counter() - t0)
    med = {name: statistics.median(t) for name, t in times.items()}
    diff = np.nanmax(np.abs(results["current"] - results[args.baseline]))
    same_nan = bool((np.isnan(results["current"]) == np.isnan(results[args.baseline])).all())
    print(f"{args.points} points, median of {args.repeats}: current {1e3 * med['current']:.1f} ms, "
          f"{args.baseline} {1e3 * med[args.baseline]:.1f} ms, ratio {med['current'] / med[args.baseline]:.3f}; "
          f"max |difference| {diff:.3g} (world units), NaN where the other is NaN: {same_nan}")


if __name__ == "__main__":
    main()
