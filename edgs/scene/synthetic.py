"""A procedural scene with analytic ground truth, for tests and benchmarks.

The world is a few textured spheres and (rotated) boxes floating inside a textured
room, so every camera ray hits a surface and has a depth. Colours are a solid
(3D) texture of the surface point with baked-in Lambertian shading: they do not
depend on the viewing direction. The texture is a multi-scale sum of random-phase
sinusoids along random directions, phase-warped by a low-frequency field, so it is
colourful and non-repeating (dense matchers can lock onto it).

Everything is deterministic from a seed and ray-cast analytically (edgs.scene.raycast; the
primitives and the texture are in edgs.scene.shapes):

    world = make_world(seed=0)
    cameras = make_cameras(n_views=40, width=256, height=192, seed=0)
    rgb, depth = world.render(cameras[0])          # (H, W, 3) float32, (H, W) camera z
    scene, world = generate_scene(n_views=40)      # in-memory edgs Scene
    write_scene("out/", formats=("colmap", "blender", "transforms", "llff"))

World units are arbitrary ("metres"); world z is up; the objects sit around the origin
inside |x|, |y| < 1.4, |z| < 1; cameras look at them from about 3 units away.
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from edgs.errors import SceneError
from edgs.io.files import write_json
from edgs.scene.cameras import Camera, Normalization, look_at
from edgs.scene.formats import FORMATS
from edgs.scene.formats.colmap import write_colmap
from edgs.scene.formats.llff import write_llff
from edgs.scene.formats.transforms import write_blender, write_transforms
from edgs.scene.raycast import first_hit, render_world
from edgs.scene.scene import Scene
from edgs.scene.shapes import Box, SolidTexture, Sphere, random_rotation
from edgs.scene.writers import camera_from_dict, camera_to_dict, save_npy_atomic


# -- world ------------------------------------------------------------------------------
@dataclass
class SyntheticWorld:
    """Textured objects inside a textured room; analytic ray casting and distances.

    Attributes:
        objects: primitives; the last one is the room (a Box with inside=True).
        textures: one SolidTexture per object.
        light: (3,) unit direction towards the light (baked Lambertian shading).
        seed, params: what `make_world` was called with (to rebuild it).
    """

    objects: list
    textures: list
    light: np.ndarray
    ambient: float = 0.45
    seed: int = 0
    params: dict = field(default_factory=dict)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) corners of everything (the room)."""
        lo, hi = zip(*(o.bounds() for o in self.objects))
        return np.min(lo, axis=0), np.max(hi, axis=0)

    @property
    def object_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(min, max) corners of the objects inside the room."""
        lo, hi = zip(*(o.bounds() for o in self.objects[:-1]))
        return np.min(lo, axis=0), np.max(hi, axis=0)

    @property
    def room(self) -> Box:
        return self.objects[-1]

    # -- queries ----------------------------------------------------------------------
    def raycast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cast rays o + t d (d need not be unit; t is in units of |d|).

        Returns t (N,) (inf where missed), rgb (N, 3) float64 in [0, 1] (0 where missed),
        hit (N,) bool.
        """
        t, obj, points = first_hit(self.objects, origins, directions)
        hit = np.isfinite(t)
        rgb = np.zeros((len(t), 3))
        if hit.any():
            rgb[hit] = self.surface_color(points[hit], obj[hit])
        return t, rgb, hit

    def surface_color(self, points: np.ndarray, object_ids: np.ndarray) -> np.ndarray:
        """Shaded colour (M, 3) of points lying on object `object_ids` (M,)."""
        out = np.zeros((len(points), 3))
        for k, (o, tex) in enumerate(zip(self.objects, self.textures)):
            sel = object_ids == k
            if not sel.any():
                continue
            p = points[sel]
            shade = self.ambient + (1 - self.ambient) * np.clip(o.normal(p) @ self.light, 0.0, 1.0)
            out[sel] = tex(p) * shade[:, None]
        return out

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (N,) from points (N, 3) to the nearest true surface."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.min(np.stack([o.distance(points) for o in self.objects], axis=1), axis=1)

    def sample_surface(self, n: int, seed: int = 0, objects_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """n points uniformly (by area) on the surfaces, with their colours.

        Returns points (n, 3) float64 and rgb (n, 3) float64 in [0, 1]. With
        objects_only the room walls are left out.
        """
        rng = np.random.default_rng(seed)
        objs = self.objects[:-1] if objects_only else self.objects
        areas = np.array([o.area() for o in objs])
        which = rng.choice(len(objs), size=n, p=areas / areas.sum())
        points = np.zeros((n, 3))
        for k, o in enumerate(objs):
            sel = which == k
            if sel.any():
                points[sel] = o.sample(int(sel.sum()), rng)
        return points, self.surface_color(points, which)

    def visible(self, camera: Camera, points: np.ndarray, tolerance: float = 1e-4) -> np.ndarray:
        """(N,) bool: the surface points are inside the image of `camera` and not occluded."""
        uv, z = camera.project(points)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        inside &= np.all(np.isfinite(uv), axis=1)
        out = np.zeros(len(points), dtype=bool)
        if inside.any():
            c = camera.center
            d = points[inside] - c
            t, _, _ = first_hit(self.objects, np.broadcast_to(c, d.shape), d)
            out[inside] = t > 1.0 - tolerance
        return out

    # -- rendering --------------------------------------------------------------------
    def render(self, camera: Camera, supersample: int = 2, chunk: int = 1 << 17) -> tuple[np.ndarray, np.ndarray]:
        """Render rgb float32 (H, W, 3) in [0, 1] and depth float32 (H, W) (camera-space z).

        Colour is the mean of supersample x supersample sub-pixel rays; depth is from the
        ray through the pixel centre (u + 0.5, v + 0.5). See edgs.scene.raycast.render_world.
        """
        return render_world(self, camera, supersample, chunk)


def make_world(seed: int = 0, n_spheres: int = 3, n_boxes: int = 2, room_half_size=(5.0, 5.0, 3.5)) -> SyntheticWorld:
    """A deterministic world: n_spheres + n_boxes non-overlapping objects in a room.

    The objects lie in |x|, |y| < 1.4, |z| < 1; the room is centred at (0, 0, 1) with
    the given half size (floor at z = 1 - half_size_z).
    """
    rng = np.random.default_rng(seed)
    objects, radii = [], []
    kinds = ["sphere"] * n_spheres + ["box"] * n_boxes
    for kind in kinds:
        for _ in range(1000):
            size = rng.uniform(0.3, 0.6)
            center = rng.uniform([-1.4 + size] * 2 + [-1.0 + size], [1.4 - size] * 2 + [1.0 - size])
            bound = size if kind == "sphere" else size * math.sqrt(3)
            if all(np.linalg.norm(center - o_c) > bound + o_r + 0.1 for o_c, o_r in radii):
                break
        else:  # pragma: no cover - the region is large enough for a handful of objects
            raise RuntimeError("could not place the synthetic objects")
        radii.append((center, bound))
        if kind == "sphere":
            objects.append(Sphere(center=center, radius=size))
        else:
            half = size * rng.uniform(0.6, 1.0, 3)
            objects.append(Box(center=center, half_size=half, rotation=random_rotation(rng)))
    room_half = np.asarray(room_half_size, dtype=np.float64)
    objects.append(Box(center=np.array([0.0, 0.0, 1.0]), half_size=room_half, inside=True))
    textures = [SolidTexture.random(rng) for _ in objects[:-1]]
    textures.append(SolidTexture.random(rng, f_min=0.25, f_max=3.0))  # walls are seen from further away
    light = np.array([0.4, 0.3, 0.85])
    params = {"n_spheres": n_spheres, "n_boxes": n_boxes, "room_half_size": [float(x) for x in room_half]}
    return SyntheticWorld(objects=objects, textures=textures, light=light / np.linalg.norm(light), seed=seed, params=params)


def make_cameras(
    n_views: int = 40,
    width: int = 256,
    height: int = 192,
    seed: int = 0,
    radius: float = 3.2,
    fov_x_degrees: float = 60.0,
    elevation_degrees=(5.0, 50.0),
    principal_offset_px: tuple[int, int] | None = None,
) -> list[Camera]:
    """Cameras on a ring around the objects, looking roughly at the origin.

    Azimuths are evenly spaced (with jitter), elevations vary in the given range, the
    radius by +-10 %. All cameras share intrinsics: fx = fy from the horizontal field of
    view and a principal point offset from the image centre by a whole number of pixels
    (random 2..4 px per axis unless given), so that an LLFF export can centre it by
    cropping exactly. Names are "view_000.png", ...
    """
    rng = np.random.default_rng(seed + 7919)
    fx = width / 2 / math.tan(math.radians(fov_x_degrees) / 2)
    if principal_offset_px is None:
        principal_offset_px = tuple(int(rng.integers(2, 5)) * int(rng.choice([-1, 1])) for _ in range(2))
    cx = width / 2 + principal_offset_px[0]
    cy = height / 2 + principal_offset_px[1]
    lo, hi = np.radians(elevation_degrees)
    cams = []
    for i in range(n_views):
        azimuth = 2 * np.pi * i / n_views + rng.uniform(-0.3, 0.3) * 2 * np.pi / n_views
        # golden-ratio sequence for well-spread elevations
        elevation = lo + (hi - lo) * ((i * 0.618034 + rng.uniform(0, 0.2)) % 1.0)
        r = radius * rng.uniform(0.9, 1.1)
        center = r * np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        target = rng.uniform(-0.2, 0.2, 3)
        cams.append(Camera(f"view_{i:03d}.png", width, height, fx, fx, cx, cy, look_at(center, target)))
    return cams


def every_nth_split(n: int, test_every: int = 8) -> tuple[list[int], list[int]]:
    """3DGS protocol: indices 0, test_every, 2*test_every... are test; the rest train."""
    if test_every <= 0:
        return list(range(n)), []
    test = [i for i in range(n) if i % test_every == 0]
    return [i for i in range(n) if i % test_every != 0], test


def sparse_points(world: SyntheticWorld, cameras: list[Camera], n_points: int = 4000, seed: int = 0):
    """SfM-like sparse points: surface points seen by at least two of `cameras`.

    Returns points (P, 3) float64, colours (P, 3) uint8 and visibility (P, C) bool.
    """
    pts, rgb = world.sample_surface(n_points * 3, seed=seed + 1)
    vis = np.stack([world.visible(c, pts) for c in cameras], axis=1)
    keep = np.flatnonzero(vis.sum(1) >= 2)[:n_points]
    colors = np.clip(np.round(rgb[keep] * 255), 0, 255).astype(np.uint8)
    return pts[keep], colors, vis[keep]


def generate_scene(
    n_views: int = 40, width: int = 256, height: int = 192, seed: int = 0, test_every: int = 8, n_points: int = 4000
) -> tuple[Scene, SyntheticWorld]:
    """An in-memory Scene (format "generated") of make_world(seed) seen by make_cameras(...).

    Every `test_every`-th view (0, 8, ...) is held out as test. Sparse points are visible
    surface samples with their colours; images are rendered lazily on first access.
    """
    world = make_world(seed)
    cameras = make_cameras(n_views, width, height, seed)
    train_ids, test_ids = every_nth_split(n_views, test_every)
    points, colors, _ = sparse_points(world, [cameras[i] for i in train_ids], n_points, seed)
    scene = Scene(
        cameras=cameras,
        train_ids=train_ids,
        test_ids=test_ids,
        points=points,
        point_colors=colors,
        format="generated",
        root=Path("<generated>"),
        background=np.ones(3),
        normalization=Normalization.from_cameras([cameras[i] for i in train_ids]),
        image_loader=lambda cam: world.render(cam)[0],
    )
    return scene, world


# -- writing ----------------------------------------------------------------------------
def write_scene(
    out_dir,
    n_views: int = 40,
    width: int = 256,
    height: int = 192,
    seed: int = 0,
    formats=("colmap", "blender"),
    test_every: int = 8,
    n_points: int = 4000,
    distortion: tuple | None = None,
    supersample: int = 2,
    distortion_model: str = "opencv",
) -> Path:
    """Render the generated scene and write it to disk in the given layouts.

    Layouts (under out_dir): colmap/ (images/ + sparse/0/*.bin), blender/ (NeRF-synthetic
    transforms_{train,test}.json + train/ test/ RGBA PNGs, with extra exact-intrinsics
    keys fl_x fl_y cx cy w h), transforms/ (nerfstudio transforms.json), llff/
    (poses_bounds.npy + images/, cropped so the principal point is centred: see
    edgs.scene.formats.llff). Always: depth/<stem>.npy (float32 camera z of the
    pinhole views), cameras.json (the true cameras) and world.json (load_world).

    distortion=(k1, k2, p1, p2) renders the COLMAP and transforms images through an
    OPENCV-distorted camera with those coefficients (depth stays pinhole);
    distortion_model="fisheye" reads them as OPENCV_FISHEYE (k1, k2, k3, k4).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    world = make_world(seed)
    cameras = make_cameras(n_views, width, height, seed)
    train_ids, test_ids = every_nth_split(n_views, test_every)
    unknown = set(formats) - set(FORMATS)
    if unknown:
        raise SceneError(f"unknown scene format(s) {sorted(unknown)}; choose from {list(FORMATS)}")
    renders = [world.render(c, supersample=supersample) for c in cameras]
    images = [r[0] for r in renders]
    for cam, (_, depth) in zip(cameras, renders):
        save_npy_atomic(out / "depth" / (Path(cam.name).stem + ".npy"), depth)
    distorted_cams, distorted_images = cameras, images
    if distortion is not None:
        distorted_cams = [
            dataclasses.replace(c, distortion_model=distortion_model, distortion=np.asarray(distortion, float)) for c in cameras
        ]
        distorted_images = [world.render(c, supersample=supersample)[0] for c in distorted_cams]
    points, colors, vis = sparse_points(world, cameras, n_points, seed)
    for fmt in formats:
        if fmt == "colmap":
            write_colmap(out / "colmap", distorted_cams, distorted_images, points, colors, vis)
        elif fmt == "blender":
            write_blender(out / "blender", cameras, images, train_ids, test_ids)
        elif fmt == "transforms":
            write_transforms(out / "transforms", distorted_cams, distorted_images, points, colors)
        elif fmt == "llff":
            write_llff(out / "llff", cameras, images, renders, points, colors)
    write_json(out / "cameras.json", {"cameras": [camera_to_dict(c) for c in cameras]})
    meta = {
        "generator": "edgs.scene.synthetic",
        "seed": seed,
        "world_params": world.params,
        "n_views": n_views,
        "width": width,
        "height": height,
        "test_every": test_every,
        "n_points": int(len(points)),
        "formats": list(formats),
        "distortion": None if distortion is None else [float(x) for x in distortion],
        "distortion_model": None if distortion is None else distortion_model,
        "supersample": supersample,
        "bounds": [world.bounds[0].tolist(), world.bounds[1].tolist()],
        "object_bounds": [world.object_bounds[0].tolist(), world.object_bounds[1].tolist()],
    }
    write_json(out / "world.json", meta)
    return out


def load_world(out_dir) -> SyntheticWorld:
    """Rebuild the SyntheticWorld of a scene written by write_scene (from world.json)."""
    path = Path(out_dir) / "world.json"
    if not path.is_file():
        raise SceneError(f"{path}: not found (not a generated scene folder?)")
    try:
        meta = json.loads(path.read_text())
        return make_world(int(meta["seed"]), **meta.get("world_params", {}))
    except (ValueError, KeyError, TypeError) as exc:
        raise SceneError(f"{path}: unreadable world description ({exc})") from exc


def load_true_cameras(out_dir) -> list[Camera]:
    """The true (pinhole) cameras of a scene written by write_scene (from cameras.json)."""
    path = Path(out_dir) / "cameras.json"
    if not path.is_file():
        raise SceneError(f"{path}: not found (not a generated scene folder?)")
    return [camera_from_dict(d) for d in json.loads(path.read_text())["cameras"]]
