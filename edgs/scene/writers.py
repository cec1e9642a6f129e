"""Writers for the scene layouts the loaders read (used by the generated scene).

Every file is written to a temporary name and renamed (atomic).

* COLMAP: own binary writer for cameras.bin / images.bin / points3D.bin (the classic
  layout; COLMAP >= 3.12 and pycolmap 4 read it and add trivial rigs and frames).
* NeRF-synthetic ("blender"): transforms_{train,test}.json with camera_angle_x and
  OpenGL camera-to-world transform_matrix, RGBA PNGs. NeRF-synthetic assumes a centred
  principal point and square pixels; we add the nerfstudio keys fl_x, fl_y, cx, cy,
  w, h so that our loader reads the exact intrinsics (other readers fall back to
  camera_angle_x).
* nerfstudio / instant-ngp transforms.json: shared intrinsics and camera_model.
* LLFF: poses_bounds.npy (N, 17) + images/. LLFF stores one focal and assumes a
  centred principal point, so the images are cropped until the principal point is the
  image centre (exact for whole-pixel offsets); the crop is recorded in
  llff/crop.json (ignored by other readers).
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import cv2
import numpy as np

from edgs.errors import SceneError
from edgs.scene.cameras import Camera

FORMATS = ("colmap", "blender", "transforms", "llff")

# OpenCV camera axes (x right, y down, z forward) <-> OpenGL (x right, y up, z back).
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


# -- atomic file helpers ------------------------------------------------------------------
def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")


def write_bytes_atomic(path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_json_atomic(path, obj) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=2) + "\n").encode())


def save_npy_atomic(path, array: np.ndarray) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    with open(tmp, "wb") as f:
        np.save(f, array)
    os.replace(tmp, path)


def save_image_atomic(path, rgb: np.ndarray, alpha: np.ndarray | None = None) -> None:
    """Save float RGB (H, W, 3) in [0, 1] (and optional alpha (H, W)) as 8-bit PNG/JPEG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.clip(np.round(np.asarray(rgb, dtype=np.float64) * 255), 0, 255).astype(np.uint8)[..., ::-1]
    if alpha is not None:
        a = np.clip(np.round(np.asarray(alpha, dtype=np.float64) * 255), 0, 255).astype(np.uint8)
        img = np.concatenate([img, a[..., None]], axis=2)
    tmp = _tmp(path)
    if not cv2.imwrite(str(tmp), np.ascontiguousarray(img)):
        raise SceneError(f"{path}: could not write image")
    os.replace(tmp, path)


# -- camera (de)serialisation ----------------------------------------------------------------
def camera_to_dict(cam: Camera) -> dict:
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
    return Camera(
        d["name"], d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"], np.array(d["world_to_camera"]),
        distortion_model=d.get("distortion_model", "none"), distortion=np.array(d.get("distortion", [])),
    )


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> unit quaternion (w, x, y, z) with w >= 0 (Hamilton, as COLMAP)."""
    R = np.asarray(R, dtype=np.float64)
    # Largest-diagonal method, numerically stable for every rotation.
    m = np.array(
        [
            [R[0, 0] - R[1, 1] - R[2, 2], R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]],
            [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]],
            [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]],
            [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
        ]
    ) / 3.0
    vals, vecs = np.linalg.eigh(m)
    x, y, z, w = vecs[:, np.argmax(vals)]
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def opengl_camera_to_world(cam: Camera) -> np.ndarray:
    """(4, 4) camera-to-world with OpenGL camera axes (NeRF / nerfstudio transform_matrix)."""
    return cam.camera_to_world @ OPENCV_TO_OPENGL


# -- COLMAP ------------------------------------------------------------------------------
COLMAP_MODEL_IDS = {"PINHOLE": 1, "OPENCV": 4, "OPENCV_FISHEYE": 5}


def _colmap_camera(cam: Camera) -> tuple[str, list[float]]:
    if cam.distortion_model == "none":
        return "PINHOLE", [cam.fx, cam.fy, cam.cx, cam.cy]
    c = np.zeros(4)
    c[: min(4, len(cam.distortion))] = cam.distortion[:4]
    if cam.distortion_model == "opencv":
        return "OPENCV", [cam.fx, cam.fy, cam.cx, cam.cy, *c]
    if cam.distortion_model == "fisheye":
        return "OPENCV_FISHEYE", [cam.fx, cam.fy, cam.cx, cam.cy, *c]
    raise SceneError(f"cannot write distortion model '{cam.distortion_model}' to COLMAP")


def write_colmap_model(sparse_dir, cameras: list[Camera], points, colors, visibility) -> None:
    """Write cameras.bin, images.bin, points3D.bin (one COLMAP camera per distinct intrinsics).

    visibility (P, C) bool: which cameras observe each point (its track); the 2D
    observations are the exact projections (distorted for distorted cameras).
    """
    from edgs.scene.synthetic import distort_normalized

    sparse_dir = Path(sparse_dir)
    intrinsics: dict[tuple, int] = {}
    cam_ids = []
    for cam in cameras:
        model, params = _colmap_camera(cam)
        key = (model, cam.width, cam.height, *params)
        cam_ids.append(intrinsics.setdefault(key, len(intrinsics) + 1))
    out = bytearray(struct.pack("<Q", len(intrinsics)))
    for key, cid in intrinsics.items():
        model, w, h, *params = key
        out += struct.pack("<iiQQ", cid, COLMAP_MODEL_IDS[model], w, h) + struct.pack(f"<{len(params)}d", *params)
    write_bytes_atomic(sparse_dir / "cameras.bin", bytes(out))

    points = np.asarray(points, dtype=np.float64)
    visibility = np.asarray(visibility, dtype=bool)
    tracks: list[list[tuple[int, int]]] = [[] for _ in range(len(points))]
    out = bytearray(struct.pack("<Q", len(cameras)))
    for j, cam in enumerate(cameras):
        image_id = j + 1
        q = rotation_to_quaternion(cam.world_to_camera[:3, :3])
        out += struct.pack("<i7di", image_id, *q, *cam.world_to_camera[:3, 3], cam_ids[j])
        out += cam.name.encode() + b"\0"
        seen = np.flatnonzero(visibility[:, j])
        local = points[seen] @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
        x, y = local[:, 0] / local[:, 2], local[:, 1] / local[:, 2]
        if cam.distortion_model != "none":
            x, y = distort_normalized(x, y, cam.distortion_model, cam.distortion)
        uv = np.stack([cam.fx * x + cam.cx, cam.fy * y + cam.cy], axis=1)
        out += struct.pack("<Q", len(seen))
        for k, (p, (u, v)) in enumerate(zip(seen, uv)):
            out += struct.pack("<ddq", u, v, int(p) + 1)
            tracks[p].append((image_id, k))
    write_bytes_atomic(sparse_dir / "images.bin", bytes(out))

    write_points3d(sparse_dir / "points3D.bin", points, colors, tracks)


def write_points3d(path, points, colors, tracks=None) -> None:
    """COLMAP points3D.bin; tracks: per point a list of (image_id, point2D_idx), or None (empty)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    tracks = tracks if tracks is not None else [[] for _ in range(len(points))]
    out = bytearray(struct.pack("<Q", len(points)))
    for p, (xyz, rgb, track) in enumerate(zip(points, colors, tracks)):
        out += struct.pack("<Q3d3Bd", p + 1, *xyz, *rgb, 0.0) + struct.pack("<Q", len(track))
        for image_id, k in track:
            out += struct.pack("<ii", image_id, k)
    write_bytes_atomic(path, bytes(out))


def write_colmap(root, cameras, images, points, colors, visibility) -> None:
    root = Path(root)
    for cam, img in zip(cameras, images):
        save_image_atomic(root / "images" / cam.name, img)
    write_colmap_model(root / "sparse" / "0", cameras, points, colors, visibility)


# -- NeRF-synthetic / nerfstudio ------------------------------------------------------------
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
        write_json_atomic(root / f"transforms_{split}.json", meta)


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
    write_json_atomic(root / "transforms.json", meta)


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
    path = Path(path)
    tmp = _tmp(path)
    PlyData([PlyElement.describe(data, "vertex")]).write(str(tmp))
    os.replace(tmp, path)


# -- LLFF ---------------------------------------------------------------------------------
def llff_crop(cam: Camera) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) pixels to crop so that the principal point is centred."""
    dx, dy = cam.cx - cam.width / 2, cam.cy - cam.height / 2
    if abs(2 * dx - round(2 * dx)) > 1e-9 or abs(2 * dy - round(2 * dy)) > 1e-9:
        raise SceneError("LLFF export needs a principal point offset by whole or half pixels")
    dx2, dy2 = int(round(2 * dx)), int(round(2 * dy))
    return max(dx2, 0), max(dy2, 0), max(-dx2, 0), max(-dy2, 0)


def write_llff(root, cameras, images, renders, points=None, colors=None) -> None:
    """poses_bounds.npy: per row the 3x5 [down, right, back | centre | H W f] (row-major), near, far.

    Like the fern release, sparse points go to sparse/0/points3D.bin alone (no images.bin).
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
    write_json_atomic(root / "crop.json", {"left": left, "top": top, "right": right, "bottom": bottom})
