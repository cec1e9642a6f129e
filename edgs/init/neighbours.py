"""Reference views (farthest-point sampling or k-means over camera descriptors) and their nearest neighbour views.

Two camera distances:
* "frobenius" (the paper): Euclidean distance between flattened 4x4 world-to-camera
  matrices. It mixes rotation (unitless) with translation in scene units, so its
  behaviour depends on the scene's scale.
* "scale_aware": angle between viewing directions (radians) + distance between camera
  centres / scene radius (max distance of a camera centre from their mean).
"""
from __future__ import annotations

import numpy as np

from edgs.scene.cameras import Camera


def _viewing_direction(camera: Camera) -> np.ndarray:
    return camera.world_to_camera[2, :3]  # camera z axis in world coordinates


def scene_radius(cameras: list[Camera]) -> float:
    centres = np.stack([c.center for c in cameras])
    radius = float(np.linalg.norm(centres - centres.mean(0), axis=1).max())
    return radius if radius > 0 else 1.0


def camera_descriptors(cameras: list[Camera], distance: str = "scale_aware") -> np.ndarray:
    """(N, D) vectors whose Euclidean distances approximate the chosen camera distance."""
    if distance == "frobenius":
        return np.stack([c.world_to_camera.reshape(-1) for c in cameras])
    if distance == "scale_aware":
        radius = scene_radius(cameras)
        centres = np.stack([c.center for c in cameras]) / radius
        dirs = np.stack([_viewing_direction(c) for c in cameras])
        return np.concatenate([centres, dirs], axis=1)
    raise ValueError(f"unknown camera distance {distance!r}")


def camera_distances(cameras: list[Camera], distance: str = "scale_aware") -> np.ndarray:
    """(N, N) pairwise camera distances."""
    if distance == "frobenius":
        d = camera_descriptors(cameras, "frobenius")
        return np.linalg.norm(d[:, None] - d[None], axis=-1)
    if distance == "scale_aware":
        radius = scene_radius(cameras)
        centres = np.stack([c.center for c in cameras])
        dirs = np.stack([_viewing_direction(c) for c in cameras])
        angle = np.arccos(np.clip(dirs @ dirs.T, -1.0, 1.0))
        return angle + np.linalg.norm(centres[:, None] - centres[None], axis=-1) / radius
    raise ValueError(f"unknown camera distance {distance!r}")


def _kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 50) -> np.ndarray:
    """Plain Lloyd k-means with k-means++ seeding; (k, D) centroids."""
    centroids = [x[rng.integers(len(x))]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None] - np.array(centroids)[None]) ** 2).sum(-1), axis=1)
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(len(x), 1.0 / len(x))
        centroids.append(x[rng.choice(len(x), p=p)])
    c = np.array(centroids)
    for _ in range(iterations):
        labels = np.argmin(((x[:, None] - c[None]) ** 2).sum(-1), axis=1)
        new = np.array([x[labels == i].mean(0) if np.any(labels == i) else c[i] for i in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return c


def select_reference_views(
    cameras: list[Camera], budget: int, distance: str = "scale_aware", seed: int = 0, method: str = "kmeans"
) -> list[int]:
    """Indices (into `cameras`) of up to `budget` reference views, sorted.

    All views when there are no more than `budget`; otherwise, in the space of the camera
    descriptors, method "kmeans": the camera nearest each k-means centroid (duplicates replaced
    by the next nearest unused camera), which leaves the ends of a capture to their neighbours,
    or "farthest": farthest-point sampling from the camera farthest from the descriptors' mean
    (the ends of a capture are taken first, then the largest gaps are filled).
    """
    n = len(cameras)
    if n <= budget:
        return list(range(n))
    x = np.round(camera_descriptors(cameras, distance), 9)  # ties robust to float noise
    if method == "farthest":
        return farthest_points(x, budget)
    centroids = _kmeans(x, budget, np.random.default_rng(seed))
    chosen: list[int] = []
    used = np.zeros(n, bool)
    for c in centroids:
        order = np.argsort(((x - c) ** 2).sum(1))
        pick = next(int(i) for i in order if not used[i])
        used[pick] = True
        chosen.append(pick)
    return sorted(chosen)


def farthest_points(x: np.ndarray, count: int) -> list[int]:
    """Sorted indices of `count` rows of x (N, D) by farthest-point sampling, starting from the row
    farthest from the mean (lowest index on ties)."""
    first = int(np.argmax(((x - x.mean(0)) ** 2).sum(1)))
    chosen, gap = [first], ((x - x[first]) ** 2).sum(1)
    while len(chosen) < count:
        pick = int(np.argmax(gap))
        chosen.append(pick)
        gap = np.minimum(gap, ((x - x[pick]) ** 2).sum(1))
    return sorted(chosen)


def nearest_neighbours(
    cameras: list[Camera], references: list[int], count: int, distance: str = "scale_aware"
) -> dict[int, list[int]]:
    """For each reference index, the `count` nearest other cameras (closest first)."""
    d = camera_distances(cameras, distance)
    out = {}
    for r in references:
        order = [int(i) for i in np.argsort(d[r], kind="stable") if i != r]
        out[int(r)] = order[:count]
    return out
