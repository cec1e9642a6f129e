"""Is a capture good for 3D? Rotation-only and low-parallax stretches of a video's camera path.

Triangulation (SfM's and the EDGS init's) needs the camera to move sideways relative to the scene's
depth: a stretch where it only turns (a pan from one spot) sees no parallax and gives no 3D there.
Measured on the registered cameras in frame order: over each window of consecutive frames, the ratio
of the camera's displacement to the median depth of the scene points it sees, against how far it
turned.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class Stretch:
    """Frames [first, last] (indices into the ordered cameras) that turned without moving enough."""

    first: int
    last: int
    first_name: str
    last_name: str
    baseline_over_depth: float  # camera displacement over the stretch / median scene depth
    rotation_degrees: float     # how far the view direction turned over the stretch

    def describe(self) -> str:
        return (f"{self.first_name} .. {self.last_name}: turned {self.rotation_degrees:.0f} deg while moving "
                f"{100 * self.baseline_over_depth:.1f} % of the scene depth")


def median_depths(cameras, points: np.ndarray) -> np.ndarray:
    """Median depth (camera z) of the points in front of each camera and inside its image; NaN if none."""
    out = np.full(len(cameras), np.nan)
    for i, camera in enumerate(cameras):
        uv, z = camera.project(points)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        if inside.any():
            out[i] = float(np.median(z[inside]))
    return out


def _view_angle_degrees(a, b) -> float:
    """Angle between the optical axes (camera z in world) of two cameras."""
    za, zb = a.camera_to_world[:3, 2], b.camera_to_world[:3, 2]
    return float(np.degrees(np.arccos(np.clip(np.dot(za, zb), -1.0, 1.0))))


def low_parallax_stretches(cameras, points: np.ndarray, window: int = 5, min_ratio: float = 0.02,
                           min_rotation_degrees: float = 5.0) -> list[Stretch]:
    """Maximal runs of frames whose every `window`-frame span turned >= min_rotation_degrees while the
    camera moved < min_ratio of the median scene depth (cameras in capture order, points (N, 3))."""
    n = len(cameras)
    if n < 2 or len(points) == 0:
        return []
    depth = np.nanmedian(median_depths(cameras, np.asarray(points, dtype=np.float64)))
    if not np.isfinite(depth) or depth <= 0:
        return []
    centres = np.stack([c.center for c in cameras])
    flagged = np.zeros(n, dtype=bool)
    span = max(1, min(window, n - 1))
    for i in range(n - span):
        j = i + span
        ratio = np.linalg.norm(centres[j] - centres[i]) / depth
        if ratio < min_ratio and _view_angle_degrees(cameras[i], cameras[j]) >= min_rotation_degrees:
            flagged[i:j + 1] = True
    stretches = []
    i = 0
    while i < n:
        if not flagged[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and flagged[j + 1]:
            j += 1
        stretches.append(Stretch(i, j, cameras[i].name, cameras[j].name,
                                 float(np.linalg.norm(centres[j] - centres[i]) / depth),
                                 _view_angle_degrees(cameras[i], cameras[j])))
        i = j + 1
    return stretches


def capture_report(cameras, points: np.ndarray, **kwargs) -> dict:
    """{"low_parallax": [stretch dicts], "rotation_only": bool (the whole capture), "warnings": [text]}."""
    stretches = low_parallax_stretches(cameras, points, **kwargs)
    covered = sum(s.last - s.first + 1 for s in stretches)
    rotation_only = len(cameras) > 1 and covered >= 0.9 * len(cameras)
    warnings = []
    if rotation_only:
        warnings.append("the camera only turned on the spot: there is almost no parallax, so the 3D is "
                        "unreliable; walk around the subject instead of panning")
    else:
        warnings += [f"low parallax (camera turned in place): {s.describe()}" for s in stretches]
    return {"low_parallax": [asdict(s) for s in stretches], "rotation_only": rotation_only, "warnings": warnings}
