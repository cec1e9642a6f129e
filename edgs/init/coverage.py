"""Hole filling beyond the references: training views that no initial point covers (not in the paper).

The references (k-means over the cameras, or any budget below the training views) can leave whole regions
of other training views unseen: the ends of an orbit, the table a robot-arm capture starts on. After the
references' points and hole samples, each other training view's coverage is where all points so far
project, closed over `COVER_RADIUS` px around matched points and over half the samples' spacing around hole
samples. The view with the most uncovered pixels (that
need a Gaussian: foreground, farther than fill_colour_tolerance from the background) gets hole samples
there at the references' hole density (holes.hole_candidates: the depth of its nearest covered pixel and
a sweep), gated by its nearest other training views against the z-buffers of the references' points
(holes.gate_holes; the z-buffers built once); repeated for up to `fill_views` views while one has at least
`MIN_UNCOVERED` of its pixels uncovered. Each filled view adds one ReferencePoints part (DC colour, the hole
splats' scales).
"""
from __future__ import annotations

import cv2
import numpy as np

from edgs.init.config import InitConfig
from edgs.init.holes import MatchedDepth, gate_holes, hole_candidates, wanted_pixels
from edgs.init.reference import foreground_mask, reference_rng
from edgs.init.splats import SH_COEFFICIENTS, ReferencePoints, hole_scales
from edgs.init.triangulation import project
from edgs.scene.scene import Scene

COVER_RADIUS = 2  # px: a point covers the (2r + 1)^2 box around its pixel (the samples' spacing, ~3 px)
MIN_UNCOVERED = 0.02  # share of a view's pixels below which it is not filled


def covered_pixels(camera, points: np.ndarray, radius: int = COVER_RADIUS) -> np.ndarray:
    """(H*W,) bool: pixels of `camera` within `radius` px (box) of the projection of some point (N, 3)
    in front of it."""
    uv, z = project(camera.projection, points)
    with np.errstate(invalid="ignore"):
        x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
        ok = (z > 0) & (x >= 0) & (y >= 0) & (x < camera.width) & (y < camera.height)
    hit = np.zeros((camera.height, camera.width), np.uint8)
    hit[y[ok].astype(np.int64), x[ok].astype(np.int64)] = 1
    if radius > 0:
        hit = cv2.dilate(hit, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    return hit.reshape(-1) > 0


def split_points(parts: list[ReferencePoints]) -> tuple[np.ndarray, np.ndarray]:
    """(matched (N, 3), hole samples (F, 3)) of `parts`: each part's first stats["sampled"] points are its
    matched ones, the rest its hole samples."""
    matched = [p.points[:p.stats.get("sampled", 0)] for p in parts]
    holes = [p.points[p.stats.get("sampled", 0):] for p in parts]
    return np.concatenate(matched), np.concatenate(holes)


def coverage(camera, matched: np.ndarray, holes: np.ndarray, fill_radius: int) -> np.ndarray:
    """(H*W,) bool pixels of `camera` covered: within COVER_RADIUS of a `matched` point, within `fill_radius`
    of a hole sample in `holes` (sparser, with wider splats)."""
    return covered_pixels(camera, matched) | covered_pixels(camera, holes, fill_radius)


def fill_radius(density: float) -> int:
    """Box radius (px) that hole samples at `density` per pixel cover: half their spacing, rounded up."""
    return max(COVER_RADIUS, int(np.ceil(0.5 / np.sqrt(max(density, 1e-6)))))


def hole_density(parts: list[ReferencePoints], config: InitConfig) -> float:
    """Hole samples per uncovered pixel: fill_holes x the references' samples per matched pixel."""
    sampled = sum(p.stats.get("sampled", 0) for p in parts)
    passing = sum(p.stats.get("passing", 0) for p in parts)
    return config.fill_holes * sampled / max(passing, 1)


def fill_uncovered_views(scene: Scene, parts: list[ReferencePoints], gate_views, background,
                         config: InitConfig) -> list[ReferencePoints]:
    """The parts of up to config.fill_views training views that are not references (see the module
    docstring); `parts` are the references' (matched points and hole samples), gate_views(view) -> the
    training views that vote on a view's samples. Each view draws from reference_rng(config.seed, view)."""
    references = {p.reference for p in parts}
    left = [v for v in scene.train_ids if v not in references]
    points = np.concatenate([p.points for p in parts])
    density = hole_density(parts, config)
    zbuffers = MatchedDepth(scene.cameras, points)  # of the references' points, built on demand
    radius = fill_radius(density)
    matched, holes = split_points(parts)
    uncovered = {v: wanted_pixels(scene.image(v), foreground_mask(scene, v, config), background,
                                  config.fill_colour_tolerance) & ~coverage(scene.cameras[v], matched, holes, radius)
                 for v in left}
    added = []
    for _ in range(config.fill_views):
        if not left:
            break
        view = max(left, key=lambda v: (int(uncovered[v].sum()), -v))
        cam, count = scene.cameras[view], int(uncovered[view].sum())
        if count < MIN_UNCOVERED * cam.width * cam.height:
            break
        left.remove(view)
        part = fill_view(scene, view, points, uncovered.pop(view), density * count, gate_views(view), zbuffers, config)
        if len(part.points):
            added.append(part)
            points = np.concatenate([points, part.points])
            for v in left:  # a view's part is hole samples only
                uncovered[v] &= ~covered_pixels(scene.cameras[v], part.points, radius)
    return added


def fill_view(scene: Scene, view: int, points: np.ndarray, holes: np.ndarray, count: float, gate: list[int],
              zbuffers, config: InitConfig) -> ReferencePoints:
    """`count` hole samples on one view's uncovered pixels `holes` (H*W,) bool, with the depths of `points`
    (N, 3) around them, gated by the views `gate` against `zbuffers` (view -> (H, W) z-buffer): its
    ReferencePoints part (stats: sampled 0, view_filled, view_fill_rejected, filled_flat)."""
    cam, image = scene.cameras[view], scene.image(view)
    depth = MatchedDepth({view: cam}, points, radius=COVER_RADIUS)(view).reshape(-1).astype(np.float64)
    covered = np.isfinite(depth)
    candidates = hole_candidates(cam, image, covered, np.where(covered, depth, 0.0), holes,
                                 int(round(count)), reference_rng(config.seed, view), config.fill_flat_tolerance)
    kept, kept_points = gate_holes(candidates, gate, scene.cameras, scene.image, zbuffers, config.fill_colour_tolerance)
    scales = hole_scales(project(cam.projection, kept_points)[1], candidates, kept, config)
    part = ReferencePoints(view, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3), np.float32),
                           np.zeros((0, SH_COEFFICIENTS, 3), np.float32), np.zeros(0, np.float32),
                           np.zeros((0, 0), bool))  # empty: the hole samples are appended
    part.append(candidates.pixels[kept], kept_points, candidates.colours[kept], scales)
    part.stats = {"sampled": 0, "view_filled": int(kept.sum()), "view_fill_rejected": int((~kept).sum()),
                  "filled_flat": int(np.isinf(scales).sum())}
    return part
