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

The free-space test (`free_space_floaters`, on by default, unlike the colour test above) runs once every
reference is matched and asks more of a view before it condemns a point: at the point's pixel another
reference matched a point S farther away (so the point would hide S), and the view shows S's colour there,
not the point's. An occluded true point lands behind the other references' surface (or its view shows the
occluder, not S), a true point under a shading change lands on that same surface: neither counts against
it; a floater in front of a facade (a wrong match on the white table or backdrop) does, in most views.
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


FREE_SPACE_CELL = 3        # px: the other references' nearest point is looked up per 3 x 3 pixel cell
FREE_SPACE_MARGIN = 0.05   # a point hides a surface when it is nearer by more than this share of its depth
FREE_SPACE_MIN_VIEWS = 2   # views that must condemn a point


def nearest_other(cells: np.ndarray, depth: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """(N,) for each projected point: the index of the nearest (smallest depth) point of *another* owner
    in its cell, -1 if none. cells (N,) int cell index, depth (N,), owner (N,) int reference index."""
    order = np.lexsort((depth, cells))
    c, r = cells[order], owner[order]
    starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]])
    group = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(c)]))
    first_owner = r[starts][group]
    first_other = np.minimum.reduceat(np.where(r != first_owner, np.arange(len(c)), len(c)), starts)
    sorted_other = np.where(first_other < len(c), order[np.minimum(first_other, len(c) - 1)], -1)
    out = np.empty(len(c), np.int64)
    out[order] = np.where(r == first_owner, sorted_other[group], order[starts][group])
    return out


def free_space_floaters(points: np.ndarray, colours: np.ndarray, owner: np.ndarray, cameras: list[Camera],
                        images: list[np.ndarray], tolerance: float, min_fraction: float) -> np.ndarray:
    """(N,) bool: matched points (N, 3) with reference colours (N, 3) and owner (N,) reference index that
    at least FREE_SPACE_MIN_VIEWS views and `min_fraction` of the views with another reference's point in
    their cell condemn: the point lies nearer than that point S by FREE_SPACE_MARGIN of its depth, and the
    view's colour there (3x3 box-blurred `images`) is S's (within `tolerance`, mean |RGB|), not its own."""
    seen = np.zeros(len(points), np.int32)
    condemned = np.zeros(len(points), np.int32)
    for cam, image in zip(cameras, images):
        uv, z = project(cam.projection, points)
        with np.errstate(invalid="ignore"):
            idx = np.flatnonzero((z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < cam.width)
                                 & (uv[:, 1] < cam.height))
        if len(idx) == 0:
            continue
        columns = -(-cam.width // FREE_SPACE_CELL)
        cells = (np.floor(uv[idx, 1]).astype(np.int64) // FREE_SPACE_CELL) * columns \
            + np.floor(uv[idx, 0]).astype(np.int64) // FREE_SPACE_CELL
        other = nearest_other(cells, z[idx], owner[idx])
        voting = other >= 0
        behind = idx[np.where(voting, other, 0)]  # S, as an index into points
        hides = voting & (z[idx] < z[behind] * (1 - FREE_SPACE_MARGIN))
        seen_colour = sample_image(blurred(image), uv[idx])
        shows_s = np.abs(seen_colour - colours[behind]).mean(1) < tolerance
        not_own = np.abs(seen_colour - colours[idx]).mean(1) > tolerance
        seen[idx[voting]] += 1
        condemned[idx[hides & shows_s & not_own]] += 1
    return (condemned >= FREE_SPACE_MIN_VIEWS) & (condemned >= min_fraction * seen)
