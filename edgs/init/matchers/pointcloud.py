"""A user-supplied dense point cloud (.ply with colours, e.g. LiDAR) used instead of matching.

`load_point_cloud` reads positions and colours; `visibility` decides, by a z-buffer over
the cloud itself, in which cameras each point is seen (for colours and SH fitting).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from edgs.errors import EdgsError
from edgs.gaussians import sh0_to_rgb
from edgs.scene.cameras import Camera


def load_point_cloud(path: str | Path, max_points: int | None = None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) float64 positions and (P, 3) float32 colours in [0, 1] from a .ply.

    Colours are read from red/green/blue (uint8 0..255 or float 0..1) or from 3DGS
    f_dc_* (colour = 0.5 + SH_C0 f_dc). `max_points` keeps a random subset.
    """
    from plyfile import PlyData

    path = Path(path)
    if not path.is_file():
        raise EdgsError(f"{path}: point cloud file not found")
    try:
        vertex = PlyData.read(str(path))["vertex"]
    except Exception as exc:
        raise EdgsError(f"{path}: not a readable .ply point cloud ({exc})") from exc
    names = set(vertex.data.dtype.names)
    if not {"x", "y", "z"} <= names:
        raise EdgsError(f"{path}: point cloud has no x/y/z vertex properties")
    points = np.stack([np.asarray(vertex[k], np.float64) for k in "xyz"], axis=1)
    if {"red", "green", "blue"} <= names:
        cols = np.stack([np.asarray(vertex[k]) for k in ("red", "green", "blue")], axis=1)
        colors = cols.astype(np.float32) / (255.0 if np.issubdtype(cols.dtype, np.integer) else 1.0)
    elif {"f_dc_0", "f_dc_1", "f_dc_2"} <= names:
        colors = sh0_to_rgb(np.stack([np.asarray(vertex[f"f_dc_{i}"], np.float32) for i in range(3)], 1))
    else:
        raise EdgsError(f"{path}: point cloud has no colours (red/green/blue properties)")
    keep = np.all(np.isfinite(points), axis=1)
    points, colors = points[keep], np.clip(colors[keep], 0.0, 1.0)
    if len(points) == 0:
        raise EdgsError(f"{path}: point cloud has no finite points")
    if max_points is not None and len(points) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
        points, colors = points[idx], colors[idx]
    return points, colors


def visibility(camera: Camera, points: np.ndarray, relative_tolerance: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which points camera sees: (visible (P,) bool, uv (P, 2), depth (P,)).

    A point is visible when it projects inside the image in front of the camera and
    its depth is within `relative_tolerance` of the nearest cloud point in its pixel.
    """
    uv, z = camera.project(points)
    inside = (z > 0) & np.all(np.isfinite(uv), 1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0)
    inside &= (uv[:, 0] < camera.width) & (uv[:, 1] < camera.height)
    px = np.zeros(len(points), np.int64)
    px[inside] = uv[inside, 1].astype(np.int64) * camera.width + uv[inside, 0].astype(np.int64)
    zbuf = np.full(camera.width * camera.height, np.inf)
    np.minimum.at(zbuf, px[inside], z[inside])
    visible = inside.copy()
    visible[inside] = z[inside] <= zbuf[px[inside]] * (1 + relative_tolerance)
    return visible, uv, z
