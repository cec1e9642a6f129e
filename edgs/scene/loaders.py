"""Scene loaders: COLMAP, NeRF-synthetic (Blender), nerfstudio / instant-ngp transforms.json, LLFF.

    scene = load_scene("data/garden", data_factor=4)          # format auto-detected
    scene = load_scene_config(SceneConfig(path="data/lego", format="blender", background=None))

Every loader produces the same thing: a Scene whose cameras are undistorted pinholes
in OpenCV axes (world-to-camera, pixel centres at +0.5), sorted by name, at the chosen
data factor, with the dataset's own test split where it has one (NeRF-synthetic
transforms_test.json, nerfstudio test_filenames) and otherwise every `test_every`-th
camera in name order (0, 8, 16, ...). Images are decoded lazily, once, and cached by
the Scene; distorted images are undistorted (through pycolmap's camera models, so every
COLMAP model is supported) and cached on disk.

The formats themselves are in edgs.scene.formats (one module each, reader and writer),
images and data factors in edgs.scene.images, undistortion in edgs.scene.undistortion.
Bad input raises SceneError naming the file and the problem.
"""
from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from edgs.errors import SceneError
from edgs.scene.cameras import Camera, Normalization
from edgs.scene.config import SceneConfig, View
from edgs.scene.formats import FORMATS, READERS
from edgs.scene.formats.colmap import model_dir as colmap_model_dir
from edgs.scene.images import ImageSource, default_cache_dir, resolve_data_factor
from edgs.scene.scene import Scene
from edgs.scene.undistortion import lens_key, undistort

logger = logging.getLogger("edgs.scene")


# -- public API -------------------------------------------------------------------------
def load_scene(
    path,
    format: str | None = None,
    data_factor: int | None = None,
    test_every: int = 8,
    background: Sequence[float] | None = (1.0, 1.0, 1.0),
    **kwargs,
) -> Scene:
    """Load a scene folder (see SceneConfig for the options)."""
    return load_scene_config(
        SceneConfig(path=path, format=format, data_factor=data_factor, test_every=test_every, background=background, **kwargs)
    )


def load_scene_config(config: SceneConfig) -> Scene:
    """Load the scene `config` describes: detect the format, pick the data factor, read and assemble."""
    root = Path(config.path)
    if not root.exists():
        raise SceneError(f"{root}: scene folder not found")
    if not root.is_dir():
        raise SceneError(f"{root}: not a folder")
    factor = config.data_factor
    if factor is not None and (isinstance(factor, bool) or int(factor) != factor or factor < 1):
        raise SceneError(f"{root}: data factor must be a positive integer, got {factor}")
    fmt = config.format or detect_format(root)
    if fmt not in FORMATS:
        raise SceneError(f"{root}: unknown scene format '{fmt}'; choose from {', '.join(FORMATS)}")
    factor, note = resolve_data_factor(root, fmt, config.images_folder, None if factor is None else int(factor))
    if note:
        logger.warning(note)
    config = dataclasses.replace(config, data_factor=factor, test_every=int(config.test_every))
    views, points, colors = READERS[fmt](root, config)
    scene = _assemble(root, fmt, views, points, colors, config)
    scene.data_factor, scene.image_note = factor, note
    return scene


def detect_format(root) -> str:
    """The format of a scene folder from its contents (SceneError if none matches)."""
    root = Path(root)
    if (root / "transforms_train.json").is_file():
        return "blender"
    if (root / "transforms.json").is_file():
        return "transforms"
    if colmap_model_dir(root, require_images=True) is not None:
        return "colmap"
    if (root / "poses_bounds.npy").is_file():
        return "llff"
    raise SceneError(
        f"{root}: no scene found (expected sparse/0/ (COLMAP), transforms_train.json (NeRF-synthetic), "
        "transforms.json (nerfstudio) or poses_bounds.npy (LLFF))"
    )


def scene_summary(scene: Scene) -> dict:
    """The facts `edgs scene info` prints (size = first training camera at the chosen factor)."""
    first = (scene.train_cameras or scene.cameras)[0]
    return {
        "root": str(scene.root),
        "format": scene.format,
        "train": len(scene.train_ids),
        "test": len(scene.test_ids),
        "width": first.width,
        "height": first.height,
        "fx": first.fx,
        "fy": first.fy,
        "cx": first.cx,
        "cy": first.cy,
        "data_factor": scene.data_factor,
        "image_folder": _image_folder_name(first),
        "image_note": scene.image_note,
        "points": 0 if scene.points is None else int(len(scene.points)),
        "extent": scene.extent if scene.train_ids else 0.0,
    }


def _image_folder_name(camera: Camera) -> str:
    """The name of the folder holding the camera's image file, or ""."""
    path = getattr(camera, "image_path", None)
    return Path(path).parent.name if path else ""


# -- assembling -----------------------------------------------------------------------------
def _assemble(root: Path, fmt: str, views: list[View], points, colors, config: SceneConfig) -> Scene:
    """The Scene of a reader's views: sorted by name, validated, undistorted, split."""
    views = _sorted_unique(root, views)
    cameras, sources = _cameras_and_sources(views, config)
    train_ids, test_ids = _split(root, views, config)
    background = np.zeros(3) if config.background is None else np.asarray(config.background, dtype=np.float64)

    def image_loader(camera: Camera) -> np.ndarray:
        return sources[camera.name].load(camera)

    def alpha_loader(camera: Camera) -> np.ndarray | None:
        return sources[camera.name].load_alpha()

    return Scene(
        cameras=cameras,
        train_ids=train_ids,
        test_ids=test_ids,
        points=points,
        point_colors=colors,
        format=fmt,
        root=root,
        background=background,
        normalization=Normalization.from_cameras([cameras[i] for i in train_ids]),
        image_loader=image_loader,
        alpha_loader=alpha_loader,
    )


def _sorted_unique(root: Path, views: list[View]) -> list[View]:
    """The views sorted by image name; SceneError when there are none or names repeat."""
    if not views:
        raise SceneError(f"{root}: the scene has no cameras")
    names = [v.camera.name for v in views]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[:3]
        raise SceneError(f"{root}: duplicate image names {dup}")
    return sorted(views, key=lambda v: v.camera.name)


def _cameras_and_sources(views: list[View], config: SceneConfig) -> tuple[list[Camera], dict[str, ImageSource]]:
    """The pinhole camera of every view (undistorted where it has a lens) and {name: its ImageSource}."""
    cache_dir = Path(config.cache_dir) if config.cache_dir else default_cache_dir()
    sources: dict[str, ImageSource] = {}
    cameras = []
    for v in views:
        v.camera.validate(v.path)
        cam, remap = v.camera, None
        if v.lens is not None:
            cam, remap = undistort(v.lens, v.camera)
        cameras.append(cam)
        sources[cam.name] = ImageSource(v.path, v.resize_to, remap, cache_dir, config.background, lens_key(v.lens))
    return cameras, sources


def _split(root: Path, views: list[View], config: SceneConfig) -> tuple[list[int], list[int]]:
    """(train ids, test ids): the dataset's own split (or split.json), else every test_every-th view."""
    if config.use_dataset_split:
        _apply_split_file(root, views)
    has_own = config.use_dataset_split and any(v.split is not None for v in views)
    if has_own:
        train = [i for i, v in enumerate(views) if v.split == "train"]
        test = [i for i, v in enumerate(views) if v.split == "test"]
        if not test:
            raise SceneError(f"{root}: the dataset's test split is empty")
    elif config.test_every > 0:
        test = list(range(0, len(views), config.test_every))
        train = [i for i in range(len(views)) if i % config.test_every != 0]
    else:
        train, test = list(range(len(views))), []
    if not train:
        raise SceneError(f"{root}: the training split is empty ({len(views)} cameras, test_every={config.test_every})")
    return train, test


def _apply_split_file(root: Path, views: list[View]) -> None:
    """Honour root/split.json ({"train": [names], "test": [names]}), as `edgs sfm --known-poses` writes it."""
    path = root / "split.json"
    if not path.is_file() or any(v.split is not None for v in views):
        return
    try:
        split = json.loads(path.read_text())
        train, test = set(split["train"]), set(split["test"])
    except (ValueError, KeyError, TypeError) as exc:
        raise SceneError(f"{path}: not a split file with 'train' and 'test' name lists ({exc})") from exc
    for v in views:
        name = v.camera.name
        v.split = "test" if name in test else "train" if name in train else "unused"
