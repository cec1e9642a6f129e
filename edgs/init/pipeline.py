"""EDGS initialisation: reference views -> dense matches -> triangulation -> sampling ->
per-point colour, SH, scale -> Gaussians (in the frame of the scene passed in).

Entry point for the trainer: `initialize(scene, config, progress) -> InitResult`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from edgs.gaussians import SH_C0, Gaussians, knn_scales, num_sh_bases
from edgs.init.config import InitConfig
from edgs.init.neighbours import nearest_neighbours, select_reference_views
from edgs.init.sampling import pass_mask, sample_pixels, sampling_weights
from edgs.init.sh_fit import fit_sh
from edgs.init.triangulation import (
    in_front, project, refine_multiview, reprojection_error, triangulate_pair, triangulate_views,
)
from edgs.scene.cameras import Camera
from edgs.scene.scene import Scene
from edgs.timing import StageTimer

STAGES = ("neighbours", "matching", "triangulation", "sampling", "colour_sh", "assemble")


@dataclass
class InitResult:
    """gaussians: in the scene's frame, SH degree 3. seconds: per stage plus "total".
    info: counts etc. (JSON-serialisable). preview: matches of the first reference view
    (reference, neighbours, warps, confidences, sampled pixels) for plots, or None."""

    gaussians: Gaussians
    seconds: dict
    info: dict
    config: InitConfig
    preview: dict | None = None


@dataclass
class ReferencePoints:
    """What one reference view contributes (all arrays over its sampled pixels)."""

    reference: int
    points: np.ndarray          # (M, 3) world
    pixels: np.ndarray          # (M,) flat pixel indices in the reference
    colors: np.ndarray          # (M, 3) reference colour
    sh: np.ndarray              # (M, K, 3) SH coefficients (index 0 = DC)
    scales: np.ndarray          # (M,) isotropic sigma, world units
    neighbour_used: np.ndarray  # (M, J) bool: neighbours whose match produced the point
    stats: dict = field(default_factory=dict)

    def keep(self, mask: np.ndarray) -> None:
        """Drop the points where mask (M,) is False."""
        for name in ("points", "pixels", "colors", "sh", "scales", "neighbour_used"):
            setattr(self, name, getattr(self, name)[mask])


def outside_masks(scene: Scene, points: np.ndarray) -> np.ndarray:
    """(N,) bool: points that project onto the background (alpha <= 0.5) of a training
    view whose image they fall in (the visual hull test; all False without alpha)."""
    out = np.zeros(len(points), bool)
    for i in scene.train_ids:
        alpha = scene.alpha(i)
        if alpha is None:
            continue
        uv, w = project(scene.cameras[i].projection, points)
        with np.errstate(invalid="ignore"):
            x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            inside = (w > 0) & (x >= 0) & (y >= 0) & (x < alpha.shape[1]) & (y < alpha.shape[0])
        idx = np.flatnonzero(inside)
        out[idx] |= alpha[y[idx].astype(int), x[idx].astype(int)] <= 0.5
    return out


def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colours (N, 3) of image (H, W, 3) at continuous pixel coordinates uv (N, 2),
    pixel centre convention (index (x, y) at (x + 0.5, y + 0.5)); edge pixels replicated."""
    uv = np.asarray(uv, np.float32)
    map_x = (uv[:, 0] - 0.5).reshape(-1, 1)
    map_y = (uv[:, 1] - 0.5).reshape(-1, 1)
    out = cv2.remap(np.ascontiguousarray(image, np.float32), map_x, map_y, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)


def pixel_centres(camera: Camera) -> np.ndarray:
    """(H*W, 2) continuous coordinates of all pixel centres, row-major."""
    gx, gy = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def triangulate_reference(ref_cam: Camera, nb_cams: list[Camera], matches: list, min_confidence: float = 0.0) -> dict:
    """Pairwise DLT of the reference pixels with each neighbour.

    Only pixels with confidence > min_confidence are triangulated (the others could not
    pass the confidence test; they get NaN points and infinite errors).
    Returns arrays over (J, H*W): points (J, K, 3), error (max of both views, px),
    usable (finite, in front of both cameras, match inside the neighbour), confidence,
    and uv_nb (J, K, 2) matched coordinates.
    """
    uv_ref = pixel_centres(ref_cam)
    k = len(uv_ref)
    pts, err, usable, conf, uv_nb = [], [], [], [], []
    for cam, (warp, confidence) in zip(nb_cams, matches):
        uv_j = warp.reshape(-1, 2).astype(np.float64)
        c = confidence.reshape(-1)
        todo = np.flatnonzero(c > min_confidence)
        X = np.full((k, 3), np.nan)
        e = np.full(k, np.inf)
        if len(todo):
            Xt = triangulate_pair(ref_cam.projection, ref_cam.K, cam.projection, cam.K, uv_ref[todo], uv_j[todo])
            # reprojection_error is inf behind a camera (and NaN for NaN points): finite = usable
            e[todo] = np.maximum(reprojection_error(ref_cam.projection, Xt, uv_ref[todo]),
                                 reprojection_error(cam.projection, Xt, uv_j[todo]))
            X[todo] = Xt
        ok = np.isfinite(e) & (c > 0)
        pts.append(X), err.append(e), usable.append(ok), conf.append(c), uv_nb.append(uv_j)
    return {"uv_ref": uv_ref, "points": np.stack(pts), "error": np.stack(err), "usable": np.stack(usable),
            "confidence": np.stack(conf), "uv_nb": np.stack(uv_nb)}


def refine_sampled(ref_cam, nb_cams, uv_ref, uv_nb, passes, points, tau_proj_px, check_errors=True):
    """Multi-view solve for sampled pixels that pass in >= 2 neighbours.

    uv_ref (M, 2), uv_nb (J, M, 2), passes (J, M), points (M, 3) best pairwise points.
    Returns (points, refined mask); a refined point replaces the pairwise one only when
    it is in front of all its views and (if check_errors) reprojects within tau_proj.
    """
    multi = passes.sum(0) >= 2
    if not multi.any():
        return points, multi
    cams = [ref_cam] + list(nb_cams)
    P = np.stack([c.projection for c in cams])
    K = np.stack([c.K for c in cams])
    uv = np.concatenate([uv_ref[multi][:, None], np.transpose(uv_nb[:, multi], (1, 0, 2))], axis=1)
    weights = np.concatenate([np.ones((multi.sum(), 1)), passes[:, multi].T.astype(np.float64)], axis=1)
    X = triangulate_views(P, K, uv, weights)
    X = refine_multiview(P, uv, weights, np.where(np.isfinite(X), X, points[multi]))
    ok = np.all(np.isfinite(X), 1)
    for v, cam in enumerate(cams):
        used = weights[:, v] > 0
        ok &= ~used | in_front(cam.projection, X)
        if check_errors:
            ok &= ~used | (reprojection_error(cam.projection, X, uv[:, v]) < tau_proj_px)
    out = points.copy()
    idx = np.flatnonzero(multi)[ok]
    out[idx] = X[ok]
    refined = np.zeros(len(points), bool)
    refined[idx] = True
    return out, refined


def colour_and_sh(points, ref_index, ref_color, cams, images, used, config: InitConfig) -> np.ndarray:
    """(M, 16, 3) SH coefficients from the reference colour and the neighbours' colours.

    cams/images: [reference] + neighbours; used (M, V) bool observations (reference
    always). Padded with zeros to degree 3.
    """
    m = len(points)
    dc = ((ref_color - 0.5) / SH_C0).astype(np.float64)
    out = np.zeros((m, 16, 3))
    out[:, 0] = dc
    if not config.fit_sh or config.sh_degree == 0 or m == 0:
        return out
    dirs = np.stack([points - c.center for c in cams], axis=1)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    colors = np.zeros((m, len(cams), 3))
    colors[:, 0] = ref_color
    for v in range(1, len(cams)):
        uv, _ = project(cams[v].projection, points)
        sel = used[:, v]
        if sel.any():
            colors[sel, v] = sample_image(images[v], uv[sel])
    k = num_sh_bases(config.sh_degree)
    if config.sh_rest_mode == "residual" and config.dc_from_reference:
        H = fit_sh(dirs, colors, used, config.sh_degree, dc=dc)
    else:
        H = fit_sh(dirs, colors, used, config.sh_degree)
        if config.dc_from_reference:
            H[:, 0] = dc
    out[:, :k] = H
    return out


def foreground_mask(scene: Scene, index: int, config: InitConfig) -> np.ndarray | None:
    """(H*W,) bool: pixels with alpha > 0.5 of an RGBA view when config.use_alpha_mask, else None."""
    if not config.use_alpha_mask:
        return None
    alpha = scene.alpha(index)
    return None if alpha is None else alpha.reshape(-1) > 0.5


def best_points(tri: dict, passes: np.ndarray, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For pixels pix: the point of the passing neighbour with the highest confidence
    (M, 3), and the (J, M) bool mask of that neighbour."""
    p_s = passes[:, pix]
    best = np.argmax(np.where(p_s, tri["confidence"][:, pix], -1.0), axis=0)
    used = np.zeros_like(p_s)
    used[best, np.arange(len(pix))] = True
    return tri["points"][best, pix], used


def hole_samples(ref_cam: Camera, tri: dict, passes: np.ndarray, foreground: np.ndarray | None, n_matched: int,
                 config: InitConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples for the reference's unmatched (foreground) pixels, see InitConfig.fill_holes.

    Returns flat pixel indices (F,), world points (F, 3) on the pixel's ray at the camera
    depth of the nearest matched pixel or the 90th percentile of the matched depths,
    whichever is farther, and sigmas (F,) in world units.
    """
    from scipy import ndimage

    h, w = ref_cam.height, ref_cam.width
    covered = passes.any(axis=0)
    holes = ~covered if foreground is None else ~covered & foreground
    n_covered, n_holes = int(covered.sum()), int(holes.sum())
    count = int(round(config.fill_holes * n_matched * n_holes / max(n_covered, 1)))
    if n_covered == 0 or count == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    pix = sample_pixels(holes.astype(np.float64), count, rng)
    cov = np.flatnonzero(covered)
    depth = np.zeros(h * w)
    depth[cov] = project(ref_cam.projection, best_points(tri, passes, cov)[0])[1]
    _, (iy, ix) = ndimage.distance_transform_edt(~covered.reshape(h, w), return_indices=True)
    # unmatched regions are mostly textureless background (sky, walls, backdrops): keep them
    # at least as far as most matched surface, so that they cannot occlude it in other views
    z = np.maximum(depth[(iy * w + ix).reshape(-1)[pix]], np.percentile(depth[cov], 90))
    uv = tri["uv_ref"][pix]
    rays = np.stack([(uv[:, 0] - ref_cam.cx) / ref_cam.fx, (uv[:, 1] - ref_cam.cy) / ref_cam.fy, np.ones(len(pix))], 1)
    c2w = ref_cam.camera_to_world
    points = (rays * z[:, None]) @ c2w[:3, :3].T + c2w[:3, 3]
    sigmas = config.scale_k * z / (0.5 * (ref_cam.fx + ref_cam.fy)) / np.sqrt(config.fill_holes)
    return pix, points, sigmas


def process_reference(scene: Scene, ref: int, neighbours: list[int], matches: list, config: InitConfig,
                      rng: np.random.Generator, timer: StageTimer) -> ReferencePoints:
    """Triangulate, filter, sample and colour the points of one reference view."""
    ref_cam = scene.cameras[ref]
    nb_cams = [scene.cameras[j] for j in neighbours]
    tau_proj = config.reprojection_threshold_px(ref_cam.width, ref_cam.height)
    with timer.stage("triangulation"):
        min_conf = config.tau_corr if config.use_confidence_filter else 0.0
        tri = triangulate_reference(ref_cam, nb_cams, matches, min_conf)
    with timer.stage("sampling"):
        passes = pass_mask(tri["confidence"], tri["error"], tri["usable"], config.tau_corr, tau_proj,
                           config.use_confidence_filter, config.use_reprojection_filter)
        foreground = foreground_mask(scene, ref, config)
        if foreground is not None:
            passes &= foreground[None]
        weights = sampling_weights(passes, tri["confidence"], config.sampling)
        pix = sample_pixels(weights, config.samples_per_reference, rng)
        points, used = best_points(tri, passes, pix)
    refined = np.zeros(len(pix), bool)
    if config.multiview_refine and len(nb_cams) >= 2:
        with timer.stage("triangulation"):
            p_s = passes[:, pix]
            points, refined = refine_sampled(ref_cam, nb_cams, tri["uv_ref"][pix], tri["uv_nb"][:, pix], p_s, points,
                                             tau_proj, config.use_reprojection_filter)
            used = np.where(refined[None], p_s, used)
    with timer.stage("colour_sh"):
        image = scene.image(ref)
        ref_color = sample_image(image, tri["uv_ref"][pix]).astype(np.float64)
        cams = [ref_cam] + nb_cams
        images = [image] + [scene.image(j) for j in neighbours]
        obs = np.concatenate([np.ones((len(pix), 1), bool), used.T], axis=1)
        sh = colour_and_sh(points, ref, ref_color, cams, images, obs, config)
        _, depth = project(ref_cam.projection, points)
        scales = config.scale_k * depth / (0.5 * (ref_cam.fx + ref_cam.fy))
    stats = {"pixels": int(weights.size), "passing": int((weights > 0).sum()), "sampled": int(len(pix)),
             "multiview_refined": int(refined.sum()), "filled": 0}
    if config.fill_holes > 0:
        with timer.stage("sampling"):
            fill_pix, fill_points, fill_scales = hole_samples(ref_cam, tri, passes, foreground, len(pix), config, rng)
            fill_color = sample_image(image, tri["uv_ref"][fill_pix]).astype(np.float64)
            fill_sh = np.zeros((len(fill_pix), 16, 3))
            fill_sh[:, 0] = (fill_color - 0.5) / SH_C0
        pix, points = np.concatenate([pix, fill_pix]), np.concatenate([points, fill_points])
        ref_color, sh = np.concatenate([ref_color, fill_color]), np.concatenate([sh, fill_sh])
        scales = np.concatenate([scales, fill_scales])
        used = np.concatenate([used, np.zeros((len(nb_cams), len(fill_pix)), bool)], axis=1)
        stats["filled"] = int(len(fill_pix))
    return ReferencePoints(ref, points, pix, ref_color.astype(np.float32), sh.astype(np.float32),
                           scales.astype(np.float32), used.T, stats)


class _MatchCache:
    """Runs the matcher in both directions and keeps the reverse match until it is needed."""

    def __init__(self, scene: Scene, matcher, needed: set[tuple[int, int]]) -> None:
        self.scene, self.matcher, self.needed = scene, matcher, needed
        self.store: dict[tuple[int, int], tuple] = {}
        self.pairs_run = 0

    def get(self, a: int, b: int):
        if (a, b) in self.store:
            return self.store.pop((a, b))
        ab, ba = self.matcher.match_both(self.scene.image(a), self.scene.image(b))
        self.pairs_run += 1
        if (b, a) in self.needed:
            self.store[(b, a)] = ba
        return ab


def matched_gaussians(scene: Scene, config: InitConfig, progress: bool, timer: StageTimer) -> tuple[list, dict]:
    """All ReferencePoints of the matching pipeline and an info dict."""
    from tqdm.auto import tqdm

    from edgs.init.matchers import make_matcher

    train = list(scene.train_ids)
    cams = [scene.cameras[i] for i in train]
    with timer.stage("neighbours"):
        refs_local = select_reference_views(cams, config.num_references, config.neighbour_distance, config.seed)
        nbs_local = nearest_neighbours(cams, refs_local, config.num_neighbours, config.neighbour_distance)
        refs = [train[i] for i in refs_local]
        nbs = {train[r]: [train[j] for j in nbs_local[r]] for r in refs_local}
    with timer.stage("matching"):
        matcher = make_matcher(config)
    needed = {(r, j) for r in refs for j in nbs[r]}
    cache = _MatchCache(scene, matcher, needed)
    rng = np.random.default_rng(config.seed)
    parts, preview = [], None
    for r in tqdm(refs, desc="edgs init: match+triangulate per reference", disable=not progress, unit="ref"):
        with timer.stage("matching"):
            matches = [cache.get(r, j) for j in nbs[r]]
        parts.append(process_reference(scene, r, nbs[r], matches, config, rng, timer))
        if preview is None:
            preview = {"reference": r, "neighbours": nbs[r], "warps": [m[0] for m in matches],
                       "confidences": [m[1] for m in matches], "sampled_pixels": parts[-1].pixels}
    info = {"references": refs, "neighbours": {str(k): v for k, v in nbs.items()}, "pairs_matched": cache.pairs_run}
    return parts, info, preview


def initialize(scene: Scene, config: InitConfig | None = None, progress: bool = True) -> InitResult:
    """EDGS initialisation of `scene` (in whatever frame it is given, e.g. scene.normalized()).

    Returns Gaussians with SH degree 3, isotropic scale k * depth / focal, identity
    rotation, the configured opacity, plus per-stage seconds and counts.
    """
    config = config or InitConfig()
    config.validate()
    timer = StageTimer(STAGES)
    t0 = time.perf_counter()
    if config.matcher == "pointcloud":
        from edgs.init.matchers.pointcloud import load_point_cloud

        with timer.stage("assemble"):
            points, colors = load_point_cloud(config.point_cloud, config.point_cloud_max_points, config.seed)
        parts, info = pointcloud_gaussians(scene, points, colors, config, timer, progress=progress)
        preview = None
    else:
        parts, info, preview = matched_gaussians(scene, config, progress, timer)
    with timer.stage("assemble"):
        carved = 0
        if config.use_alpha_mask and config.matcher != "pointcloud":
            for part in parts:
                outside = outside_masks(scene, part.points)
                part.keep(~outside)
                carved += int(outside.sum())
        gaussians = assemble(parts, config)
        info.update({
            "outside_alpha_masks": carved,
            "num_gaussians": len(gaussians),
            "per_reference": {str(p.reference): p.stats for p in parts},
            "multiview_refined": int(sum(p.stats.get("multiview_refined", 0) for p in parts)),
        })
    seconds = dict(timer.seconds)
    seconds["total"] = time.perf_counter() - t0
    return InitResult(gaussians=gaussians, seconds=seconds, info=info, config=config, preview=preview)


def assemble(parts: list[ReferencePoints], config: InitConfig) -> Gaussians:
    """Union over references -> Gaussians (float32, SH degree 3)."""
    if not parts or sum(len(p.points) for p in parts) == 0:
        from edgs.errors import EdgsError

        raise EdgsError("init: no point passed the confidence and reprojection tests (check poses and images)")
    means = np.concatenate([p.points for p in parts])
    sh = np.concatenate([p.sh for p in parts])
    scales = np.concatenate([p.scales for p in parts])
    if config.scale_knn is not None:
        scales = np.minimum(scales, config.scale_knn * knn_scales(means))
    rgb = np.concatenate([p.colors for p in parts])
    sh = torch.from_numpy(sh.astype(np.float32, copy=False))
    g = Gaussians.create(torch.from_numpy(means), torch.from_numpy(rgb).float(), torch.from_numpy(scales).float(),
                         opacity=config.opacity, sh_degree=3, shN=sh[:, 1:])
    g.sh0 = sh[:, :1].contiguous()
    return g


def pointcloud_gaussians(scene: Scene, points: np.ndarray, colors: np.ndarray, config: InitConfig,
                         timer: StageTimer, max_views: int = 8, progress: bool = False) -> tuple[list, dict]:
    """Gaussians from a user point cloud: colour from the cloud (DC), SH fitted over up to
    `max_views` training views that see the point (z-buffer over the cloud), scale from
    the nearest such view (k * depth / focal); points no training view sees are kept
    with the scale of the median."""
    from tqdm.auto import tqdm

    from edgs.init.matchers.pointcloud import visibility

    cams = scene.train_cameras
    n = len(points)
    with timer.stage("sampling"):
        depth_over_f = np.full((len(cams), n), np.inf)
        for v, cam in enumerate(tqdm(cams, desc="edgs init: point-cloud visibility", disable=not progress, unit="view")):
            vis, _, z = visibility(cam, points)
            depth_over_f[v, vis] = z[vis] / (0.5 * (cam.fx + cam.fy))
        order = np.argsort(depth_over_f, axis=0)[:max_views]  # (Vmax, n) nearest visible views
        seen = np.take_along_axis(depth_over_f, order, 0)
        nearest = seen[0]
        finite = np.isfinite(nearest)
        scale = np.where(finite, nearest, np.median(nearest[finite]) if finite.any() else 1.0)
    with timer.stage("colour_sh"):
        sh = np.zeros((n, 16, 3))
        sh[:, 0] = (colors - 0.5) / SH_C0
        if config.fit_sh and config.sh_degree > 0:
            used = np.isfinite(seen).T  # (n, Vmax)
            dirs = np.zeros((n, order.shape[0], 3))
            obs = np.zeros((n, order.shape[0], 3))
            for slot in range(order.shape[0]):
                for v in np.unique(order[slot][used[:, slot]]):
                    sel = used[:, slot] & (order[slot] == v)
                    cam = cams[v]
                    d = points[sel] - cam.center
                    dirs[sel, slot] = d / np.linalg.norm(d, axis=1, keepdims=True)
                    uv, _ = cam.project(points[sel])
                    obs[sel, slot] = sample_image(scene.image(scene.train_ids[v]), uv)
            dirs[~used] = np.array([0.0, 0.0, 1.0])
            k = num_sh_bases(config.sh_degree)
            sh[:, :k] = fit_sh(dirs, obs, used, config.sh_degree, dc=sh[:, 0] if config.dc_from_reference else None)
    part = ReferencePoints(-1, points, np.arange(n), colors.astype(np.float64), sh, config.scale_k * scale,
                           np.zeros((n, 0), bool), {"points": n, "seen": int(finite.sum())})
    return [part], {"source": str(config.point_cloud), "points_unseen": int((~finite).sum())}
