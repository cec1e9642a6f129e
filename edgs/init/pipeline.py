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

from edgs.gaussians import SH_C0, Gaussians, knn_scales, num_sh_bases, rgb_to_sh0
from edgs.init.config import InitConfig
from edgs.init.holes import HoleCandidates, MatchedDepth, gate_holes, hole_candidates
from edgs.init.neighbours import nearest_neighbours, select_reference_views
from edgs.init.pixels import pixel_centres, sample_image
from edgs.init.report import matching_summary
from edgs.init.sampling import pass_mask, sample_pixels, sampling_weights
from edgs.init.sh_fit import fit_sh
from edgs.init.triangulation import (
    epipolar_distance, fundamental_matrix, in_front, project, refine_multiview, reprojection_error, triangulate_pair,
    triangulate_views,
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
    holes: HoleCandidates | None = None  # unmatched samples waiting for `fill_holes`
    covered: np.ndarray | None = None  # (H*W,) bool pixels that passed with some neighbour (kept for the preview)

    def append(self, pixels, points, colors, scales) -> None:
        """Add DC-only points (no neighbour observation) for flat reference pixels."""
        sh = np.zeros((len(points), 16, 3), np.float32)
        sh[:, 0] = rgb_to_sh0(colors)
        self.points = np.concatenate([self.points, points])
        self.pixels = np.concatenate([self.pixels, pixels])
        self.colors = np.concatenate([self.colors, colors.astype(np.float32)])
        self.sh = np.concatenate([self.sh, sh])
        self.scales = np.concatenate([self.scales, scales.astype(np.float32)])
        self.neighbour_used = np.concatenate([self.neighbour_used, np.zeros((len(points), self.neighbour_used.shape[1]), bool)])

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


def triangulate_reference(ref_cam: Camera, nb_cams: list[Camera], matches: list, min_confidence: float = 0.0) -> dict:
    """Pairwise DLT of the reference pixels with each neighbour.

    Only pixels with confidence > min_confidence are triangulated (the others could not
    pass the confidence test; they get NaN points and infinite errors).
    Returns arrays over (J, H*W): points (J, K, 3), error (max of both views, px),
    usable (finite, in front of both cameras, match inside the neighbour), confidence,
    epipolar (distance of the match from the reference pixel's epipolar line in the
    neighbour, px; inf where not triangulated) and uv_nb (J, K, 2) matched coordinates.
    """
    uv_ref = pixel_centres(ref_cam)
    k = len(uv_ref)
    pts, err, usable, conf, uv_nb, epi = [], [], [], [], [], []
    for cam, (warp, confidence) in zip(nb_cams, matches):
        uv_j = warp.reshape(-1, 2).astype(np.float64)
        c = confidence.reshape(-1)
        todo = np.flatnonzero(c > min_confidence)
        X = np.full((k, 3), np.nan)
        e = np.full(k, np.inf)
        d = np.full(k, np.inf)
        if len(todo):
            d[todo] = np.nan_to_num(epipolar_distance(fundamental_matrix(ref_cam, cam), uv_ref[todo], uv_j[todo]),
                                    nan=np.inf)
            Xt = triangulate_pair(ref_cam.projection, ref_cam.K, cam.projection, cam.K, uv_ref[todo], uv_j[todo])
            # reprojection_error is inf behind a camera (and NaN for NaN points): finite = usable
            e[todo] = np.maximum(reprojection_error(ref_cam.projection, Xt, uv_ref[todo]),
                                 reprojection_error(cam.projection, Xt, uv_j[todo]))
            X[todo] = Xt
        ok = np.isfinite(e) & (c > 0)
        pts.append(X), err.append(e), usable.append(ok), conf.append(c), uv_nb.append(uv_j), epi.append(d)
    return {"uv_ref": uv_ref, "points": np.stack(pts), "error": np.stack(err), "usable": np.stack(usable),
            "confidence": np.stack(conf), "uv_nb": np.stack(uv_nb), "epipolar": np.stack(epi)}


def match_stats(passes: np.ndarray, epipolar: np.ndarray, foreground: np.ndarray | None) -> dict:
    """Coverage (share of the reference's (foreground) pixels that pass with some
    neighbour) and the median / 90th percentile epipolar distance (px) of the accepted
    matches, pooled over neighbours."""
    covered = passes.any(axis=0)
    pixels = covered.size if foreground is None else int(foreground.sum())
    accepted = epipolar[passes]
    quantiles = np.percentile(accepted, [50, 90]) if accepted.size else [float("nan")] * 2
    return {"coverage": float(covered.sum() / max(pixels, 1)), "epipolar_median_px": float(quantiles[0]),
            "epipolar_p90_px": float(quantiles[1])}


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


def process_reference(scene: Scene, ref: int, neighbours: list[int], matches: list, config: InitConfig,
                      rng: np.random.Generator, timer: StageTimer, background=None) -> ReferencePoints:
    """Triangulate, filter, sample and colour the points of one reference view (and draw
    its hole-filling candidates when config.fill_holes; unmatched pixels within
    fill_colour_tolerance of `background` (3,) need no Gaussian and get none)."""
    ref_cam = scene.cameras[ref]
    nb_cams = [scene.cameras[j] for j in neighbours]
    tau_proj = config.reprojection_threshold_px(ref_cam.width, ref_cam.height)
    with timer.stage("triangulation"):
        min_conf = config.tau_corr if config.use_confidence_filter else 0.0
        tri = triangulate_reference(ref_cam, nb_cams, matches, min_conf)
    with timer.stage("sampling"):
        passes = pass_mask(tri["confidence"], tri["error"], tri["usable"], config.tau_corr, tau_proj,
                           config.use_confidence_filter, config.use_reprojection_filter)
        if config.tau_epipolar_px is not None:
            passes &= tri["epipolar"] < config.tau_epipolar_px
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
             "multiview_refined": int(refined.sum()), "filled": 0,
             **match_stats(passes, tri["epipolar"], foreground)}
    holes = None
    if config.fill_holes > 0:
        with timer.stage("sampling"):
            covered = passes.any(axis=0)
            cov = np.flatnonzero(covered)
            depth = np.zeros(covered.size)
            depth[cov] = project(ref_cam.projection, best_points(tri, passes, cov)[0])[1]
            wanted = np.ones(covered.size, bool) if foreground is None else foreground.copy()
            if background is not None:
                distance = np.abs(image.reshape(-1, 3) - np.asarray(background, np.float32)).mean(1)
                wanted &= distance > config.fill_colour_tolerance
            count = int(round(config.fill_holes * len(pix) * (wanted & ~covered).sum() / max(len(cov), 1)))
            holes = hole_candidates(ref_cam, image, covered, depth, wanted, count, rng)
    return ReferencePoints(ref, points, pix, ref_color.astype(np.float32), sh.astype(np.float32),
                           scales.astype(np.float32), used.T, stats, holes, passes.any(axis=0))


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


def matched_gaussians(scene: Scene, config: InitConfig, progress: bool, timer: StageTimer,
                      background=None) -> tuple[list, dict]:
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
        parts.append(process_reference(scene, r, nbs[r], matches, config, rng, timer, background))
        covered, parts[-1].covered = parts[-1].covered, None
        if preview is None:
            preview = {"reference": r, "neighbours": nbs[r], "warps": [m[0] for m in matches],
                       "confidences": [m[1] for m in matches], "sampled_pixels": parts[-1].pixels,
                       "covered": covered, "stats": parts[-1].stats}
    if config.fill_holes > 0:
        with timer.stage("sampling"):
            gate = nearest_neighbours(cams, refs_local, min(config.fill_gate_views, len(cams) - 1), config.neighbour_distance)
            fill_holes(scene, parts, {train[r]: [train[j] for j in gate[r]] for r in refs_local}, config)
    info = {"references": refs, "neighbours": {str(k): v for k, v in nbs.items()}, "pairs_matched": cache.pairs_run}
    return parts, info, preview


def fill_holes(scene: Scene, parts: list[ReferencePoints], gate_views: dict[int, list[int]], config: InitConfig) -> None:
    """Gate each reference's unmatched samples (holes.gate_holes) against its `gate_views`
    and append the kept ones: DC colour, sigma = scale_k * depth / focal / sqrt(fill_holes)."""
    matched = np.concatenate([p.points for p in parts])
    depth = MatchedDepth(scene.cameras, matched)
    for part in parts:
        holes, part.holes = part.holes, None
        if holes is None or len(holes.pixels) == 0:
            continue
        kept, points = gate_holes(holes, gate_views[part.reference], scene.cameras, scene.image, depth,
                                  config.fill_colour_tolerance)
        z = project(scene.cameras[part.reference].projection, points)[1]
        part.append(holes.pixels[kept], points, holes.colours[kept],
                    config.scale_k * z / holes.focal / np.sqrt(config.fill_holes))
        part.stats.update({"filled": int(kept.sum()), "fill_rejected": int((~kept).sum())})


def initialize(scene: Scene, config: InitConfig | None = None, progress: bool = True,
               background=None) -> InitResult:
    """EDGS initialisation of `scene` (in whatever frame it is given, e.g. scene.normalized()).

    background: (3,) RGB in [0, 1] that renders are composited onto (the trainer's), or None;
    used only by hole filling.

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
        parts, info, preview = matched_gaussians(scene, config, progress, timer, background)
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
        info["matching"] = matching_summary(info["per_reference"])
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
