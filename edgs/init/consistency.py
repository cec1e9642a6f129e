"""Multi-view colour consistency of the triangulated matches (not in the paper).

Two-view matching with known poses still accepts wrong depths where the texture repeats along the
epipolar line (rows of windows, bricks) or is weak (white backdrops): such a match satisfies the
epipolar and reprojection tests in its neighbour, and its point floats in front of or behind the real
surface. The other training views expose it: seen from there, the point lands on something of another
colour. For each passing match of a reference, its point is projected into the reference's `count`
nearest training views other than the reference and its matched neighbours (`check_views`), and each
view where it lands inside the image, with a ray to the point within a maximum angle of the reference's
(a view from much farther round sees other sides and occluders), votes whether the colour it sees there agrees with the reference
colour (mean |RGB| difference below a tolerance, both images box-blurred over `BLUR` px so that sub-pixel
misregistration on fine texture does not count as disagreement). A match is kept when fewer than
`MIN_VOTES` views saw it (no evidence) or when at least `min_fraction` of the voting views agree.
A rejected pixel counts as unmatched, so hole filling may still place a Gaussian there at the depth
the other views agree on (edgs/init/holes.py). Occlusion is not modelled: a correct point hidden from
most check views is rejected too, which is why the test asks for a fraction, not for every view.
"""
from __future__ import annotations

import cv2
import numpy as np

from edgs.init.neighbours import camera_distances
from edgs.init.pixels import sample_image
from edgs.init.triangulation import project
from edgs.scene.cameras import Camera

BLUR = 3         # box blur (px) of both images before colours are compared
MIN_VOTES = 2    # a match seen by fewer check views is kept


def check_views(cameras: list[Camera], train_ids: list[int], ref: int, exclude: list[int], count: int,
                distance: str) -> list[int]:
    """The `count` training views nearest to view `ref` (scene view ids, closest first; camera distance
    `distance` of edgs/init/neighbours.py), without `ref` and the views in `exclude`."""
    train = list(train_ids)
    d = camera_distances([cameras[i] for i in train], distance)[train.index(ref)]
    skip = set(exclude) | {ref}
    order = [train[i] for i in np.argsort(d, kind="stable") if train[i] not in skip]
    return order[:count]


def blurred(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 box blur of an image's RGB over BLUR x BLUR pixels (edges reflected)."""
    return cv2.blur(np.ascontiguousarray(image[..., :3], np.float32), (BLUR, BLUR))


def colour_votes(points: np.ndarray, colours: np.ndarray, cameras: list[Camera], images: list[np.ndarray],
                 tolerance: float, origin: np.ndarray | None = None,
                 max_angle_deg: float = 180.0) -> tuple[np.ndarray, np.ndarray]:
    """(agree (N,), seen (N,)) counts over the views: points (N, 3) world, colours (N, 3) in [0, 1];
    images: the views' blurred (H, W, 3) images. A view sees a point that is in front of it, projects
    inside its image and (when `origin`, the reference's centre (3,), is given) whose ray to the point
    makes at most `max_angle_deg` with the reference's; it agrees when the mean |RGB| difference there
    is below `tolerance`."""
    agree = np.zeros(len(points), np.int32)
    seen = np.zeros(len(points), np.int32)
    if origin is not None:
        ref_rays = points - origin
        ref_rays /= np.linalg.norm(ref_rays, axis=1, keepdims=True)
        min_cos = np.cos(np.radians(max_angle_deg))
    for cam, image in zip(cameras, images):
        uv, z = project(cam.projection, points)
        with np.errstate(invalid="ignore"):
            inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] < cam.height)
            if origin is not None:
                rays = points - cam.center
                cos = np.einsum("ij,ij->i", rays, ref_rays) / np.linalg.norm(rays, axis=1)
                inside &= cos >= min_cos
        idx = np.flatnonzero(inside)
        if len(idx) == 0:
            continue
        diff = np.abs(sample_image(image, uv[idx]) - colours[idx]).mean(1)
        seen[idx] += 1
        agree[idx] += diff < tolerance
    return agree, seen


def consistent_matches(points: np.ndarray, passes: np.ndarray, ref_image: np.ndarray, cameras: list[Camera],
                       images: list[np.ndarray], tolerance: float, min_fraction: float, origin: np.ndarray,
                       max_angle_deg: float) -> np.ndarray:
    """(J, H*W) bool: the passing matches whose points the check views agree with (module docstring).

    points (J, H*W, 3) triangulated with each neighbour; passes (J, H*W) bool; ref_image (H, W, 3) the
    reference image; cameras/images: the check views and their images (not blurred yet); origin (3,):
    the reference's centre; max_angle_deg: see colour_votes."""
    if not passes.any() or not cameras:
        return passes.copy()
    out = np.zeros_like(passes)
    ref_colours = blurred(ref_image).reshape(-1, 3)
    views = [blurred(image) for image in images]
    for j in range(passes.shape[0]):
        pix = np.flatnonzero(passes[j])
        if len(pix) == 0:
            continue
        agree, seen = colour_votes(points[j, pix], ref_colours[pix], cameras, views, tolerance, origin, max_angle_deg)
        ok = (seen < MIN_VOTES) | (agree >= min_fraction * seen)
        out[j, pix[ok]] = True
    return out
