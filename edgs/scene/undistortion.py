"""Distorted lenses to pinhole cameras, through pycolmap's camera models (so every COLMAP model works).

A lens is a pycolmap.Camera (model, width, height, params in COLMAP order, pixels); readers keep one
per view only when it is really distorted. `undistort` gives the pinhole camera of the undistorted
image and the cv2.remap maps that make that image from the distorted one.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from edgs.errors import SceneError
from edgs.scene.cameras import Camera

# Models that are exactly a pinhole when their distortion parameters are all zero.
_PINHOLE_WHEN_ZERO = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


def undistort(lens, camera: Camera) -> tuple[Camera, tuple[np.ndarray, np.ndarray]]:
    """The pinhole camera for the undistorted image and the cv2.remap maps to make it.

    The new camera keeps the image size and is the largest axis-aligned pinhole view
    whose pixels all come from inside the distorted image (like COLMAP's undistorter with
    no blank pixels). The maps (map_x, map_y) are float32 (H, W) source pixel coordinates
    with pixel centres at integers, as cv2.remap wants them.
    """
    w, h = camera.width, camera.height
    if not _is_perspective(lens):
        raise SceneError(f"{camera.name}: camera model {lens.model.name} cannot be undistorted to a pinhole")
    steps_x, steps_y = np.linspace(0, w, 64), np.linspace(0, h, 64)
    left = lens.cam_from_img(np.stack([np.zeros(64), steps_y], 1))
    right = lens.cam_from_img(np.stack([np.full(64, float(w)), steps_y], 1))
    top = lens.cam_from_img(np.stack([steps_x, np.zeros(64)], 1))
    bottom = lens.cam_from_img(np.stack([steps_x, np.full(64, float(h))], 1))
    x0, x1 = left[:, 0].max(), right[:, 0].min()
    y0, y1 = top[:, 1].max(), bottom[:, 1].min()
    if not np.all(np.isfinite([x0, x1, y0, y1])) or x1 <= x0 or y1 <= y0:
        raise SceneError(f"{camera.name}: distortion of camera model {lens.model.name} is too strong to undistort")
    fx, fy = w / (x1 - x0), h / (y1 - y0)
    pinhole = dataclasses.replace(camera, fx=fx, fy=fy, cx=-x0 * fx, cy=-y0 * fy, distortion_model="none", distortion=np.zeros(0))
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u.ravel() + 0.5 - pinhole.cx) / fx, (v.ravel() + 0.5 - pinhole.cy) / fy, np.ones(u.size)], axis=1)
    distorted = lens.img_from_cam(rays, check_cheirality=False) - 0.5  # cv2.remap: pixel centre at integer coordinates
    map_x = distorted[:, 0].reshape(h, w).astype(np.float32)
    map_y = distorted[:, 1].reshape(h, w).astype(np.float32)
    return pinhole, (map_x, map_y)


def _is_perspective(lens) -> bool:
    flag = getattr(lens, "is_perspective", True)
    return bool(flag() if callable(flag) else flag)


def lens_for(model: str, width: int, height: int, params) -> object:
    """A pycolmap camera, or None when it is an undistorted pinhole."""
    import pycolmap

    try:
        lens = pycolmap.Camera(model=model, width=int(width), height=int(height), params=[float(p) for p in params])
    except Exception as exc:  # pycolmap raises ValueError / TypeError for bad models
        raise SceneError(f"unknown or invalid camera model {model} with params {list(params)} ({exc})") from exc
    if not lens.verify_params():
        raise SceneError(f"camera model {model} expects {lens.params_info}, got {len(list(params))} params")
    return lens_or_none(lens)


def lens_or_none(lens):
    """None when the pycolmap camera is an undistorted pinhole, else the camera itself."""
    extra = np.asarray([lens.params[i] for i in lens.extra_params_idxs()], dtype=float)
    if lens.model.name in _PINHOLE_WHEN_ZERO and not np.any(extra):
        return None
    return lens


def pinhole_from_lens(lens, name, world_to_camera) -> Camera:
    """The pinhole part (focal lengths, principal point) of a lens as a Camera."""
    return Camera(name, lens.width, lens.height, lens.focal_length_x, lens.focal_length_y,
                  lens.principal_point_x, lens.principal_point_y, world_to_camera)


def scale_view(camera: Camera, lens, width: int, height: int):
    """(camera, lens) rescaled to width x height pixels (pixel-centre convention); the same when already there."""
    if (width, height) == (camera.width, camera.height):
        return camera, lens
    scaled = camera.scaled(camera.width / width, width=width, height=height)
    if lens is not None:
        lens = copy_lens(lens)
        lens.rescale(new_width=width, new_height=height)
    return scaled, lens


def copy_lens(lens):
    """An independent pycolmap camera with the same model, size and params."""
    import pycolmap

    return pycolmap.Camera(model=lens.model.name, width=lens.width, height=lens.height, params=list(lens.params))


def lens_key(lens) -> list:
    """What identifies a lens in the undistortion cache key ([] for a pinhole)."""
    return [] if lens is None else [lens.model.name, lens.width, lens.height, [float(p) for p in lens.params]]
