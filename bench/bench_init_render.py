"""Rendered quality of an EDGS init before any training (held-out views, SH degree 0).

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_init_render.py ../shared/scenes/lego \
        --data-factor 4 --refs 40 --samples 2500 --set scale_knn=None --set scale_k=1.0

Prints the init's per-stage seconds, the Gaussian count, the matching report and the PSNR and
mean alpha of the first `--views` test views rendered from the init (background: the scene's for RGBA data, else black, as
`edgs train --background auto`).

`--depth-from MODEL.ply` replaces the matcher by the geometry of a trained model (same scene, world frame):
each pair's matches are its rendered depth (expected depth, alpha > 0.9) reprojected into the other view, kept
where the other view's rendered depth agrees within 1 %. The init then shows what better matching alone could
reach at this budget (its ceiling): sampling, colours, scales and hole filling stay as configured.
`--plane-sweep`: the matches of bench/plane_sweep.py (two-view plane sweep with the known poses).
"""
from __future__ import annotations

import argparse
import ast
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402


class RenderedDepthMatcher:
    """Matches from a model's rendered depth (tasks.match_pair's `match_views` interface).

    gaussians: the model in the frame of the scene it is asked about; depth maps are rendered once per view."""

    def __init__(self, gaussians, min_alpha: float = 0.9, depth_tolerance: float = 0.01) -> None:
        from edgs.train.rendering import gaussians_to_params

        self.params = gaussians_to_params(gaussians, "cpu")
        self.min_alpha, self.depth_tolerance = min_alpha, depth_tolerance
        self.depth: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _depth(self, scene, view: int) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) expected camera depth and (H, W) alpha of `view`."""
        if view not in self.depth:
            import torch

            from edgs.render import rasterize
            from edgs.train.rendering import camera_tensors

            p, cam = self.params, scene.cameras[view]
            viewmats, Ks = camera_tensors([cam], "cpu")
            with torch.no_grad():
                depth, alpha, _ = rasterize(p["means"], p["quats"], torch.exp(p["scales"]), torch.sigmoid(p["opacities"]),
                                            p["sh0"], viewmats, Ks, cam.width, cam.height, sh_degree=0,
                                            render_mode="ED", backend="cpu", sh_rest=p["shN"])
            self.depth[view] = depth[0, ..., 0].numpy().astype(np.float64), alpha[0, ..., 0].numpy()
        return self.depth[view]

    def _one_way(self, scene, a: int, b: int):
        import cv2

        cam_a, cam_b = scene.cameras[a], scene.cameras[b]
        (depth_a, alpha_a), (depth_b, alpha_b) = self._depth(scene, a), self._depth(scene, b)
        gx, gy = np.meshgrid(np.arange(cam_a.width) + 0.5, np.arange(cam_a.height) + 0.5)
        rays = np.stack([gx, gy, np.ones_like(gx)], -1) @ np.linalg.inv(cam_a.K).T
        camera_points = (rays * depth_a[..., None]).reshape(-1, 3)
        R, t = cam_a.world_to_camera[:3, :3], cam_a.world_to_camera[:3, 3]
        uv, z = cam_b.project((camera_points - t) @ R)
        uv = uv.reshape(cam_a.height, cam_a.width, 2).astype(np.float32)
        z = z.reshape(cam_a.height, cam_a.width)
        at_b = [cv2.remap(f.astype(np.float32), uv[..., 0] - 0.5, uv[..., 1] - 0.5, interp, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=0) for f, interp in ((depth_b, cv2.INTER_NEAREST), (alpha_b, cv2.INTER_LINEAR))]
        ok = (alpha_a > self.min_alpha) & (at_b[1] > self.min_alpha) & (z > 0)
        ok &= np.abs(at_b[0] - z) < self.depth_tolerance * np.abs(z)
        ok &= (uv[..., 0] >= 0) & (uv[..., 1] >= 0) & (uv[..., 0] <= cam_b.width) & (uv[..., 1] <= cam_b.height)
        return np.where(ok[..., None], uv, -1.0).astype(np.float32), ok.astype(np.float32)

    def match_views(self, scene, a: int, b: int):
        return self._one_way(scene, a, b), self._one_way(scene, b, a)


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
    p.add_argument("--depth-from", default=None, metavar="PLY", help="matches from this trained model's depth")
    p.add_argument("--plane-sweep", action="store_true", help="matches from bench/plane_sweep.py (known poses)")
    args = p.parse_args()
    extra = {k: ast.literal_eval(v) for k, v in (s.split("=", 1) for s in args.set)}
    world = load_scene(args.scene, data_factor=args.data_factor)
    scene = world.normalized()
    matcher = None
    if args.depth_from:
        from edgs.io.ply import read_ply

        matcher = RenderedDepthMatcher(world.normalization.apply_gaussians(read_ply(args.depth_from)))
    elif args.plane_sweep:
        from plane_sweep import PlaneSweepMatcher

        matcher = PlaneSweepMatcher()
    background = scene.background if scene.format == "blender" else np.zeros(3)
    result = initialize(scene, InitConfig(num_references=args.refs, samples_per_reference=args.samples, **extra),
                        progress=False, background=background, matcher=matcher)
    print("init seconds", {k: round(v, 1) for k, v in result.seconds.items()}, "gaussians", len(result.gaussians))
    from edgs.init.report import render_quality

    params = gaussians_to_params(result.gaussians, "cpu")
    q = render_quality(params, scene, list(scene.test_ids)[: args.views], background)
    print("matching", result.info.get("matching"))
    print("test PSNR per view", q["psnr_per_view"], "mean", round(q["psnr"], 2), "mean alpha", round(q["mean_alpha"], 3))


if __name__ == "__main__":
    main()
