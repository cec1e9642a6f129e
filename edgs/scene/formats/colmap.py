"""COLMAP scenes: images/ + sparse/0/ with cameras, images, points3D (.bin or .txt).

Reading goes through pycolmap (every camera model, the classic layout and COLMAP >= 3.12 with
rigs and frames); distorted cameras come back with their lens for undistortion. Writing is our
own binary writer of cameras.bin / images.bin / points3D.bin (the classic layout; COLMAP >= 3.12
and pycolmap 4 read it and add trivial rigs and frames). Poses are world-to-camera in OpenCV
axes, intrinsics in pixels with the pixel-centre convention: both pass through unchanged.
"""
from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import numpy as np

from edgs.errors import SceneError
from edgs.io.files import write_bytes
from edgs.scene.cameras import Camera
from edgs.scene.config import SceneConfig, View
from edgs.scene.distortion import distort_normalized
from edgs.scene.images import image_at_factor
from edgs.scene.undistortion import copy_lens, lens_or_none, pinhole_from_lens, scale_view
from edgs.scene.writers import save_image_atomic

COLMAP_MODEL_IDS = {"PINHOLE": 1, "OPENCV": 4, "OPENCV_FISHEYE": 5}  # the models write_colmap_model writes


# -- reading --------------------------------------------------------------------------------
def model_dir(root: Path, require_images: bool = False) -> Path | None:
    """The folder of the COLMAP model under root (sparse/0, sparse or root itself), or None."""
    for cand in (root / "sparse" / "0", root / "sparse", root):
        for ext in (".bin", ".txt"):
            if (cand / f"cameras{ext}").is_file() and (not require_images or (cand / f"images{ext}").is_file()):
                return cand
    return None


def read_colmap(root: Path, config: SceneConfig):
    """(views, points (P, 3) float64 or None, colours (P, 3) uint8 or None) of a COLMAP scene."""
    folder = model_dir(root, require_images=True)
    if folder is None:
        partial = model_dir(root)
        where = partial if partial is not None else root / "sparse" / "0"
        raise SceneError(f"{where}: no complete COLMAP model (needs cameras and images .bin or .txt)")
    recon = _reconstruction(folder)
    lenses = _lenses(recon, folder)
    views = []
    for image in recon.images.values():
        if not image.has_pose:
            continue
        cam = lenses[image.camera_id]
        w2c = np.eye(4)
        w2c[:3, :] = image.cam_from_world().matrix()
        base = pinhole_from_lens(cam, image.name, w2c)
        path, resize_to, w, h = image_at_factor(root, config.images_folder, image.name, cam.width, cam.height,
                                                config.data_factor, config.check_images)
        camera, lens = scale_view(base, lens_or_none(copy_lens(cam)), w, h)
        camera = dataclasses.replace(camera, image_path=path)
        views.append(View(camera, path, lens, resize_to))
    if not views:
        raise SceneError(f"{folder}: the COLMAP model has no registered images")
    points = colors = None
    if config.load_points and recon.num_points3D() > 0:
        pts = list(recon.points3D.values())
        points = np.array([p.xyz for p in pts], dtype=np.float64)
        colors = np.array([p.color for p in pts], dtype=np.uint8)
    return views, points, colors


def _reconstruction(folder: Path):
    """The pycolmap Reconstruction of a model folder; SceneError for unknown camera models or corrupt files."""
    import pycolmap

    _check_camera_models(folder)
    try:
        return pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises ValueError/RuntimeError for corrupt models
        raise SceneError(f"{folder}: cannot read the COLMAP model ({exc})") from exc


def _lenses(recon, folder: Path) -> dict:
    """{camera id: pycolmap camera}, each checked for valid, finite params."""
    lenses = {}
    for cid, cam in recon.cameras.items():
        if not cam.verify_params():
            raise SceneError(f"{folder}: camera {cid} ({cam.model.name}) has invalid params {list(cam.params)}")
        if not np.all(np.isfinite(cam.params)):
            raise SceneError(f"{folder}: camera {cid} has non-finite intrinsics {list(cam.params)}")
        lenses[cid] = cam
    return lenses


def _check_camera_models(folder: Path) -> None:
    """SceneError naming cameras.bin / cameras.txt when a camera model is unknown or truncated."""
    import pycolmap

    known = {m.value: m.name for m in pycolmap.CameraModelId.__members__.values() if m.name != "INVALID"}
    text = folder / "cameras.txt"
    if text.is_file() and not (folder / "cameras.bin").is_file():
        for line in text.read_text(errors="replace").splitlines():
            fields = line.split()
            if fields and not line.startswith("#"):
                if len(fields) < 4 or fields[1] not in known.values():
                    raise SceneError(f"{text}: camera {fields[0]} has unknown camera model '{' '.join(fields[1:2])}'")
        return
    path = folder / "cameras.bin"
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


# -- writing --------------------------------------------------------------------------------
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


def _colmap_camera(cam: Camera) -> tuple[str, list[float]]:
    """(COLMAP model name, params in COLMAP order) of a camera."""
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
    sparse_dir = Path(sparse_dir)
    cam_ids = _write_cameras_bin(sparse_dir / "cameras.bin", cameras)
    points = np.asarray(points, dtype=np.float64)
    tracks = _write_images_bin(sparse_dir / "images.bin", cameras, cam_ids, points, np.asarray(visibility, dtype=bool))
    write_points3d(sparse_dir / "points3D.bin", points, colors, tracks)


def _write_cameras_bin(path: Path, cameras: list[Camera]) -> list[int]:
    """cameras.bin with one COLMAP camera per distinct (model, size, params); the camera id of each camera."""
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
    write_bytes(path, bytes(out))
    return cam_ids


def _write_images_bin(path: Path, cameras, cam_ids, points, visibility) -> list[list[tuple[int, int]]]:
    """images.bin (image j has id j + 1, its observations the exact projections of the points it sees);
    the track of every point: a list of (image id, index of the observation in that image)."""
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
    write_bytes(path, bytes(out))
    return tracks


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
    write_bytes(path, bytes(out))


def write_colmap(root, cameras, images, points, colors, visibility) -> None:
    """A COLMAP scene: root/images/<name> (8-bit) and root/sparse/0/*.bin (see write_colmap_model)."""
    root = Path(root)
    for cam, img in zip(cameras, images):
        save_image_atomic(root / "images" / cam.name, img)
    write_colmap_model(root / "sparse" / "0", cameras, points, colors, visibility)
