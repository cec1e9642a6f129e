"""The Scene: cameras with images, the train/test split, optional sparse points."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from edgs.errors import EdgsError
from edgs.scene.cameras import Camera, Normalization, SceneError


@dataclass
class Scene:
    """A loaded scene, in the world frame of its source unless `normalized()` was called.

    Attributes:
        cameras: all cameras (train and test), sorted by image name, already at the
            chosen data factor and undistorted (distortion_model == "none").
        train_ids, test_ids: indices into `cameras`.
        points: (P, 3) float64 sparse points (SfM) or None.
        point_colors: (P, 3) uint8 colours of those points or None.
        format: "colmap" | "blender" | "transforms" | "llff" | "generated".
        root: the folder the scene was read from.
        background: (3,) RGB in [0, 1] that RGBA images are composited onto.
        normalization: the similarity that maps this scene's world frame to the
            normalised frame (camera centres around the origin, radius 1).
        image_loader: callable(camera) -> float32 (H, W, 3) image in [0, 1] at the
            camera's size; results are cached by the Scene.
        alpha_loader: callable(camera) -> float32 (H, W) opacity in [0, 1] of an RGBA
            source image (NeRF-synthetic), or None when the image has no alpha.
        data_factor: the image downscale factor the scene was loaded at.
        image_note: why the loader chose that factor itself ("" when it did not), e.g.
            an LLFF scene with only images_4/ and images_8/.
    """

    cameras: list[Camera]
    train_ids: list[int]
    test_ids: list[int]
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    format: str = ""
    root: Path = Path(".")
    background: np.ndarray = field(default_factory=lambda: np.zeros(3))
    normalization: Normalization = field(default_factory=Normalization)
    image_loader: Callable[[Camera], np.ndarray] | None = None
    alpha_loader: Callable[[Camera], np.ndarray | None] | None = None
    data_factor: int = 1
    image_note: str = ""
    _cache: dict = field(default_factory=dict, repr=False)
    _alpha_cache: dict = field(default_factory=dict, repr=False)

    @property
    def train_cameras(self) -> list[Camera]:
        return [self.cameras[i] for i in self.train_ids]

    @property
    def test_cameras(self) -> list[Camera]:
        return [self.cameras[i] for i in self.test_ids]

    def image(self, index: int) -> np.ndarray:
        """Image of camera `index` as float32 (H, W, 3) in [0, 1], decoded once and cached."""
        if index not in self._cache:
            if self.image_loader is None:
                raise SceneError(f"{self.root}: scene has no images")
            cam = self.cameras[index]
            img = self.image_loader(cam)
            if img.shape[:2] != (cam.height, cam.width):
                raise SceneError(
                    f"{cam.image_path}: image is {img.shape[1]}x{img.shape[0]}, camera expects {cam.width}x{cam.height}"
                )
            self._cache[index] = np.ascontiguousarray(img, dtype=np.float32)
        return self._cache[index]

    def alpha(self, index: int) -> np.ndarray | None:
        """Opacity (H, W) float32 in [0, 1] of camera `index`'s RGBA source image, or None
        when the source has no alpha channel (cached)."""
        if self.alpha_loader is None:
            return None
        if index not in self._alpha_cache:
            cam = self.cameras[index]
            alpha = self.alpha_loader(cam)
            if alpha is not None and alpha.shape != (cam.height, cam.width):
                raise SceneError(f"{cam.image_path}: alpha is {alpha.shape[1]}x{alpha.shape[0]}, "
                                 f"camera expects {cam.width}x{cam.height}")
            self._alpha_cache[index] = alpha
        return self._alpha_cache[index]

    def normalized(self) -> "Scene":
        """This scene expressed in its normalised frame (shares the image cache)."""
        norm = self.normalization
        cams = [norm.apply_camera(c) for c in self.cameras]
        pts = None if self.points is None else norm.apply_points(self.points)
        out = dataclasses.replace(self, cameras=cams, points=pts, normalization=Normalization())
        out._cache, out._alpha_cache = self._cache, self._alpha_cache
        # loaders may use the pose (generated scenes render the camera): give them the original camera
        originals = {c.name: c for c in self.cameras}
        if self.image_loader is not None:
            loader = self.image_loader
            out.image_loader = lambda cam: loader(originals.get(cam.name, cam))
        if self.alpha_loader is not None:
            alpha_loader = self.alpha_loader
            out.alpha_loader = lambda cam: alpha_loader(originals.get(cam.name, cam))
        return out

    @property
    def extent(self) -> float:
        """Scene extent as 3DGS defines it: 1.1 x max distance of train cameras from their mean."""
        centers = np.stack([c.center for c in self.train_cameras])
        return 1.1 * float(np.linalg.norm(centers - centers.mean(0), axis=1).max())


def resolve_background(spec: str, scene: Scene) -> np.ndarray:
    """(3,) float32 RGB in [0, 1] that renders of `scene` are composited onto (training and evaluation).

    spec: "auto" (the scene's own background for NeRF-synthetic data, whose RGBA images were composited
    onto it; black otherwise, as 3DGS/EDGS train real scenes), "scene", "black", "white" or "r,g,b".
    """
    spec = (spec or "auto").strip().lower()
    if spec == "auto":
        spec = "scene" if scene.format == "blender" else "black"
    named = {"black": (0.0, 0.0, 0.0), "white": (1.0, 1.0, 1.0)}
    if spec == "scene":
        return np.asarray(scene.background, dtype=np.float32).reshape(3)
    if spec in named:
        return np.asarray(named[spec], dtype=np.float32)
    try:
        rgb = np.asarray([float(v) for v in spec.split(",")], dtype=np.float32)
    except ValueError:
        rgb = np.zeros(0)
    if rgb.shape != (3,) or not np.all((rgb >= 0) & (rgb <= 1)):
        raise EdgsError(f"background '{spec}': expected auto, scene, black, white or r,g,b in [0, 1]")
    return rgb
