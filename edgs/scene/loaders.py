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

Bad input raises SceneError naming the file and the problem.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from edgs.errors import SceneError
from edgs.scene.cameras import Camera, Normalization
from edgs.scene.scene import Scene

FORMATS = ("colmap", "blender", "transforms", "llff")
logger = logging.getLogger("edgs.scene")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG", ".bmp", ".tif", ".tiff", ".exr", ".webp")
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips camera y and z axes (its own inverse)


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
            `resolve_data_factor`).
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
class _View:
    """One camera as a format loader found it, before undistortion.

    camera: pinhole part at the final size; lens: a pycolmap.Camera at the same size when
    the lens is distorted (else None); path: the file to read; resize_to: (w, h) when the
    file must be downscaled; split: "train" / "test" from the dataset, or None.
    """

    camera: Camera
    path: Path
    lens: object = None
    resize_to: tuple[int, int] | None = None
    split: str | None = None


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
    reader = {"colmap": _read_colmap, "blender": _read_blender, "transforms": _read_transforms, "llff": _read_llff}[fmt]
    views, points, colors = reader(root, config)
    scene = _assemble(root, fmt, views, points, colors, config)
    scene.data_factor, scene.image_note = factor, note
    return scene


def reduced_image_folders(root: Path, images_folder: str = "images") -> dict[int, Path]:
    """{N: root/images_N} for every downscaled image folder (N >= 2) of a scene."""
    found = {}
    for path in Path(root).glob(f"{images_folder}_*"):
        suffix = path.name[len(images_folder) + 1:]
        if path.is_dir() and suffix.isdigit() and int(suffix) >= 2:
            found[int(suffix)] = path
    return dict(sorted(found.items()))


def resolve_data_factor(root: Path, fmt: str, images_folder: str, data_factor: int | None) -> tuple[int, str]:
    """The data factor to load a scene at, and a note for the user when it was chosen here.

    COLMAP and LLFF scenes are often shared with only images_4/, images_8/ next to the
    model. Without a requested factor (None) they load at 1 when `images_folder`/ exists,
    else from the images_N/ with the smallest N (the largest images). A requested factor
    must be loadable: 1 needs the full-size folder, N needs images_N/ or the full-size
    folder to downscale. Other formats: None means 1. SceneError names what was found.
    """
    if fmt not in ("colmap", "llff"):
        return (1 if data_factor is None else data_factor), ""
    full = root / images_folder
    reduced = reduced_image_folders(root, images_folder)
    found = ", ".join(f"{p.name}/" for p in reduced.values())
    if data_factor is None:
        if full.is_dir() or not reduced:
            return 1, ""  # a missing folder is reported by the reader, naming the image it needs
        factor = min(reduced)
        others = f"; also found {', '.join(p.name + '/' for n, p in reduced.items() if n != factor)}" if len(reduced) > 1 else ""
        return factor, (f"{root}: no full-size {images_folder}/ folder, using {reduced[factor].name}/ (data factor "
                        f"{factor}, the largest images{others}; --data-factor N picks another)")
    if full.is_dir() or data_factor in reduced or not reduced:
        return data_factor, ""
    hint = f"found {found}: use a data factor of {min(reduced)}, or leave it out to use {reduced[min(reduced)].name}/"
    if data_factor == 1:
        raise SceneError(f"{full}: full-size image folder not found ({hint})")
    raise SceneError(f"{root / f'{images_folder}_{data_factor}'}: image folder not found and no full-size "
                     f"{images_folder}/ to downscale ({hint})")


def detect_format(root) -> str:
    """The format of a scene folder from its contents (SceneError if none matches)."""
    root = Path(root)
    if (root / "transforms_train.json").is_file():
        return "blender"
    if (root / "transforms.json").is_file():
        return "transforms"
    if _colmap_model_dir(root, require_images=True) is not None:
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
def _assemble(root: Path, fmt: str, views: list[_View], points, colors, config: SceneConfig) -> Scene:
    if not views:
        raise SceneError(f"{root}: the scene has no cameras")
    names = [v.camera.name for v in views]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})[:3]
        raise SceneError(f"{root}: duplicate image names {dup}")
    views = sorted(views, key=lambda v: v.camera.name)
    cache_dir = Path(config.cache_dir) if config.cache_dir else _default_cache_dir()
    sources: dict[str, _ImageSource] = {}
    cameras = []
    for v in views:
        v.camera.validate(v.path)
        cam, remap = v.camera, None
        if v.lens is not None:
            cam, remap = _undistortion(v.lens, v.camera)
        cameras.append(cam)
        sources[cam.name] = _ImageSource(v.path, v.resize_to, remap, cache_dir, config.background, _lens_key(v.lens))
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


def _split(root: Path, views: list[_View], config: SceneConfig) -> tuple[list[int], list[int]]:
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


def _apply_split_file(root: Path, views: list[_View]) -> None:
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


def _default_cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "edgs" / "undistorted"


# -- images -------------------------------------------------------------------------------
def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header; SceneError if missing or unreadable."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise SceneError(f"{path}: image not found")
    try:
        with Image.open(path) as img:
            return img.size
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise SceneError(f"{path}: unreadable image ({exc.__class__.__name__}: {exc})") from exc


def _decode(path: Path) -> np.ndarray:
    """Decode an image file to float32 (H, W, C) in [0, 1], OpenCV channel order (BGR / BGRA)."""
    import cv2

    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
    if data is None:
        if not path.is_file():
            raise SceneError(f"{path}: image not found")
        raise SceneError(f"{path}: unreadable or corrupt image")
    if data.dtype == np.uint8:
        img = data.astype(np.float32) / 255.0
    elif data.dtype == np.uint16:
        img = data.astype(np.float32) / 65535.0
    else:
        img = data.astype(np.float32)
    return img[..., None] if img.ndim == 2 else img


def read_image(path: Path, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Decode an image to float32 RGB (H, W, 3) in [0, 1]; RGBA is composited onto background."""
    img = _decode(path)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    if img.shape[2] == 4:
        rgb, alpha = img[..., 2::-1], img[..., 3:4]
        if background is not None:
            rgb = rgb * alpha + np.asarray(background, dtype=np.float32) * (1.0 - alpha)
        img = rgb
    else:
        img = img[..., 2::-1]
    return np.ascontiguousarray(img, dtype=np.float32)


class _ImageSource:
    """How to produce one camera's image: read, composite, downscale, undistort (cached on disk)."""

    def __init__(self, path: Path, resize_to, remap, cache_dir: Path, background, lens_key=()):
        self.path, self.resize_to, self.remap, self.cache_dir, self.background = path, resize_to, remap, cache_dir, background
        self.lens_key = list(lens_key)

    def load(self, camera: Camera) -> np.ndarray:
        import cv2

        if self.remap is None:
            return self._read_resized()
        cache_file = self.cache_dir / f"{self._cache_key(camera)}.png"
        if cache_file.is_file():
            data = cv2.imread(str(cache_file), cv2.IMREAD_UNCHANGED)
            if data is not None and data.shape[:2] == (camera.height, camera.width):
                return np.ascontiguousarray(data[..., ::-1].astype(np.float32) / 65535.0)
        map_x, map_y = self.remap
        img = cv2.remap(self._read_resized(), map_x, map_y, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img = np.clip(img, 0.0, 1.0)
        try:
            from edgs.scene.writers import _tmp

            cache_file.parent.mkdir(parents=True, exist_ok=True)
            tmp = _tmp(cache_file)
            if cv2.imwrite(str(tmp), np.round(img[..., ::-1] * 65535.0).astype(np.uint16)):
                os.replace(tmp, cache_file)
        except OSError:
            pass  # an unwritable cache only costs time
        return img

    def load_alpha(self) -> np.ndarray | None:
        """(H, W) float32 opacity of an RGBA source at the camera's size, None without alpha.
        Distorted sources are remapped like their colours."""
        import cv2

        img = _decode(self.path)
        if img.shape[2] != 4:
            return None
        alpha = self._resized(np.ascontiguousarray(img[..., 3]))
        if self.remap is not None:
            alpha = cv2.remap(alpha, *self.remap, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return np.ascontiguousarray(np.clip(alpha, 0.0, 1.0))

    def _read_resized(self) -> np.ndarray:
        return self._resized(read_image(self.path, self.background))

    def _resized(self, img: np.ndarray) -> np.ndarray:
        """img at the data factor's size (INTER_AREA), unchanged when already there."""
        import cv2

        if self.resize_to is not None and (img.shape[1], img.shape[0]) != tuple(self.resize_to):
            img = cv2.resize(img, tuple(self.resize_to), interpolation=cv2.INTER_AREA)
        return img

    def _cache_key(self, camera: Camera) -> str:
        stat = self.path.stat()
        key = json.dumps(
            [str(self.path.resolve()), stat.st_mtime_ns, stat.st_size, self.resize_to, self.background is None,
             None if self.background is None else list(map(float, self.background)),
             [camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy], self.lens_key],
        )
        return hashlib.sha1(key.encode()).hexdigest()[:24]


def _undistortion(lens, camera: Camera) -> tuple[Camera, tuple[np.ndarray, np.ndarray]]:
    """The pinhole camera for the undistorted image and the cv2.remap maps to make it.

    The new camera keeps the image size and is the largest axis-aligned pinhole view
    whose pixels all come from inside the distorted image (like COLMAP's undistorter with
    no blank pixels). Distortion is evaluated with pycolmap, so every COLMAP model works.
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


def _lens_for(model: str, width: int, height: int, params) -> object:
    """A pycolmap camera, or None when it is an undistorted pinhole."""
    import pycolmap

    try:
        lens = pycolmap.Camera(model=model, width=int(width), height=int(height), params=[float(p) for p in params])
    except Exception as exc:  # pycolmap raises ValueError / TypeError for bad models
        raise SceneError(f"unknown or invalid camera model {model} with params {list(params)} ({exc})") from exc
    if not lens.verify_params():
        raise SceneError(f"camera model {model} expects {lens.params_info}, got {len(list(params))} params")
    return _lens_or_none(lens)


# Models that are exactly a pinhole when their distortion parameters are all zero.
_PINHOLE_WHEN_ZERO = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


def _lens_or_none(lens):
    """None when the pycolmap camera is an undistorted pinhole, else the camera itself."""
    extra = np.asarray([lens.params[i] for i in lens.extra_params_idxs()], dtype=float)
    if lens.model.name in _PINHOLE_WHEN_ZERO and not np.any(extra):
        return None
    return lens


def _pinhole_from_lens(lens, name, world_to_camera) -> Camera:
    return Camera(name, lens.width, lens.height, lens.focal_length_x, lens.focal_length_y,
                  lens.principal_point_x, lens.principal_point_y, world_to_camera)


# -- resolution helpers ------------------------------------------------------------------------
def _find_image(folder: Path, name: str) -> Path | None:
    """folder/name, or a file with the same stem and another image extension."""
    path = folder / name
    if path.is_file():
        return path
    stem = Path(name).with_suffix("")
    for ext in IMAGE_EXTENSIONS:
        candidate = folder / stem.with_suffix(ext)
        if candidate.is_file():
            return candidate
    return None


def _at_factor(root: Path, folder: str, name: str, width: int, height: int, factor: int, check: bool):
    """(path, resize_to, final_w, final_h) of image `name` of a model sized width x height.

    Uses root/folder_N/ when it exists, else root/folder/ downscaled by area filtering.
    """
    if factor > 1 and (root / f"{folder}_{factor}").is_dir():
        path = _find_image(root / f"{folder}_{factor}", name)
        if path is None:
            raise SceneError(f"{root / f'{folder}_{factor}' / name}: image not found")
        w, h = image_size(path)
        if abs(w - width / factor) > 1.0 or abs(h - height / factor) > 1.0:
            raise SceneError(f"{path}: image is {w}x{h}, expected about {width / factor:.0f}x{height / factor:.0f} "
                             f"for data factor {factor} of {width}x{height}")
        return path, None, w, h
    path = _find_image(root / folder, name)
    if path is None:
        raise SceneError(f"{root / folder / name}: image not found")
    if check:
        w, h = image_size(path)
        if (w, h) != (width, height):
            raise SceneError(f"{path}: image is {w}x{h}, the camera model says {width}x{height}")
    if factor == 1:
        return path, None, width, height
    w, h = int(round(width / factor)), int(round(height / factor))
    return path, (w, h), w, h


def _scale_view(camera: Camera, lens, width: int, height: int):
    if (width, height) == (camera.width, camera.height):
        return camera, lens
    scaled = camera.scaled(camera.width / width, width=width, height=height)
    if lens is not None:
        lens = _copy_lens(lens)
        lens.rescale(new_width=width, new_height=height)
    return scaled, lens


def _copy_lens(lens):
    import pycolmap

    return pycolmap.Camera(model=lens.model.name, width=lens.width, height=lens.height, params=list(lens.params))


def _lens_key(lens) -> list:
    return [] if lens is None else [lens.model.name, lens.width, lens.height, [float(p) for p in lens.params]]


# -- COLMAP ---------------------------------------------------------------------------------
def _colmap_model_dir(root: Path, require_images: bool = False) -> Path | None:
    for cand in (root / "sparse" / "0", root / "sparse", root):
        for ext in (".bin", ".txt"):
            if (cand / f"cameras{ext}").is_file() and (not require_images or (cand / f"images{ext}").is_file()):
                return cand
    return None


def _read_colmap(root: Path, config: SceneConfig):
    import pycolmap

    model_dir = _colmap_model_dir(root, require_images=True)
    if model_dir is None:
        partial = _colmap_model_dir(root)
        where = partial if partial is not None else root / "sparse" / "0"
        raise SceneError(f"{where}: no complete COLMAP model (needs cameras and images .bin or .txt)")
    _check_colmap_camera_models(model_dir)
    try:
        recon = pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises ValueError/RuntimeError for corrupt models
        raise SceneError(f"{model_dir}: cannot read the COLMAP model ({exc})") from exc
    lenses = {}
    for cid, cam in recon.cameras.items():
        if not cam.verify_params():
            raise SceneError(f"{model_dir}: camera {cid} ({cam.model.name}) has invalid params {list(cam.params)}")
        if not np.all(np.isfinite(cam.params)):
            raise SceneError(f"{model_dir}: camera {cid} has non-finite intrinsics {list(cam.params)}")
        lenses[cid] = cam
    views = []
    for image in recon.images.values():
        if not image.has_pose:
            continue
        cam = lenses[image.camera_id]
        w2c = np.eye(4)
        w2c[:3, :] = image.cam_from_world().matrix()
        base = _pinhole_from_lens(cam, image.name, w2c)
        path, resize_to, w, h = _at_factor(root, config.images_folder, image.name, cam.width, cam.height,
                                           config.data_factor, config.check_images)
        camera, lens = _scale_view(base, _lens_or_none(_copy_lens(cam)), w, h)
        camera = dataclasses.replace(camera, image_path=path)
        views.append(_View(camera, path, lens, resize_to))
    if not views:
        raise SceneError(f"{model_dir}: the COLMAP model has no registered images")
    points = colors = None
    if config.load_points and recon.num_points3D() > 0:
        pts = list(recon.points3D.values())
        points = np.array([p.xyz for p in pts], dtype=np.float64)
        colors = np.array([p.color for p in pts], dtype=np.uint8)
    return views, points, colors


def _check_colmap_camera_models(model_dir: Path) -> None:
    """SceneError naming cameras.bin / cameras.txt when a camera model is unknown or truncated."""
    import pycolmap

    known = {m.value: m.name for m in pycolmap.CameraModelId.__members__.values() if m.name != "INVALID"}
    text = model_dir / "cameras.txt"
    if text.is_file() and not (model_dir / "cameras.bin").is_file():
        for line in text.read_text(errors="replace").splitlines():
            fields = line.split()
            if fields and not line.startswith("#"):
                if len(fields) < 4 or fields[1] not in known.values():
                    raise SceneError(f"{text}: camera {fields[0]} has unknown camera model '{' '.join(fields[1:2])}'")
        return
    path = model_dir / "cameras.bin"
    data = path.read_bytes()
    try:
        (n,) = struct.unpack_from("<Q", data, 0)
        offset = 8
        for _ in range(n):
            cid, model_id, width, height = struct.unpack_from("<iiQQ", data, offset)
            if model_id not in known:
                raise SceneError(f"{path}: camera {cid} has unknown camera model id {model_id}")
            n_params = len(pycolmap.Camera.create_from_model_id(cid, known[model_id], 1.0, 1, 1).params)
            offset += 24 + 8 * n_params
        if offset > len(data):
            raise struct.error
    except struct.error as exc:
        raise SceneError(f"{path}: truncated or corrupt cameras file") from exc


def read_colmap_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """points (P, 3) and colours (P, 3) uint8 of a COLMAP points3D.bin / points3D.txt alone."""
    if path.suffix == ".txt":
        rows = []
        for line in path.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                rows.append([float(x) for x in line.split()[1:7]])
        arr = np.array(rows).reshape(-1, 6)
        return arr[:, :3], arr[:, 3:6].astype(np.uint8)
    data = path.read_bytes()
    try:
        (n,) = struct.unpack_from("<Q", data, 0)
        offset, xyz, rgb = 8, np.zeros((n, 3)), np.zeros((n, 3), dtype=np.uint8)
        for i in range(n):
            _, x, y, z, r, g, b, _, track_len = struct.unpack_from("<Q3d3BdQ", data, offset)
            xyz[i], rgb[i] = (x, y, z), (r, g, b)
            offset += 51 + 8 * track_len
    except struct.error as exc:
        raise SceneError(f"{path}: truncated or corrupt points3D file") from exc
    return xyz, rgb


# -- NeRF-synthetic / nerfstudio -----------------------------------------------------------------
def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise SceneError(f"{path}: not found")
    try:
        meta = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: invalid JSON ({exc})") from exc
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise SceneError(f"{path}: expected an object with a 'frames' list")
    return meta


def _opengl_pose(matrix, source: Path, index: int) -> np.ndarray:
    """World-to-camera (OpenCV) from an OpenGL camera-to-world transform_matrix."""
    try:
        c2w = np.asarray(matrix, dtype=np.float64)
        if c2w.shape == (3, 4):
            c2w = np.vstack([c2w, [0, 0, 0, 1]])
        c2w = c2w.reshape(4, 4)
    except (ValueError, TypeError) as exc:
        raise SceneError(f"{source}: frame {index} has a malformed transform_matrix") from exc
    if not np.all(np.isfinite(c2w)):
        raise SceneError(f"{source}: frame {index} has a non-finite transform_matrix")
    c2w_cv = c2w @ OPENGL_TO_OPENCV
    R, t = c2w_cv[:3, :3], c2w_cv[:3, 3]
    w2c = np.eye(4)
    w2c[:3, :3] = R.T
    w2c[:3, 3] = -R.T @ t
    return w2c


def _frame_intrinsics(meta: dict, frame: dict, width: int, height: int, source: Path):
    """(fx, fy, cx, cy, model, distortion params) from nerfstudio / instant-ngp keys."""
    def get(key, default=None):
        return frame.get(key, meta.get(key, default))

    fx, fy = get("fl_x"), get("fl_y")
    try:
        if fx is None:
            angle_x = get("camera_angle_x")
            if angle_x is None:
                raise SceneError(f"{source}: no focal length (fl_x or camera_angle_x)")
            fx = 0.5 * width / np.tan(0.5 * float(angle_x))
        if fy is None:
            angle_y = get("camera_angle_y")
            fy = float(fx) if angle_y is None else 0.5 * height / np.tan(0.5 * float(angle_y))
        cx, cy = float(get("cx", width / 2.0)), float(get("cy", height / 2.0))
        model = str(get("camera_model", "OPENCV")).upper()
        k1, k2, k3, k4, p1, p2 = (float(get(k, 0.0)) for k in ("k1", "k2", "k3", "k4", "p1", "p2"))
        fx, fy = float(fx), float(fy)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{source}: malformed intrinsics ({exc})") from exc
    if not np.all(np.isfinite([fx, fy, cx, cy, k1, k2, k3, k4, p1, p2])):
        raise SceneError(f"{source}: non-finite intrinsics fl_x={fx} fl_y={fy} cx={cx} cy={cy}")
    if model in ("OPENCV", "PERSPECTIVE", "PINHOLE"):
        if k3 or k4:
            return fx, fy, cx, cy, "FULL_OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, 0.0, 0.0]
        return fx, fy, cx, cy, "OPENCV", [fx, fy, cx, cy, k1, k2, p1, p2]
    if model in ("OPENCV_FISHEYE", "FISHEYE"):
        return fx, fy, cx, cy, "OPENCV_FISHEYE", [fx, fy, cx, cy, k1, k2, k3, k4]
    raise SceneError(f"{source}: unsupported camera_model '{model}' (OPENCV or OPENCV_FISHEYE)")


def _transforms_views(root: Path, json_path: Path, meta: dict, split: str | None, config: SceneConfig):
    views = []
    for i, frame in enumerate(meta["frames"]):
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise SceneError(f"{json_path}: frame {i} needs 'file_path' and 'transform_matrix'")
        rel = Path(str(frame["file_path"]))
        path = _find_image(root / rel.parent, rel.name) if rel.suffix else _find_image(root / rel.parent, rel.name + ".png")
        if path is None:
            raise SceneError(f"{root / rel}: image not found (frame {i} of {json_path.name})")
        name = path.relative_to(root).as_posix()
        w2c = _opengl_pose(frame["transform_matrix"], json_path, i)
        width, height = frame.get("w", meta.get("w")), frame.get("h", meta.get("h"))
        if width is None or height is None or config.check_images:
            actual = image_size(path)
            if width is not None and (int(width), int(height)) != actual:
                raise SceneError(f"{path}: image is {actual[0]}x{actual[1]}, {json_path.name} says {width}x{height}")
            width, height = actual
        fx, fy, cx, cy, model, params = _frame_intrinsics(meta, frame, int(width), int(height), json_path)
        base = Camera(name, width, height, fx, fy, cx, cy, w2c)
        lens = _lens_for(model, width, height, params)
        path, resize_to, w, h = _transforms_at_factor(root, rel, path, int(width), int(height), config.data_factor)
        camera, lens = _scale_view(base, lens, w, h)
        views.append(_View(dataclasses.replace(camera, image_path=path), path, lens, resize_to, split))
    return views


def _transforms_at_factor(root: Path, rel: Path, path: Path, width: int, height: int, factor: int):
    """nerfstudio convention: images/x.png -> images_N/x.png when present, else downscale."""
    if factor == 1:
        return path, None, width, height
    parts = path.relative_to(root).parts
    if len(parts) > 1:
        candidate = _find_image(root / f"{parts[0]}_{factor}" / Path(*parts[1:-1]), parts[-1])
        if candidate is not None:
            w, h = image_size(candidate)
            return candidate, None, w, h
    w, h = int(round(width / factor)), int(round(height / factor))
    return path, (w, h), w, h


def _read_blender(root: Path, config: SceneConfig):
    """transforms_train.json (+ transforms_test.json, or transforms_val.json when there is no test file)."""
    views = _transforms_views(root, root / "transforms_train.json", _read_json(root / "transforms_train.json"), "train", config)
    test_file = next((p for p in (root / "transforms_test.json", root / "transforms_val.json") if p.is_file()), None)
    if test_file is None:
        for v in views:  # no split of its own: every N-th camera
            v.split = None
        return views, None, None
    meta = _read_json(test_file)
    if not meta["frames"] and config.use_dataset_split:
        raise SceneError(f"{test_file}: the dataset's test split is empty (no frames)")
    return views + _transforms_views(root, test_file, meta, "test", config), None, None


def _read_transforms(root: Path, config: SceneConfig):
    path = root / "transforms.json"
    meta = _read_json(path)
    views = _transforms_views(root, path, meta, None, config)
    test_names = meta.get("test_filenames") or meta.get("val_filenames")
    train_names = meta.get("train_filenames")
    if test_names:
        test_set = {Path(n).as_posix().lstrip("./") for n in test_names}
        train_set = None if not train_names else {Path(n).as_posix().lstrip("./") for n in train_names}
        for v in views:
            rel = v.camera.name
            if rel in test_set:
                v.split = "test"
            elif train_set is None or rel in train_set:
                v.split = "train"
            else:
                v.split = "unused"
    points = colors = None
    ply = meta.get("ply_file_path")
    if config.load_points and ply:
        points, colors = _read_ply_points(root / ply)
    return views, points, colors


def _read_ply_points(path: Path):
    from plyfile import PlyData

    if not path.is_file():
        raise SceneError(f"{path}: point cloud not found (ply_file_path)")
    try:
        vertex = PlyData.read(str(path))["vertex"]
        points = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
        names = vertex.data.dtype.names
        if all(c in names for c in ("red", "green", "blue")):
            colors = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1).astype(np.uint8)
        else:
            colors = np.full((len(points), 3), 128, dtype=np.uint8)
    except Exception as exc:  # plyfile raises several kinds
        raise SceneError(f"{path}: unreadable point cloud ({exc})") from exc
    return points, colors


# -- LLFF -------------------------------------------------------------------------------
def _read_llff(root: Path, config: SceneConfig):
    pb_path = root / "poses_bounds.npy"
    if not pb_path.is_file():
        raise SceneError(f"{pb_path}: not found")
    try:
        poses_bounds = np.load(pb_path)
    except (ValueError, OSError, EOFError) as exc:
        raise SceneError(f"{pb_path}: unreadable ({exc})") from exc
    if poses_bounds.ndim != 2 or poses_bounds.shape[1] != 17:
        raise SceneError(f"{pb_path}: expected an (N, 17) array, got {poses_bounds.shape}")
    factor = config.data_factor
    folder_name = config.images_folder if factor == 1 else f"{config.images_folder}_{factor}"
    folder = root / folder_name
    resize = False
    if not folder.is_dir():
        folder, resize = root / config.images_folder, True
        if not folder.is_dir():
            present = sorted(p.name for p in root.glob(f"{config.images_folder}_*") if p.is_dir())
            hint = f" (found {', '.join(present)}: use a data factor of {present[0].split('_')[-1]})" if present else ""
            raise SceneError(f"{root / folder_name}: image folder not found{hint}")
    files = sorted(p for p in folder.iterdir() if p.suffix in IMAGE_EXTENSIONS and not p.name.startswith("."))
    if len(files) != len(poses_bounds):
        raise SceneError(f"{folder}: {len(files)} images but {pb_path.name} has {len(poses_bounds)} poses")
    poses = poses_bounds[:, :15].reshape(-1, 3, 5)
    if not np.all(np.isfinite(poses)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1))[0])
        raise SceneError(f"{pb_path}: pose {bad} ({files[bad].name}) is not finite")
    views, first_size = [], None
    for k, (pose, path) in enumerate(zip(poses, files)):
        full_h, full_w, focal = pose[:, 4]
        if not (focal > 0 and full_w > 0 and full_h > 0):
            raise SceneError(f"{pb_path}: pose {k} ({path.name}) has invalid H W focal {pose[:, 4].tolist()}")
        w, h = image_size(path) if (config.check_images or k == 0) else first_size
        first_size = (w, h) if k == 0 else first_size
        resize_to = None
        if resize and factor > 1:
            resize_to = (int(round(w / factor)), int(round(h / factor)))
            w, h = resize_to
        down, right, back, center = pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3]
        R = np.stack([right, down, -back], axis=0)  # rows: camera x, y, z axes in world
        w2c = np.eye(4)
        w2c[:3, :3] = R
        w2c[:3, 3] = -R @ center
        sx, sy = w / full_w, h / full_h
        cam = Camera(path.name, w, h, focal * sx, focal * sy, w / 2.0, h / 2.0, w2c, image_path=path)
        views.append(_View(cam, path, None, resize_to))
    points = colors = None
    if config.load_points:
        for cand in (root / "sparse" / "0" / "points3D.bin", root / "sparse" / "0" / "points3D.txt"):
            if cand.is_file():
                points, colors = read_colmap_points(cand)
                break
    return views, points, colors
