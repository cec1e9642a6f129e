"""Rendered quality of an EDGS init before any training (held-out views, SH degree 0).

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_init_render.py ../shared/scenes/lego \
        --data-factor 4 --refs 40 --samples 2500 --set scale_knn=None --set scale_k=1.0

Prints the init's per-stage seconds, the Gaussian count, the matching report and the PSNR and
mean alpha of the first `--views` test views rendered from the init (background: the scene's for RGBA data, else black, as
`edgs train --background auto`).
"""
from __future__ import annotations

import argparse
import ast
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402


def main() -> None:
    from edgs.init.config import InitConfig
    from edgs.init.pipeline import initialize
    from edgs.scene.loaders import load_scene
    from edgs.train.rendering import gaussians_to_params, render_image

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene")
    p.add_argument("--data-factor", type=int, default=1)
    p.add_argument("--refs", type=int, default=16)
    p.add_argument("--samples", type=int, default=4000)
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--set", action="append", default=[], help="InitConfig field=python literal")
    args = p.parse_args()
    extra = {k: ast.literal_eval(v) for k, v in (s.split("=", 1) for s in args.set)}
    scene = load_scene(args.scene, data_factor=args.data_factor).normalized()
    background = scene.background if scene.format == "blender" else np.zeros(3)
    result = initialize(scene, InitConfig(num_references=args.refs, samples_per_reference=args.samples, **extra),
                        progress=False, background=background)
    print("init seconds", {k: round(v, 1) for k, v in result.seconds.items()}, "gaussians", len(result.gaussians))
    from edgs.init.report import render_quality

    params = gaussians_to_params(result.gaussians, "cpu")
    q = render_quality(params, scene, list(scene.test_ids)[: args.views], background)
    print("matching", result.info.get("matching"))
    print("test PSNR per view", q["psnr_per_view"], "mean", round(q["psnr"], 2), "mean alpha", round(q["mean_alpha"], 3))


if __name__ == "__main__":
    main()
