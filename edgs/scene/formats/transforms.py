"""Transforms-JSON scenes: NeRF-synthetic ("blender") and nerfstudio / instant-ngp ("transforms").

* NeRF-synthetic: transforms_{train,test}.json (or _val as the test split) with camera_angle_x and an
  OpenGL camera-to-world transform_matrix per frame, RGBA PNGs. It assumes a centred principal point
  and square pixels; our writer adds the nerfstudio keys fl_x, fl_y, cx, cy, w, h so that our reader
  gets the exact intrinsics back (other readers fall back to camera_angle_x).
* nerfstudio / instant-ngp transforms.json: intrinsics shared or per frame, camera_model OPENCV or
  OPENCV_FISHEYE with k1.. p2, optional test_filenames / train_filenames and ply_file_path.

Poses are converted between OpenGL camera axes (x right, y up, z back) and the OpenCV ones edgs uses
(x right, y down, z forward); intrinsics are in pixels.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from edgs.errors import SceneError
from edgs.io.files import atomic_path, write_json
from edgs.scene.cameras import Camera
from edgs.scene.config import SceneConfig, View
from edgs.scene.images import find_image, image_size
from edgs.scene.undistortion import lens_for, scale_view
from edgs.scene.writers import save_image_atomic

# OpenGL <-> OpenCV camera axes: flips camera y and z (its own inverse, so it converts both ways).
OPENGL_OPENCV_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


# -- poses and intrinsics -------------------------------------------------------------------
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
    c2w_cv = c2w @ OPENGL_OPENCV_FLIP
    R, t = c2w_cv[:3, :3], c2w_cv[:3, 3]
    w2c = np.eye(4)
    w2c[:3, :3] = R.T
    w2c[:3, 3] = -R.T @ t
    return w2c


def opengl_camera_to_world(cam: Camera) -> np.ndarray:
    """(4, 4) camera-to-world with OpenGL camera axes (NeRF / nerfstudio transform_matrix)."""
    return cam.camera_to_world @ OPENGL_OPENCV_FLIP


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


# -- reading --------------------------------------------------------------------------------
def _read_json(path: Path) -> dict:
    """A transforms file: an object with a 'frames' list (SceneError otherwise)."""
    if not path.is_file():
        raise SceneError(f"{path}: not found")
    try:
        meta = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: invalid JSON ({exc})") from exc
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise SceneError(f"{path}: expected an object with a 'frames' list")
    return meta


def _transforms_views(root: Path, json_path: Path, meta: dict, split: str | None, config: SceneConfig) -> list[View]:
    """One View per frame of a transforms file, at the data factor."""
    views = []
    for i, frame in enumerate(meta["frames"]):
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise SceneError(f"{json_path}: frame {i} needs 'file_path' and 'transform_matrix'")
        rel = Path(str(frame["file_path"]))
        path = find_image(root / rel.parent, rel.name) if rel.suffix else find_image(root / rel.parent, rel.name + ".png")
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
        lens = lens_for(model, width, height, params)
        path, resize_to, w, h = _transforms_at_factor(root, path, int(width), int(height), config.data_factor)
        camera, lens = scale_view(base, lens, w, h)
        views.append(View(dataclasses.replace(camera, image_path=path), path, lens, resize_to, split))
    return views


def _transforms_at_factor(root: Path, path: Path, width: int, height: int, factor: int):
    """nerfstudio convention: images/x.png -> images_N/x.png when present, else downscale."""
    if factor == 1:
        return path, None, width, height
    parts = path.relative_to(root).parts
    if len(parts) > 1:
        candidate = find_image(root / f"{parts[0]}_{factor}" / Path(*parts[1:-1]), parts[-1])
        if candidate is not None:
            w, h = image_size(candidate)
            return candidate, None, w, h
    w, h = int(round(width / factor)), int(round(height / factor))
    return path, (w, h), w, h


def read_blender(root: Path, config: SceneConfig):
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


def read_transforms(root: Path, config: SceneConfig):
    """transforms.json: views with the split of test_filenames / train_filenames, points of ply_file_path."""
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
    """points (P, 3) float64 and colours (P, 3) uint8 (grey 128 without colours) of a .ply point cloud."""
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


# -- writing --------------------------------------------------------------------------------
def _intrinsics_keys(cam: Camera) -> dict:
    return {"fl_x": cam.fx, "fl_y": cam.fy, "cx": cam.cx, "cy": cam.cy, "w": cam.width, "h": cam.height}


def write_blender(root, cameras, images, train_ids, test_ids) -> None:
    """NeRF-synthetic layout; alpha is 1 everywhere (the room fills every pixel)."""
    root = Path(root)
    for split, ids in (("train", train_ids), ("test", test_ids)):
        frames = []
        for i in ids:
            cam = cameras[i]
            stem = Path(cam.name).stem
            save_image_atomic(root / split / f"{stem}.png", images[i], alpha=np.ones(images[i].shape[:2]))
            frames.append({"file_path": f"./{split}/{stem}", "transform_matrix": opengl_camera_to_world(cam).tolist()})
        cam0 = cameras[0]
        meta = {"camera_angle_x": float(2 * np.arctan(cam0.width / (2 * cam0.fx))), **_intrinsics_keys(cam0), "frames": frames}
        write_json(root / f"transforms_{split}.json", meta)


def write_transforms(root, cameras, images, points=None, colors=None) -> None:
    """nerfstudio transforms.json with shared intrinsics (OPENCV model, zero or given distortion)."""
    root = Path(root)
    cam0 = cameras[0]
    meta = {"camera_model": "OPENCV_FISHEYE" if cam0.distortion_model == "fisheye" else "OPENCV", **_intrinsics_keys(cam0)}
    c = np.zeros(4)
    c[: min(4, len(cam0.distortion))] = cam0.distortion[:4]
    if cam0.distortion_model == "fisheye":
        meta.update(k1=c[0], k2=c[1], k3=c[2], k4=c[3])
    else:
        meta.update(k1=c[0], k2=c[1], p1=c[2], p2=c[3])
    frames = []
    for cam, img in zip(cameras, images):
        save_image_atomic(root / "images" / cam.name, img)
        frames.append({"file_path": f"images/{cam.name}", "transform_matrix": opengl_camera_to_world(cam).tolist()})
    meta["frames"] = frames
    if points is not None:
        write_ply_points(root / "sparse_pc.ply", points, colors)
        meta["ply_file_path"] = "sparse_pc.ply"
    write_json(root / "transforms.json", meta)


def write_ply_points(path, points, colors) -> None:
    """Binary .ply with x y z (float32) and red green blue (uint8), as nerfstudio writes."""
    from plyfile import PlyData, PlyElement

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    data = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, axis in enumerate("xyz"):
        data[axis] = points[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        data[channel] = colors[:, k]
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(data, "vertex")]).write(str(tmp))
