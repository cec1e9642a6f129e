"""What the scene writers share: 8-bit images and arrays written atomically, and camera records.

The writer of each format lives with its reader in edgs.scene.formats (colmap.py, transforms.py,
llff.py); every file goes through edgs.io.files (a temporary name, renamed when complete).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from edgs.errors import SceneError
from edgs.io.files import atomic_path
from edgs.scene.cameras import Camera


def save_image_atomic(path, rgb: np.ndarray, alpha: np.ndarray | None = None) -> None:
    """Save float RGB (H, W, 3) in [0, 1] (and optional alpha (H, W)) as 8-bit PNG/JPEG (format from the suffix)."""
    import cv2

    path = Path(path)
    img = np.clip(np.round(np.asarray(rgb, dtype=np.float64) * 255), 0, 255).astype(np.uint8)[..., ::-1]
    if alpha is not None:
        a = np.clip(np.round(np.asarray(alpha, dtype=np.float64) * 255), 0, 255).astype(np.uint8)
        img = np.concatenate([img, a[..., None]], axis=2)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(img)):
            raise SceneError(f"{path}: could not write image")


def save_npy_atomic(path, array: np.ndarray) -> None:
    """Save an array as .npy (np.save)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, array)


# -- camera records (cameras.json) ------------------------------------------------------------
def camera_to_dict(cam: Camera) -> dict:
    """A JSON-ready record of the camera (intrinsics in pixels, OpenCV world-to-camera 4x4)."""
    return {
        "name": cam.name,
        "width": cam.width,
        "height": cam.height,
        "fx": cam.fx,
        "fy": cam.fy,
        "cx": cam.cx,
        "cy": cam.cy,
        "world_to_camera": cam.world_to_camera.tolist(),
        "distortion_model": cam.distortion_model,
        "distortion": cam.distortion.tolist(),
    }


def camera_from_dict(d: dict) -> Camera:
    """The camera of a `camera_to_dict` record."""
    return Camera(
        d["name"], d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], np.array(d["world_to_camera"]),
        distortion_model=d.get("distortion_model", "none"), distortion=np.array(d.get("distortion", [])),
    )
