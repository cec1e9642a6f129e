"""The Gaussians a run starts from (config.init), in the scene's normalised frame.

init methods: "edgs" (dense correspondences, edgs.init), "sfm" (the scene's sparse points), "random"
(uniform points in the box of the cameras and points), "ply" (a 3DGS .ply in the world frame); a
Trainer may also be handed world-frame Gaussians directly (`from_world`, the .ply path without the file).
"""
from __future__ import annotations

import dataclasses
import random

import numpy as np
import torch

from edgs.errors import EdgsError
from edgs.gaussians import Gaussians, knn_scales, num_sh_bases
from edgs.scene.scene import resolve_background
from edgs.train.config import TrainConfig
from edgs.train.strategies import build_strategy


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's global and torch's random generators."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def points_to_gaussians(points: np.ndarray, colors01: np.ndarray, opacity: float, sh_degree: int) -> Gaussians:
    """Isotropic Gaussians at (N, 3) points with (N, 3) RGB in [0, 1], opacity in (0, 1) and the 3DGS
    nearest-neighbour scale (knn_scales)."""
    scales = torch.from_numpy(knn_scales(points)).float()
    return Gaussians.create(torch.from_numpy(points).float(), torch.from_numpy(colors01).float(), scales,
                            opacity=opacity, sh_degree=sh_degree)


def random_box(scene) -> tuple[np.ndarray, np.ndarray]:
    """(3,) lower and upper corner of the axis-aligned box of the camera centres and sparse points
    (the scene's frame, normalised for the trainer)."""
    parts = [np.stack([c.center for c in scene.cameras])]
    if scene.points is not None and len(scene.points):
        parts.append(np.asarray(scene.points))
    allp = np.concatenate(parts)
    return allp.min(0), allp.max(0)


def from_world(world_scene, world: Gaussians) -> Gaussians:
    """World-frame Gaussians in the normalised frame of `world_scene`, as float32 CPU tensors (exactly what
    writing them to a .ply and reading it back gives, without the file)."""
    as_ply = Gaussians(**{k: v.detach().to("cpu", torch.float32).contiguous() for k, v in world.as_dict().items()})
    return world_scene.normalization.apply_gaussians(as_ply)


def initial_gaussians(config: TrainConfig, scene, world_scene, progress: bool = True) -> tuple[Gaussians, dict]:
    """Gaussians in the normalised frame of `scene` (world_scene: the same scene in its world frame) for
    config.init; returns (gaussians, info about the init for metrics.json)."""
    spec = config.init
    method = spec.method
    opacity = build_strategy(config).initial_opacity
    rng = np.random.default_rng(config.seed)
    if method == "sfm":
        if scene.points is None or len(scene.points) == 0:
            raise EdgsError(f"{scene.root}: --init sfm needs sparse points but the scene has none "
                            "(use --init edgs or --init random)")
        colors = (scene.point_colors.astype(np.float64) / 255.0 if scene.point_colors is not None
                  else np.full((len(scene.points), 3), 0.5))
        return points_to_gaussians(np.asarray(scene.points), colors, opacity, config.sh_degree), {"points": len(scene.points)}
    if method == "random":
        lo, hi = random_box(scene)
        points = rng.uniform(lo, hi, size=(spec.num_random, 3))
        colors = rng.uniform(0.0, 1.0, size=(spec.num_random, 3))
        return points_to_gaussians(points, colors, opacity, config.sh_degree), {"box": [lo.tolist(), hi.tolist()]}
    if method == "ply":
        from edgs.io.ply import read_ply

        try:
            world = read_ply(spec.ply_path)
        except ValueError as exc:
            raise EdgsError(str(exc)) from exc
        return from_world(world_scene, world), {"ply": spec.ply_path}
    if method == "edgs":
        from edgs.init.config import InitConfig
        from edgs.init.pipeline import initialize

        result = initialize(scene, InitConfig(**spec.edgs) if spec.edgs else None, progress=progress,
                            background=resolve_background(config.background, scene))
        return result.gaussians, {**result.info, "stage_seconds": dict(result.seconds)}
    raise EdgsError(f"unknown init '{method}' (choose edgs, sfm, random or ply:PATH)")


def pad_sh(gaussians: Gaussians, sh_degree: int) -> Gaussians:
    """Zero-pad (or cut) shN (N, K-1, 3) to the K-1 coefficients of `sh_degree`."""
    k = num_sh_bases(sh_degree) - 1
    shN = gaussians.shN
    if shN.shape[1] < k:
        shN = torch.cat([shN, torch.zeros(len(gaussians), k - shN.shape[1], 3, dtype=shN.dtype)], dim=1)
    return dataclasses.replace(gaussians, shN=shN[:, :k].contiguous())
