"""The ray caster of the generated world: first hits with a numba kernel, camera rays, rendering.

Rays are o + t d with origins and directions (N, 3) float64 in world units; t is in units of |d|
(camera rays are scaled so that their camera-space z is 1, so t is the depth). Objects are the
world's primitives (edgs.scene.shapes: Sphere, Box); the kernel sees them packed as arrays.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from edgs.scene.cameras import Camera
from edgs.scene.distortion import undistort_normalized
from edgs.scene.shapes import EPS as _EPS
from edgs.scene.shapes import Sphere


# -- first hits ---------------------------------------------------------------------------------
def first_hit(objects, origins, directions):
    """t along `directions` (inf if missed), object index (N,) and hit points (N, 3)."""
    origins = np.ascontiguousarray(np.broadcast_to(np.asarray(origins, dtype=np.float64).reshape(-1, 3), np.shape(directions)))
    directions = np.ascontiguousarray(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
    kinds, params = pack_objects(objects)
    t, obj = _first_hit_kernel(origins, directions, kinds, params)
    points = origins + directions * np.where(np.isfinite(t), t, 0.0)[:, None]
    return t, obj, points


def pack_objects(objects):
    """Objects as (kinds (O,) int64: 0 sphere, 1 box, 2 room, params (O, 16) float64) for the numba kernel.

    Sphere: centre, radius; box: centre, half size, rotation (row-major 3x3).
    """
    kinds = np.zeros(len(objects), dtype=np.int64)
    params = np.zeros((len(objects), 16))
    for k, o in enumerate(objects):
        if isinstance(o, Sphere):
            params[k, :3], params[k, 3] = o.center, o.radius
        else:
            kinds[k] = 2 if o.inside else 1
            params[k, :3], params[k, 3:6], params[k, 6:15] = o.center, o.half_size, o.rotation.ravel()
    return kinds, params


def first_hit_reference(objects, origins, directions):
    """Slow reference of first_hit (numpy, per-object intersect), used by the tests: t (N,), object (N,)."""
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    norm = np.linalg.norm(directions, axis=1)
    unit = directions / np.where(norm > 0, norm, 1.0)[:, None]
    ts = np.stack([o.intersect(origins, unit) for o in objects], axis=1)
    obj = ts.argmin(1)
    t_unit = ts[np.arange(len(ts)), obj]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(norm > 0, t_unit / norm, np.inf)
    return t, obj


@numba.njit(cache=True)
def _first_hit_kernel(origins, directions, kinds, params):
    """Per ray, the nearest positive hit over all objects (see Sphere/Box.intersect)."""
    n = origins.shape[0]
    t_out = np.full(n, np.inf)
    obj_out = np.zeros(n, dtype=np.int64)
    o_loc = np.empty(3)
    d_loc = np.empty(3)
    for i in range(n):
        dn = math.sqrt(directions[i, 0] ** 2 + directions[i, 1] ** 2 + directions[i, 2] ** 2)
        if dn == 0.0:
            continue
        best = np.inf
        best_k = 0
        for k in range(kinds.shape[0]):
            p = params[k]
            if kinds[k] == 0:  # sphere
                b = 0.0
                c = -p[3] * p[3]
                for a in range(3):
                    oc = origins[i, a] - p[a]
                    b += oc * directions[i, a] / dn
                    c += oc * oc
                disc = b * b - c
                if disc < 0.0:
                    continue
                root = math.sqrt(disc)
                t = -b - root
                if t <= _EPS:
                    t = -b + root
                if t <= _EPS:
                    continue
            else:  # oriented box; local = R^T (x - c)
                for a in range(3):
                    o_loc[a] = 0.0
                    d_loc[a] = 0.0
                    for b_ in range(3):
                        o_loc[a] += (origins[i, b_] - p[b_]) * p[6 + 3 * b_ + a]
                        d_loc[a] += directions[i, b_] / dn * p[6 + 3 * b_ + a]
                t_enter = -np.inf
                t_exit = np.inf
                for a in range(3):
                    h = p[3 + a]
                    if d_loc[a] == 0.0:
                        if o_loc[a] < -h or o_loc[a] > h:
                            t_enter = np.inf
                        continue
                    t1 = (-h - o_loc[a]) / d_loc[a]
                    t2 = (h - o_loc[a]) / d_loc[a]
                    t_enter = max(t_enter, min(t1, t2))
                    t_exit = min(t_exit, max(t1, t2))
                if t_enter > t_exit:
                    continue
                t = t_enter if t_enter > _EPS else t_exit
                if t <= _EPS:
                    continue
            if t < best:
                best = t
                best_k = k
        t_out[i] = best / dn
        obj_out[i] = best_k
    return t_out, obj_out


# -- rendering ----------------------------------------------------------------------------------
def camera_rays(camera: Camera, offsets=((0.5, 0.5),)) -> tuple[np.ndarray, np.ndarray]:
    """World ray directions for every pixel and sub-pixel offset.

    Returns (S, H*W, 3) directions scaled so that their camera-space z is 1 (so
    t = depth), and the camera centre (3,). Distorted cameras ("opencv",
    "fisheye") are handled by undistorting the pixel coordinates exactly.
    """
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    dirs = []
    for du, dv in offsets:
        x = (u.ravel() + du - camera.cx) / camera.fx
        y = (v.ravel() + dv - camera.cy) / camera.fy
        if camera.distortion_model != "none":
            x, y = undistort_normalized(x, y, camera.distortion_model, camera.distortion)
        d_cam = np.stack([x, y, np.ones_like(x)], axis=1)
        dirs.append(d_cam @ camera.world_to_camera[:3, :3])  # R^T d_cam
    return np.stack(dirs), camera.center


def render_world(world, camera: Camera, supersample: int = 2, chunk: int = 1 << 17) -> tuple[np.ndarray, np.ndarray]:
    """Render rgb float32 (H, W, 3) in [0, 1] and depth float32 (H, W) (camera-space z) of `world`.

    Colour is the mean of supersample x supersample sub-pixel rays (world.raycast); depth is
    from the ray through the pixel centre (u + 0.5, v + 0.5). Rays go in chunks of `chunk`.
    """
    s = max(int(supersample), 1)
    offsets = [((i + 0.5) / s, (j + 0.5) / s) for j in range(s) for i in range(s)]
    centre_dirs, origin = camera_rays(camera)
    depth = _cast_depth(world.objects, origin, centre_dirs[0], chunk)
    rgb = np.zeros((camera.height * camera.width, 3))
    if s == 1:
        rgb = _cast_rgb(world, origin, centre_dirs[0], chunk)
    else:
        sub_dirs, _ = camera_rays(camera, offsets)
        for d in sub_dirs:
            rgb += _cast_rgb(world, origin, d, chunk)
        rgb /= len(sub_dirs)
    shape = (camera.height, camera.width)
    return rgb.reshape(*shape, 3).astype(np.float32), depth.reshape(shape).astype(np.float32)


def _cast_rgb(world, origin, dirs, chunk):
    out = np.empty((len(dirs), 3))
    for i in range(0, len(dirs), chunk):
        d = dirs[i : i + chunk]
        out[i : i + chunk] = world.raycast(np.broadcast_to(origin, d.shape), d)[1]
    return out


def _cast_depth(objects, origin, dirs, chunk):
    out = np.empty(len(dirs))
    for i in range(0, len(dirs), chunk):
        d = dirs[i : i + chunk]
        out[i : i + chunk] = first_hit(objects, np.broadcast_to(origin, d.shape), d)[0]
    return out
