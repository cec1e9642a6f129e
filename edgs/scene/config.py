"""What loading a scene is asked for (SceneConfig) and what a format reader hands back per camera (View)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from edgs.scene.cameras import Camera


@dataclass
class SceneConfig:
    """How to load a scene.

    Attributes:
        path: the scene folder.
        format: "colmap" | "blender" | "transforms" | "llff", or None to detect it.
        data_factor: integer downscale; uses an existing images_N folder, else resizes
            with area filtering (intrinsics scaled with the pixel-centre convention).
            None (not given): 1, except for COLMAP and LLFF scenes that have no full-size
            image folder but images_N/ folders: then the one with the largest images
            (smallest N), with intrinsics scaled to its real image size (see
            `edgs.scene.images.resolve_data_factor`).
        test_every: hold out cameras 0, N, 2N... (name order) when the dataset has no
            split of its own; 0 puts every camera in train.
        use_dataset_split: use the dataset's own split where it has one.
        background: RGB in [0, 1] that RGBA images are composited onto; None drops alpha.
        images_folder: image folder name for COLMAP and LLFF ("images").
        cache_dir: where undistorted images are cached (default
            $XDG_CACHE_HOME/edgs/undistorted or ~/.cache/edgs/undistorted).
        load_points: read the sparse points (COLMAP points3D, LLFF sparse/0, transforms ply).
        check_images: read every image header at load time (missing / unreadable files
            fail early, not in the middle of training).
    """

    path: Path | str
    format: str | None = None
    data_factor: int | None = None
    test_every: int = 8
    use_dataset_split: bool = True
    background: Sequence[float] | None = (1.0, 1.0, 1.0)
    images_folder: str = "images"
    cache_dir: Path | str | None = None
    load_points: bool = True
    check_images: bool = True


@dataclass
class View:
    """One camera as a format reader found it, before undistortion.

    camera: pinhole part at the final size (pixels); path: the image file to read;
    lens: a pycolmap.Camera at the same size when the lens is distorted (else None);
    resize_to: (width, height) in pixels when the file must be downscaled;
    split: "train" / "test" / "unused" from the dataset, or None when it has no split.
    """

    camera: Camera
    path: Path
    lens: object = None
    resize_to: tuple[int, int] | None = None
    split: str | None = None
