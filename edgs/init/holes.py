"""Gaussians for the pixels no neighbour matched (weak texture: white walls, backdrops, sky).

Per reference (`hole_candidates`): draw samples among its unmatched pixels and give each
candidate depths: the depth of the nearest matched pixel (propagated from the confident
surroundings) and a sweep of `SWEEP` depths uniform in inverse depth over the range of the
reference's matched depths (widened by `SWEEP_MARGIN` on both sides).
After all references are matched (`gate_holes`), each candidate point is checked in the
reference's nearest training views against what those views show:

* a view where the point lands in front of the matched surface (the z-buffer of all matched
  points, `MatchedDepth`) would have real geometry hidden by it: that view votes 1 (worst);
* a view where it lands behind the matched surface is occluded there and does not vote;
* any other view votes the colour difference (mean |RGB|) between its pixel and the
  reference colour.

Candidates that at least `min_votes` views voted on with a mean below the colour tolerance
are consistent; of those, the one with the lowest mean vote plus a small penalty on its
distance (in log depth) from the propagated depth wins: on texture the colours decide, on a
textureless region (consistent at many depths) the surroundings do. A sample with no
consistent candidate is dropped (no depth explains what the other views see). On a black-background scene, unmatched dark pixels are
dropped the same way as soon as another view shows something bright there.
Samples on flat colour (`flat_pixels`) are marked: their splats may grow to the samples' spacing
(pipeline.fill_holes).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from edgs.init.pixels import mean_focal_px, sample_image
from edgs.init.sampling import sample_pixels
from edgs.init.triangulation import project
from edgs.scene.cameras import Camera

SWEEP = 16
SWEEP_MARGIN = 1.5
PRIOR_WEIGHT = 0.1  # colour-tolerance units per unit of |log(depth / propagated depth)|
FLAT_WINDOW = 9  # px, the box of flat_pixels


@dataclass
class HoleCandidates:
    """Unmatched samples of one reference: pixels (F,) flat indices, rays (F, 3) world
    directions with unit camera depth (point = centre + z * ray), depths (F, C) candidate
    camera depths, colours (F, 3) reference colours, focal (px) of the reference, flat (F,) bool:
    samples on flat colour (`flat_pixels`), whose splats may grow to the samples' spacing."""

    pixels: np.ndarray
    rays: np.ndarray
    depths: np.ndarray
    colours: np.ndarray
    centre: np.ndarray
    focal: float
    flat: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.flat is None:
            self.flat = np.zeros(len(self.pixels), bool)

    def points(self, depth: np.ndarray) -> np.ndarray:
        """World points (F, 3) at camera depths depth (F,), or (F, C, 3) at depths (F, C)."""
        rays = self.rays if depth.ndim == 1 else self.rays[:, None, :]
        return self.centre + rays * depth[..., None]


def pixel_rays(camera: Camera, pixels: np.ndarray) -> np.ndarray:
    """(F, 3) world directions of flat pixel indices' centres, scaled to camera depth 1."""
    u = pixels % camera.width + 0.5
    v = pixels // camera.width + 0.5
    rays = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(len(pixels))], 1)
    return rays @ camera.camera_to_world[:3, :3].T


def flat_pixels(image: np.ndarray, tolerance: float, window: int = FLAT_WINDOW) -> np.ndarray:
    """(H*W,) bool: pixels whose RGB standard deviation over the window x window box around them
    (averaged over the channels; the border replicated) is below `tolerance`."""
    rgb = np.ascontiguousarray(image[..., :3], dtype=np.float32)
    mean = cv2.blur(rgb, (window, window), borderType=cv2.BORDER_REPLICATE)
    mean_sq = cv2.blur(rgb * rgb, (window, window), borderType=cv2.BORDER_REPLICATE)
    std = np.sqrt(np.maximum(mean_sq - mean * mean, 0.0)).mean(axis=-1)
    return std.reshape(-1) < tolerance


def wanted_pixels(image: np.ndarray, foreground: np.ndarray | None, background, tolerance: float) -> np.ndarray:
    """(H*W,) bool: pixels that need a Gaussian if nothing covers them: on the foreground (alpha mask, or all
    when None) and farther than `tolerance` (mean |RGB|) from `background` ((3,) RGB, or None: any colour)."""
    wanted = np.ones(image.shape[0] * image.shape[1], bool) if foreground is None else foreground.copy()
    if background is not None:
        distance = np.abs(image.reshape(-1, image.shape[-1])[:, :3] - np.asarray(background, np.float32)).mean(1)
        wanted &= distance > tolerance
    return wanted


def hole_candidates(camera: Camera, image: np.ndarray, covered: np.ndarray, depth: np.ndarray,
                    foreground: np.ndarray | None, count: int, rng: np.random.Generator,
                    flat_tolerance: float | None = None) -> HoleCandidates:
    """Samples among the reference's unmatched pixels with their candidate depths.

    covered (H*W,) bool matched pixels; depth (H*W,) their camera depth (ignored elsewhere);
    foreground (H*W,) bool pixels that may get a sample (alpha mask, not the background colour) or
    None for all; count: samples to draw; flat_tolerance: mark the samples on flat colour
    (`flat_pixels`), None = none.
    """
    holes = ~covered if foreground is None else ~covered & foreground
    if not covered.any() or not holes.any() or count <= 0:
        empty = np.zeros((0, 3))
        return HoleCandidates(np.zeros(0, np.int64), empty, np.zeros((0, 1)), empty, camera.center,
                              mean_focal_px(camera))
    pix = sample_pixels(holes.astype(np.float64), count, rng)
    return candidates_at(camera, image, pix, covered, depth, image.reshape(-1, image.shape[-1])[pix, :3],
                         flat_tolerance)


def candidates_at(camera: Camera, image: np.ndarray, pix: np.ndarray, covered: np.ndarray, depth: np.ndarray,
                  colours: np.ndarray, flat_tolerance: float | None = None) -> HoleCandidates:
    """HoleCandidates of the flat pixel indices `pix` with `colours` (F, 3): the depth of the nearest
    `covered` (H*W,) pixel (`depth` (H*W,) there) and the sweep over the covered depths."""
    from scipy import ndimage

    h, w = camera.height, camera.width
    _, (iy, ix) = ndimage.distance_transform_edt(~covered.reshape(h, w), return_indices=True)
    near = depth[(iy * w + ix).reshape(-1)[pix]]
    lo, hi = np.quantile(depth[covered], [0.01, 0.99])
    sweep = 1.0 / np.linspace(SWEEP_MARGIN / lo, 1.0 / (SWEEP_MARGIN * hi), SWEEP)
    depths = np.concatenate([near[:, None], np.broadcast_to(sweep, (len(pix), SWEEP))], 1)
    flat = None if flat_tolerance is None else flat_pixels(image, flat_tolerance)[pix]
    return HoleCandidates(pix, pixel_rays(camera, pix), depths, np.asarray(colours, np.float64), camera.center,
                          mean_focal_px(camera), flat)


def merged(a: HoleCandidates | None, b: HoleCandidates) -> HoleCandidates:
    """The candidates of a (or none) and b of the same camera, a's first."""
    if a is None or len(a.pixels) == 0:
        return b
    return HoleCandidates(np.concatenate([a.pixels, b.pixels]), np.concatenate([a.rays, b.rays]),
                          np.concatenate([a.depths, b.depths]), np.concatenate([a.colours, b.colours]), a.centre,
                          a.focal, np.concatenate([a.flat, b.flat]))


class MatchedDepth:
    """Per training view, the z-buffer (H, W) of the matched points (inf where none),
    eroded by `radius` px so that sparse samples close into a surface. Built on demand."""

    def __init__(self, cameras: dict[int, Camera], points: np.ndarray, radius: int = 2) -> None:
        self.cameras, self.points, self.radius = cameras, points, radius
        self.maps: dict[int, np.ndarray] = {}

    def __call__(self, view: int) -> np.ndarray:
        if view not in self.maps:
            cam = self.cameras[view]
            uv, z = project(cam.projection, self.points)
            with np.errstate(invalid="ignore"):
                x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
                ok = (z > 0) & (x >= 0) & (y >= 0) & (x < cam.width) & (y < cam.height)
            zbuf = np.full(cam.height * cam.width, np.inf, np.float32)
            np.minimum.at(zbuf, (y[ok] * cam.width + x[ok]).astype(np.int64), z[ok].astype(np.float32))
            zbuf = zbuf.reshape(cam.height, cam.width)
            if self.radius > 0:
                kernel = np.ones((2 * self.radius + 1, 2 * self.radius + 1), np.uint8)
                zbuf = cv2.erode(zbuf, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
            self.maps[view] = zbuf
        return self.maps[view]


def view_votes(camera: Camera, image: np.ndarray, zbuf: np.ndarray, points: np.ndarray, colours: np.ndarray,
               depth_margin: float) -> np.ndarray:
    """(N,) vote of one view on points (N, 3) with reference colours (N, 3): NaN (no vote:
    outside the image, behind the camera or occluded), 1.0 (in front of the matched
    surface) or the mean |RGB| colour difference."""
    uv, z = project(camera.projection, points)
    votes = np.full(len(points), np.nan)
    with np.errstate(invalid="ignore"):
        x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
        inside = (z > 0) & (x >= 0) & (y >= 0) & (x < camera.width) & (y < camera.height)
    idx = np.flatnonzero(inside)
    if len(idx) == 0:
        return votes
    surface = zbuf[y[idx].astype(int), x[idx].astype(int)]
    zi = z[idx]
    occluded = zi > surface * (1 + depth_margin)
    in_front = np.isfinite(surface) & (zi < surface * (1 - depth_margin))
    seen = sample_image(image, uv[idx]).astype(np.float64)
    diff = np.abs(seen - colours[idx]).mean(1)
    votes[idx] = np.where(in_front, 1.0, np.where(occluded, np.nan, diff))
    return votes


def gate_holes(candidates: HoleCandidates, views: list[int], cameras: dict[int, Camera], images, depth: MatchedDepth,
               colour_tolerance: float, min_votes: int = 2, depth_margin: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Choose each sample's depth by the votes of `views` (see the module docstring).

    images: callable view -> (H, W, 3) image; depth: callable view -> (H, W) z-buffer of the matched
    points (a MatchedDepth, or z-buffers built elsewhere). Returns (kept (F,) bool, points (F_kept, 3)).
    """
    f, c = candidates.depths.shape
    if f == 0:
        return np.zeros(0, bool), np.zeros((0, 3))
    score = np.zeros((f, c))
    count = np.zeros((f, c))
    points = candidates.points(candidates.depths).reshape(f * c, 3)  # every candidate of every sample
    colours = np.repeat(candidates.colours, c, axis=0)
    for view in views:
        v = view_votes(cameras[view], images(view), depth(view), points, colours, depth_margin).reshape(f, c)
        voted = np.isfinite(v)
        score[voted] += v[voted]
        count[voted] += 1
    mean = score / np.maximum(count, 1)
    consistent = (count >= min_votes) & (mean < colour_tolerance)
    prior = np.abs(np.log(candidates.depths / candidates.depths[:, :1]))
    cost = mean + PRIOR_WEIGHT * colour_tolerance * prior
    best = np.argmin(np.where(consistent, cost, np.inf), axis=1)
    kept = consistent[np.arange(f), best]
    z = candidates.depths[np.arange(f), best]
    return kept, candidates.centre + candidates.rays[kept] * z[kept, None]
