"""LLFF scenes: poses_bounds.npy (N, 17) + images/ (or images_N/), sparse points in sparse/0/points3D.

Each row of poses_bounds.npy is a 3x5 matrix, row-major, then near and far: the camera's axes in
world coordinates as columns [down, right, back], its centre, and [H, W, focal] of the full-size
images (pixels); near / far bound the scene depth. LLFF stores one focal and assumes a centred
principal point, so our writer crops the images until the principal point is the image centre
(exact for whole-pixel offsets) and records the crop in crop.json (ignored by other readers).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from edgs.errors import SceneError
from edgs.io.files import write_json
from edgs.scene.cameras import Camera
from edgs.scene.config import SceneConfig, View
from edgs.scene.formats.colmap import read_colmap_points, write_points3d
from edgs.scene.images import IMAGE_EXTENSIONS, image_size
from edgs.scene.writers import save_image_atomic, save_npy_atomic


# -- reading --------------------------------------------------------------------------------
def read_llff(root: Path, config: SceneConfig):
    """(views, points (P, 3) float64 or None, colours (P, 3) uint8 or None) of an LLFF scene."""
    pb_path = root / "poses_bounds.npy"
    poses_bounds = _read_poses_bounds(pb_path)
    folder, resize = _image_folder(root, config.images_folder, config.data_factor)
    files = sorted(p for p in folder.iterdir() if p.suffix in IMAGE_EXTENSIONS and not p.name.startswith("."))
    if len(files) != len(poses_bounds):
        raise SceneError(f"{folder}: {len(files)} images but {pb_path.name} has {len(poses_bounds)} poses")
    poses = poses_bounds[:, :15].reshape(-1, 3, 5)
    if not np.all(np.isfinite(poses)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1))[0])
        raise SceneError(f"{pb_path}: pose {bad} ({files[bad].name}) is not finite")
    factor = config.data_factor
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
        sx, sy = w / full_w, h / full_h
        cam = Camera(path.name, w, h, focal * sx, focal * sy, w / 2.0, h / 2.0, _world_to_camera(pose), image_path=path)
        views.append(View(cam, path, None, resize_to))
    points = colors = None
    if config.load_points:
        for cand in (root / "sparse" / "0" / "points3D.bin", root / "sparse" / "0" / "points3D.txt"):
            if cand.is_file():
                points, colors = read_colmap_points(cand)
                break
    return views, points, colors


def _read_poses_bounds(path: Path) -> np.ndarray:
    """The (N, 17) array of poses_bounds.npy (SceneError when missing, unreadable or misshaped)."""
    if not path.is_file():
        raise SceneError(f"{path}: not found")
    try:
        poses_bounds = np.load(path)
    except (ValueError, OSError, EOFError) as exc:
        raise SceneError(f"{path}: unreadable ({exc})") from exc
    if poses_bounds.ndim != 2 or poses_bounds.shape[1] != 17:
        raise SceneError(f"{path}: expected an (N, 17) array, got {poses_bounds.shape}")
    return poses_bounds


def _image_folder(root: Path, images_folder: str, factor: int) -> tuple[Path, bool]:
    """(folder to read, whether its images must be downscaled by `factor`): images_N/, else images/."""
    folder_name = images_folder if factor == 1 else f"{images_folder}_{factor}"
    folder = root / folder_name
    if folder.is_dir():
        return folder, False
    folder = root / images_folder
    if not folder.is_dir():
        present = sorted(p.name for p in root.glob(f"{images_folder}_*") if p.is_dir())
        hint = f" (found {', '.join(present)}: use a data factor of {present[0].split('_')[-1]})" if present else ""
        raise SceneError(f"{root / folder_name}: image folder not found{hint}")
    return folder, True


def _world_to_camera(pose: np.ndarray) -> np.ndarray:
    """(4, 4) OpenCV world-to-camera of a (3, 5) LLFF pose [down, right, back | centre | H W f]."""
    down, right, back, center = pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3]
    R = np.stack([right, down, -back], axis=0)  # rows: camera x, y, z axes in world
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ center
    return w2c


# -- writing --------------------------------------------------------------------------------
def llff_crop(cam: Camera) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) pixels to crop so that the principal point is centred."""
    dx, dy = cam.cx - cam.width / 2, cam.cy - cam.height / 2
    if abs(2 * dx - round(2 * dx)) > 1e-9 or abs(2 * dy - round(2 * dy)) > 1e-9:
        raise SceneError("LLFF export needs a principal point offset by whole or half pixels")
    dx2, dy2 = int(round(2 * dx)), int(round(2 * dy))
    return max(dx2, 0), max(dy2, 0), max(-dx2, 0), max(-dy2, 0)


def write_llff(root, cameras, images, renders, points=None, colors=None) -> None:
    """poses_bounds.npy: per row the 3x5 [down, right, back | centre | H W f] (row-major), near, far.

    renders: per camera (rgb, depth) with depth (H, W) camera z, whose 0.5 and 99.5
    percentiles are near and far. Like the fern release, sparse points go to
    sparse/0/points3D.bin alone (no images.bin).
    """
    root = Path(root)
    if points is not None:
        write_points3d(root / "sparse" / "0" / "points3D.bin", points, colors)
    rows = []
    for cam, img, (_, depth) in zip(cameras, images, renders):
        if abs(cam.fx - cam.fy) > 1e-9 * cam.fx:
            raise SceneError("LLFF export needs fx == fy")
        left, top, right, bottom = llff_crop(cam)
        crop = img[top : cam.height - bottom, left : cam.width - right]
        save_image_atomic(root / "images" / cam.name, crop)
        c2w = cam.camera_to_world
        axes = np.stack([c2w[:3, 1], c2w[:3, 0], -c2w[:3, 2]], axis=1)
        hwf = np.array([crop.shape[0], crop.shape[1], cam.fx])
        mat = np.concatenate([axes, c2w[:3, 3:4], hwf[:, None]], axis=1)
        near, far = np.percentile(depth, 0.5), np.percentile(depth, 99.5)
        rows.append(np.concatenate([mat.ravel(), [near, far]]))
    save_npy_atomic(root / "poses_bounds.npy", np.array(rows))
    left, top, right, bottom = llff_crop(cameras[0])
    write_json(root / "crop.json", {"left": left, "top": top, "right": right, "bottom": bottom})
