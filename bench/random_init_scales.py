"""How the random init's kNN scales compare with the 3DGS big-Gaussian prune threshold.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/random_init_scales.py ../shared/scenes/fern \
        --data-factor 8 --points 20000

Prints the random-init box (cameras and sparse points, normalised frame), the scene extent
that the 3DGS strategy scales its thresholds by, and the fraction of random points whose
initial scale (RMS distance to the 3 nearest points) exceeds prune_scale3d x extent: those
are removed by the first prune after the opacity reset.
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402


def main() -> None:
    from edgs.gaussians import knn_scales
    from edgs.scene.loaders import load_scene
    from edgs.train.config import DefaultStrategyConfig
    from edgs.train.initial import random_box

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene")
    p.add_argument("--data-factor", type=int, default=1)
    p.add_argument("--points", type=int, default=20_000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    scene = load_scene(args.scene, data_factor=args.data_factor).normalized()
    lo, hi = random_box(scene)
    points = np.random.default_rng(args.seed).uniform(lo, hi, size=(args.points, 3))
    scales = knn_scales(points)
    limit = DefaultStrategyConfig().prune_scale3d * scene.extent
    print("box size", np.round(hi - lo, 1), "extent", round(float(scene.extent), 3))
    print(f"median initial scale {np.median(scales):.3f}, prune limit {limit:.3f}, "
          f"above it {100 * np.mean(scales > limit):.3f} %")


if __name__ == "__main__":
    main()
