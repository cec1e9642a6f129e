"""Image files of a scene: finding, reading, data factors (images_N folders) and the undistortion cache.

Images are float32 RGB (H, W, 3) in [0, 1]; sizes are (width, height) in pixels. A data factor N
reads images_N/ when the scene has it, else downscales the full-size file by area filtering.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from edgs.errors import SceneError
from edgs.io.files import atomic_path
from edgs.scene.cameras import Camera

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".JPG", ".JPEG", ".PNG", ".bmp", ".tif", ".tiff", ".exr", ".webp")


# -- reading ----------------------------------------------------------------------------------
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


def decode_image(path: Path) -> np.ndarray:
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
    img = decode_image(path)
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


def find_image(folder: Path, name: str) -> Path | None:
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


# -- data factors -----------------------------------------------------------------------------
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


def image_at_factor(root: Path, folder: str, name: str, width: int, height: int, factor: int, check: bool):
    """(path, resize_to, final_w, final_h) of image `name` of a model sized width x height.

    Uses root/folder_N/ when it exists, else root/folder/ downscaled by area filtering.
    """
    if factor > 1 and (root / f"{folder}_{factor}").is_dir():
        path = find_image(root / f"{folder}_{factor}", name)
        if path is None:
            raise SceneError(f"{root / f'{folder}_{factor}' / name}: image not found")
        w, h = image_size(path)
        if abs(w - width / factor) > 1.0 or abs(h - height / factor) > 1.0:
            raise SceneError(f"{path}: image is {w}x{h}, expected about {width / factor:.0f}x{height / factor:.0f} "
                             f"for data factor {factor} of {width}x{height}")
        return path, None, w, h
    path = find_image(root / folder, name)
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


# -- one camera's image -----------------------------------------------------------------------
def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/edgs/undistorted, or ~/.cache/edgs/undistorted."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "edgs" / "undistorted"


class ImageSource:
    """How to produce one camera's image: read, composite, downscale, undistort (cached on disk).

    resize_to: (width, height) of the data factor, or None; remap: the cv2.remap maps
    (map_x, map_y), each float32 (H, W), of a distorted source, or None; lens_key: what
    identifies the lens in the cache key (see `edgs.scene.undistortion.lens_key`).
    """

    def __init__(self, path: Path, resize_to, remap, cache_dir: Path, background, lens_key=()):
        self.path, self.resize_to, self.remap, self.cache_dir, self.background = path, resize_to, remap, cache_dir, background
        self.lens_key = list(lens_key)

    def load(self, camera: Camera) -> np.ndarray:
        """float32 RGB (H, W, 3) in [0, 1] at the camera's size; undistorted ones go through the cache."""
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
        _write_cache(cache_file, img)
        return img

    def load_alpha(self) -> np.ndarray | None:
        """(H, W) float32 opacity of an RGBA source at the camera's size, None without alpha.
        Distorted sources are remapped like their colours."""
        import cv2

        img = decode_image(self.path)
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


def _write_cache(path: Path, img: np.ndarray) -> None:
    """Store an undistorted image (float RGB in [0, 1]) as a 16-bit PNG; an unwritable cache only costs time."""
    import cv2

    try:
        with atomic_path(path) as tmp:
            if not cv2.imwrite(str(tmp), np.round(img[..., ::-1] * 65535.0).astype(np.uint16)):
                raise OSError(f"{path}: could not write the cached image")
    except OSError:
        pass
