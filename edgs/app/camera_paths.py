"""Smooth camera paths for videos: orbit, spiral, and an interpolation of the training cameras.

All poses are OpenCV world-to-camera (x right, y down, z forward), like edgs.scene.Camera.
The scene's "up" is the mean of the cameras' up vectors (-y of each camera), its centre
the point closest (least squares) to all their optical axes, so that orbits go around
what the photographer looked at.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from edgs.errors import EdgsError
from edgs.scene.cameras import Camera
from edgs.scene.cameras import look_at  # noqa: F401  (re-exported)

PATHS = ("orbit", "spiral", "train")


def up_vector(cameras: list[Camera]) -> np.ndarray:
    """Unit mean up direction (world) of the cameras: the mean of their -y axes."""
    ups = np.stack([-c.camera_to_world[:3, 1] for c in cameras])
    up = ups.mean(axis=0)
    norm = np.linalg.norm(up)
    return up / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])


def focus_point(cameras: list[Camera]) -> np.ndarray:
    """The point nearest to all optical axes (least squares); mean centre if they are parallel."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for camera in cameras:
        c2w = camera.camera_to_world
        d = c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
        P = np.eye(3) - np.outer(d, d)  # projector onto the plane normal to the axis
        A += P
        b += P @ c2w[:3, 3]
    if np.linalg.cond(A) > 1e6:
        centers = np.stack([c.center for c in cameras])
        forward = np.mean([c.camera_to_world[:3, 2] for c in cameras], axis=0)
        return centers.mean(0) + forward * np.linalg.norm(centers - centers.mean(0), axis=1).max()
    return np.linalg.solve(A, b)




def _template(cameras: list[Camera], width: int | None, height: int | None) -> Camera:
    """Intrinsics of the output views: the first camera's, rescaled to width x height."""
    base = cameras[0]
    if width is None and height is None:
        return base
    if width is None:
        width = int(round(base.width * height / base.height))
    if height is None:
        height = int(round(base.height * width / base.width))
    return base.scaled(1.0, width=width, height=height)


def _with_poses(template: Camera, poses: list[np.ndarray], prefix: str) -> list[Camera]:
    return [
        dataclasses.replace(template, name=f"{prefix}_{i:05d}", world_to_camera=pose, image_path=None)
        for i, pose in enumerate(poses)
    ]


def _orbit_frame(cameras: list[Camera]):
    """Centre, up, horizontal basis (e1 towards the first camera, e2), radius and heights."""
    up = up_vector(cameras)
    centre = focus_point(cameras)
    offsets = np.stack([c.center for c in cameras]) - centre
    heights = offsets @ up
    horizontal = offsets - heights[:, None] * up
    radius = float(np.median(np.linalg.norm(horizontal, axis=1)))
    e1 = horizontal[0]
    if np.linalg.norm(e1) < 1e-9 * max(radius, 1e-9):
        e1 = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    e1 = e1 / np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    if radius <= 0:
        raise EdgsError("camera path: all cameras lie on the scene's up axis; cannot orbit")
    return centre, up, e1, e2, radius, heights


def is_forward_facing(cameras: list[Camera], threshold: float = 0.8) -> bool:
    """True when the cameras all look roughly the same way (an LLFF-style capture), i.e. the
    mean of their unit viewing directions is longer than `threshold`; around-the-object
    captures give a short mean."""
    forward = np.stack([c.camera_to_world[:3, 2] for c in cameras])
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    return bool(np.linalg.norm(forward.mean(0)) > threshold)


def _facing_path(cameras: list[Camera], n_frames: int, turns: float, depth_swing: float) -> list[np.ndarray]:
    """Forward-facing captures: circles in the plane of the cameras (LLFF style), around
    their mean centre, radius = 90th percentile of their spread, looking at the focus point;
    `depth_swing` moves the camera back and forth along the view axis (times the radius)."""
    centers = np.stack([c.center for c in cameras])
    mean_centre = centers.mean(0)
    forward = np.mean([c.camera_to_world[:3, 2] for c in cameras], axis=0)
    forward /= np.linalg.norm(forward)
    up = up_vector(cameras)
    up = up - (up @ forward) * forward
    up /= np.linalg.norm(up)
    right = np.cross(forward, up)
    offsets = centers - mean_centre
    radius_x = float(np.percentile(np.abs(offsets @ right), 90)) or 1e-3
    radius_y = float(np.percentile(np.abs(offsets @ up), 90)) or 1e-3
    target = focus_point(cameras)
    if (target - mean_centre) @ forward <= 0:  # parallel axes: look ahead at the cameras' spread
        target = mean_centre + forward * 10 * max(radius_x, radius_y)
    poses = []
    for t in np.arange(n_frames) / n_frames:
        a = 2 * np.pi * turns * t
        position = (mean_centre + radius_x * np.cos(a) * right + radius_y * np.sin(a) * up
                    + depth_swing * max(radius_x, radius_y) * np.sin(2 * np.pi * t) * forward)
        poses.append(look_at(position, target, up))
    return poses


def orbit_path(
    cameras: list[Camera], n_frames: int, width: int | None = None, height: int | None = None,
    radius_scale: float = 1.0,
) -> list[Camera]:
    """One full turn around the scene centre at the cameras' median radius and mean height.

    Forward-facing captures (is_forward_facing) get a circle in the cameras' plane instead,
    so that the path never goes behind the scene.
    """
    if is_forward_facing(cameras):
        return _with_poses(_template(cameras, width, height), _facing_path(cameras, n_frames, 1.0, 0.0), "orbit")
    centre, up, e1, e2, radius, heights = _orbit_frame(cameras)
    radius *= radius_scale
    h = float(np.mean(heights))
    angles = 2 * np.pi * np.arange(n_frames) / n_frames
    poses = [look_at(centre + radius * (np.cos(a) * e1 + np.sin(a) * e2) + h * up, centre, up) for a in angles]
    return _with_poses(_template(cameras, width, height), poses, "orbit")


def spiral_path(
    cameras: list[Camera], n_frames: int, width: int | None = None, height: int | None = None,
    turns: float = 2.0, radius_scale: float = 1.0,
) -> list[Camera]:
    """`turns` turns around the centre while the height goes from the lowest to the highest
    camera height and back (cosine), so the video covers the captured range of elevations.

    Forward-facing captures get an LLFF-style spiral in the cameras' plane that also moves
    back and forth along the viewing direction.
    """
    if is_forward_facing(cameras):
        poses = _facing_path(cameras, n_frames, turns, 0.5)
        return _with_poses(_template(cameras, width, height), poses, "spiral")
    centre, up, e1, e2, radius, heights = _orbit_frame(cameras)
    radius *= radius_scale
    lo, hi = float(np.percentile(heights, 10)), float(np.percentile(heights, 90))
    t = np.arange(n_frames) / n_frames
    poses = []
    for ti in t:
        a = 2 * np.pi * turns * ti
        h = lo + (hi - lo) * 0.5 * (1 - np.cos(2 * np.pi * ti))
        poses.append(look_at(centre + radius * (np.cos(a) * e1 + np.sin(a) * e2) + h * up, centre, up))
    return _with_poses(_template(cameras, width, height), poses, "spiral")


def interpolate_path(
    cameras: list[Camera], n_frames: int, width: int | None = None, height: int | None = None,
) -> list[Camera]:
    """Through the given cameras in order: cubic spline of the centres (linear with fewer
    than 4 cameras) over chord-length time, slerp of the rotations between key cameras.

    The first and last output frames are exactly the first and last cameras' poses.
    """
    from scipy.interpolate import CubicSpline, interp1d
    from scipy.spatial.transform import Rotation, Slerp

    if len(cameras) < 2:
        raise EdgsError("camera path 'train' needs at least 2 cameras")
    centers = np.stack([c.center for c in cameras])
    step = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    # chord length keeps the speed even; rotation steps count too, so that pure turns move
    angles = np.array([
        Rotation.from_matrix(a.world_to_camera[:3, :3] @ b.world_to_camera[:3, :3].T).magnitude()
        for a, b in zip(cameras[:-1], cameras[1:])
    ])
    scale = step.sum() / angles.sum() if angles.sum() > 0 and step.sum() > 0 else 1.0
    gaps = step + 0.1 * angles * scale
    gaps = np.where(gaps > 1e-12, gaps, 1e-12)
    key_times = np.concatenate([[0.0], np.cumsum(gaps)])
    key_times /= key_times[-1]
    if len(cameras) >= 4:
        position = CubicSpline(key_times, centers, bc_type="natural")
    else:
        position = interp1d(key_times, centers, axis=0)
    camera_to_world_rotations = Rotation.from_matrix(np.stack([c.camera_to_world[:3, :3] for c in cameras]))
    rotation = Slerp(key_times, camera_to_world_rotations)
    times = np.linspace(0.0, 1.0, n_frames)
    poses = []
    for t, R_c2w in zip(times, rotation(times).as_matrix()):
        w2c = np.eye(4)
        w2c[:3, :3] = R_c2w.T
        w2c[:3, 3] = -R_c2w.T @ np.asarray(position(t))
        poses.append(w2c)
    return _with_poses(_template(cameras, width, height), poses, "train")


def make_path(
    kind: str, cameras: list[Camera], n_frames: int, width: int | None = None, height: int | None = None
) -> list[Camera]:
    """Dispatch on kind: "orbit", "spiral" or "train"."""
    if n_frames < 1:
        raise EdgsError(f"camera path: --frames must be at least 1 (got {n_frames})")
    if not cameras:
        raise EdgsError("camera path: no cameras to build a path from")
    if kind == "orbit":
        return orbit_path(cameras, n_frames, width, height)
    if kind == "spiral":
        return spiral_path(cameras, n_frames, width, height)
    if kind == "train":
        return interpolate_path(cameras, n_frames, width, height)
    raise EdgsError(f"unknown camera path '{kind}' (choose from {', '.join(PATHS)})")
