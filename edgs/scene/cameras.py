"""Cameras and scenes: the data model every stage of the pipeline shares.

Conventions (the same as gsplat and COLMAP):

* world-to-camera 4x4 matrices in OpenCV camera axes (x right, y down, z forward);
* intrinsics in pixels, principal point (cx, cy) never assumed centred;
* continuous pixel coordinates with the centre of the top-left pixel at (0.5, 0.5),
  so scaling an image by 1/s maps (fx, fy, cx, cy) to (fx/s, fy/s, cx/s, cy/s).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


from edgs.errors import SceneError  # noqa: E402  (re-exported)


@dataclass
class Camera:
    """One pinhole (or distorted) camera with its image.

    Attributes:
        name: image name, unique within a scene (used for sorting and the split).
        width, height: image size in pixels.
        fx, fy, cx, cy: intrinsics in pixels.
        world_to_camera: (4, 4) float64, OpenCV axes.
        image_path: the image file, or None for cameras without images.
        distortion_model: "none" (pinhole), "opencv" (k1 k2 p1 p2 [k3 k4 k5 k6]),
            "fisheye" (k1 k2 k3 k4), as in OpenCV. Loaders undistort real cameras so
            that every camera reaching init and training is "none".
        distortion: coefficients of that model, float64.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    world_to_camera: np.ndarray
    image_path: Path | None = None
    distortion_model: str = "none"
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        self.world_to_camera = np.asarray(self.world_to_camera, dtype=np.float64).reshape(4, 4)
        self.distortion = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
        self.width, self.height = int(self.width), int(self.height)
        self.fx, self.fy, self.cx, self.cy = map(float, (self.fx, self.fy, self.cx, self.cy))

    # -- geometry -----------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix in pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def camera_to_world(self) -> np.ndarray:
        """(4, 4) inverse of world_to_camera (rigid inverse)."""
        R = self.world_to_camera[:3, :3]
        t = self.world_to_camera[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return self.camera_to_world[:3, 3]

    @property
    def projection(self) -> np.ndarray:
        """(3, 4) projection matrix K [R | t] mapping world points to pixels."""
        return self.K @ self.world_to_camera[:3, :]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points (N, 3) to pixels (N, 2) and camera-space depth z (N,).

        Ignores distortion (cameras in a loaded scene are undistorted pinholes).
        """
        points = np.asarray(points, dtype=np.float64)
        cam = points @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * cam[:, 0] / z + self.cx, self.fy * cam[:, 1] / z + self.cy], axis=1)
        return uv, z

    def scaled(self, factor: float, width: int | None = None, height: int | None = None) -> "Camera":
        """The camera for the image downscaled by `factor` (pixel-centre convention).

        width/height default to round(size / factor); pass the actual size of an
        existing images_N file when it differs.
        """
        w = int(round(self.width / factor)) if width is None else int(width)
        h = int(round(self.height / factor)) if height is None else int(height)
        sx, sy = w / self.width, h / self.height
        return dataclasses.replace(
            self, width=w, height=h, fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy
        )

    def validate(self, source: str | Path = "") -> None:
        """Raise SceneError if the pose or intrinsics are unusable."""
        where = f"{source}: " if source else ""
        if not np.all(np.isfinite(self.world_to_camera)):
            raise SceneError(f"{where}camera '{self.name}' has a non-finite pose")
        intr = np.array([self.fx, self.fy, self.cx, self.cy])
        if not np.all(np.isfinite(intr)) or self.fx <= 0 or self.fy <= 0:
            raise SceneError(f"{where}camera '{self.name}' has invalid intrinsics fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")
        if self.width <= 0 or self.height <= 0:
            raise SceneError(f"{where}camera '{self.name}' has invalid size {self.width}x{self.height}")
        R = self.world_to_camera[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise SceneError(f"{where}camera '{self.name}' has a rotation that is not orthonormal")


def look_at(position: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) OpenCV world-to-camera matrix of a camera at `position` looking at `target`, `up` up."""
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, float))
    if np.linalg.norm(right) < 1e-9:  # looking straight along up: pick any right
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]) if abs(forward[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ np.asarray(position, float)
    return w2c


@dataclass
class Normalization:
    """Similarity x_normalised = (x_world - center) * scale (no rotation, so SH are unchanged).

    gsplat-style: centre = mean camera centre, scale = 1 / max camera distance from it.
    """

    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    @classmethod
    def from_cameras(cls, cameras: list[Camera]) -> "Normalization":
        centers = np.stack([c.center for c in cameras])
        center = centers.mean(axis=0)
        radius = float(np.linalg.norm(centers - center, axis=1).max())
        return cls(center=center, scale=1.0 / radius if radius > 0 else 1.0)

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64) - self.center) * self.scale

    def invert_points(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) / self.scale + self.center

    def apply_camera(self, camera: Camera) -> Camera:
        """The same camera expressed in the normalised world frame."""
        cam_to_world = camera.camera_to_world
        cam_to_world[:3, 3] = self.apply_points(cam_to_world[None, :3, 3])[0]
        R = cam_to_world[:3, :3]
        w2c = np.eye(4)
        w2c[:3, :3] = R.T
        w2c[:3, 3] = -R.T @ cam_to_world[:3, 3]
        return dataclasses.replace(camera, world_to_camera=w2c)

    def apply_gaussians(self, gaussians):
        """Gaussians from the world frame into the normalised frame (means and log-scales only)."""
        return _transform_gaussians(gaussians, -self.center * self.scale, self.scale)

    def invert_gaussians(self, gaussians):
        """Gaussians from the normalised frame back to the world frame (for export)."""
        return _transform_gaussians(gaussians, self.center, 1.0 / self.scale)


def _transform_gaussians(gaussians, offset: np.ndarray, scale: float):
    """x -> x * scale + offset; rotations and SH are unchanged by a translation + uniform scale."""
    import dataclasses as _dc
    import math

    import torch

    offset_t = torch.as_tensor(offset, dtype=gaussians.means.dtype)
    return _dc.replace(
        gaussians,
        means=gaussians.means * scale + offset_t,
        log_scales=gaussians.log_scales + math.log(scale),
    )
