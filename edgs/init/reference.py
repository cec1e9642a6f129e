"""The work on one reference view i with its J neighbours, in the order of the paper's method:

1. dense matches of i against each neighbour j (Sec. 3.2): edgs/init/tasks.py plans which pairs are
   matched (once per pair, both directions) and runs them, in this process or on a cluster;
2. triangulation of every reference pixel with each neighbour (Sec. 3.3): `triangulate_reference`;
3. the confidence and reprojection tests, the sampling distribution p^i and M pixels drawn from it
   (Sec. 3.4): `passing_matches`, sampling.py, `best_points`; optionally a multi-view re-solve of the
   sampled points (`refine_sampled`, not in the paper);
4. colour and spherical harmonics (Sec. 3.5, `colour_and_sh`) and the scale (`splats.pixel_scale`) of each
   sampled splat;
5. beyond the paper: samples on the pixels no neighbour matched, for hole filling (`hole_samples`).

`process_reference` runs 2-5 and returns the reference's ReferencePoints.
"""
from __future__ import annotations

import numpy as np

from edgs.gaussians import num_sh_bases
from edgs.init.config import InitConfig
from edgs.init.consistency import check_views, consistent_matches
from edgs.init.holes import HoleCandidates, hole_candidates, wanted_pixels
from edgs.init.pixels import mean_focal_px, pixel_centres, sample_image
from edgs.init.sampling import pass_mask, sample_pixels, sampling_weights
from edgs.init.splats import ReferencePoints, dc_only, fit_sh_coefficients, fits_sh, pixel_scale
from edgs.init.triangulation import (
    epipolar_distance, fundamental_matrix, in_front, project, refine_multiview, reprojection_error, triangulate_pair,
    triangulate_views,
)
from edgs.scene.cameras import Camera
from edgs.scene.scene import Scene
from edgs.timing import StageTimer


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


def foreground_mask(scene: Scene, index: int, config: InitConfig) -> np.ndarray | None:
    """(H*W,) bool: pixels with alpha > 0.5 of an RGBA view when config.use_alpha_mask, else None."""
    if not config.use_alpha_mask:
        return None
    alpha = scene.alpha(index)
    return None if alpha is None else alpha.reshape(-1) > 0.5


def passing_matches(tri: dict, config: InitConfig, tau_proj_px: float, foreground: np.ndarray | None) -> np.ndarray:
    """(J, H*W) bool: the matches that pass the paper's confidence and reprojection tests (each
    switchable), the epipolar test when tau_epipolar_px is set, and lie on the foreground (if given)."""
    passes = pass_mask(tri["confidence"], tri["error"], tri["usable"], config.tau_corr, tau_proj_px,
                       config.use_confidence_filter, config.use_reprojection_filter)
    if config.tau_epipolar_px is not None:
        passes &= tri["epipolar"] < config.tau_epipolar_px
    if foreground is not None:
        passes &= foreground[None]
    return passes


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


def consistent_passes(scene: Scene, ref: int, neighbours: list[int], tri: dict, passes: np.ndarray,
                      config: InitConfig) -> np.ndarray:
    """`passes` (J, H*W) without the matches that the reference's config.consistency_views nearest other
    training views contradict (edgs/init/consistency.py)."""
    views = check_views(scene.cameras, scene.train_ids, ref, neighbours, config.consistency_views,
                        config.neighbour_distance)
    return consistent_matches(tri["points"], passes, scene.image(ref), [scene.cameras[v] for v in views],
                              [scene.image(v) for v in views], config.consistency_tolerance,
                              config.consistency_fraction, scene.cameras[ref].center, config.consistency_max_angle)


def best_points(tri: dict, passes: np.ndarray, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For pixels pix: the point of the passing neighbour with the highest confidence
    (M, 3), and the (J, M) bool mask of that neighbour."""
    p_s = passes[:, pix]
    best = np.argmax(np.where(p_s, tri["confidence"][:, pix], -1.0), axis=0)
    used = np.zeros_like(p_s)
    used[best, np.arange(len(pix))] = True
    return tri["points"][best, pix], used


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


def colour_and_sh(points, ref_color, cams, images, used, config: InitConfig) -> np.ndarray:
    """(M, 16, 3) float64 SH coefficients from the reference colour ref_color (M, 3) and the colours the
    neighbours see at points (M, 3) (Sec. 3.5).

    cams/images: [reference] + neighbours; used (M, V) bool observations (the reference always).
    Padded with zeros to degree 3; DC only when the SH fit is off.
    """
    sh = dc_only(ref_color)
    if not fits_sh(config) or len(points) == 0:
        return sh
    dirs = np.stack([points - c.center for c in cams], axis=1)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    colors = np.zeros((len(points), len(cams), 3))
    colors[:, 0] = ref_color
    for v in range(1, len(cams)):
        uv, _ = project(cams[v].projection, points)
        sel = used[:, v]
        if sel.any():
            colors[sel, v] = sample_image(images[v], uv[sel])
    sh[:, :num_sh_bases(config.sh_degree)] = fit_sh_coefficients(sh[:, 0].copy(), dirs, colors, used, config)
    return sh


def hole_samples(ref_cam: Camera, image: np.ndarray, tri: dict, passes: np.ndarray, foreground: np.ndarray | None,
                 matched_samples: int, background, config: InitConfig, rng: np.random.Generator) -> HoleCandidates:
    """Hole-filling candidates of the reference on its pixels that no neighbour matched, at fill_holes times
    the density of its `matched_samples` over the matched pixels. Only foreground pixels (when an alpha
    mask is given) farther than fill_colour_tolerance from `background` (3,) RGB get samples (the others
    need no Gaussian). The samples are drawn from `rng`."""
    covered = passes.any(axis=0)
    cov = np.flatnonzero(covered)
    depth = np.zeros(covered.size)
    depth[cov] = project(ref_cam.projection, best_points(tri, passes, cov)[0])[1]
    wanted = wanted_pixels(image, foreground, background, config.fill_colour_tolerance)
    count = int(round(config.fill_holes * matched_samples * (wanted & ~covered).sum() / max(len(cov), 1)))
    return hole_candidates(ref_cam, image, covered, depth, wanted, count, rng, config.fill_flat_tolerance)


def reference_rng(seed: int, ref: int) -> np.random.Generator:
    """The random Generator of reference view `ref` (its view index in the scene, not its position in the
    list of references): the child `ref` of SeedSequence(seed), independent of every other reference's."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(ref,)))


def process_reference(scene: Scene, ref: int, neighbours: list[int], matches: list, config: InitConfig,
                      rng: np.random.Generator, timer: StageTimer, background=None) -> ReferencePoints:
    """Triangulate, filter, sample, colour and scale the splats of reference view `ref` (steps 2-5 of the
    module docstring); also draw its hole-filling candidates when config.fill_holes > 0.

    A pure function of its arguments and of `rng`'s state, for running references apart:
    * it reads the cameras of `ref` and `neighbours`, their images (scene.image), the alpha of `ref`
      (scene.alpha, only with config.use_alpha_mask), `matches` (one (warp (H, W, 2) in neighbour pixels,
      confidence (H, W)) per neighbour, in the order of `neighbours`), `config` and `background` ((3,)
      RGB or None, used by hole filling only). It writes nothing but the seconds of `timer` (and the
      scene's image cache).
    * randomness is drawn from `rng` only, in this order: the M samples (sampling.sample_pixels: one
      rng.choice without replacement when p^i is uniform, one Gumbel draw per passing pixel otherwise,
      nothing when at most M pixels pass), then, when fill_holes > 0, the hole samples
      (holes.hole_candidates, the same way). The pipeline hands each reference its own Generator,
      `reference_rng(config.seed, ref)`, so a reference's draws do not depend on the other references
      nor on where or in which order they run.
    """
    ref_cam = scene.cameras[ref]
    nb_cams = [scene.cameras[j] for j in neighbours]
    tau_proj = config.reprojection_threshold_px(ref_cam.width, ref_cam.height)
    with timer.stage("triangulation"):
        min_conf = config.tau_corr if config.use_confidence_filter else 0.0
        tri = triangulate_reference(ref_cam, nb_cams, matches, min_conf)
    with timer.stage("sampling"):
        foreground = foreground_mask(scene, ref, config)
        passes = passing_matches(tri, config, tau_proj, foreground)
        matched = int(passes.any(axis=0).sum())
        if config.consistency_views > 0:
            passes = consistent_passes(scene, ref, neighbours, tri, passes, config)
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
        images = [image] + [scene.image(j) for j in neighbours]
        observed = np.concatenate([np.ones((len(pix), 1), bool), used.T], axis=1)
        sh = colour_and_sh(points, ref_color, [ref_cam] + nb_cams, images, observed, config)
        scales = pixel_scale(project(ref_cam.projection, points)[1], mean_focal_px(ref_cam), config.scale_k)
    stats = {"pixels": int(weights.size), "passing": int((weights > 0).sum()), "sampled": int(len(pix)),
             "multiview_refined": int(refined.sum()), "filled": 0,
             "inconsistent": matched - int(passes.any(axis=0).sum()),
             **match_stats(passes, tri["epipolar"], foreground)}
    holes = None
    if config.fill_holes > 0:
        with timer.stage("sampling"):
            holes = hole_samples(ref_cam, image, tri, passes, foreground, len(pix), background, config, rng)
    return ReferencePoints(ref, points, pix, ref_color.astype(np.float32), sh.astype(np.float32),
                           scales.astype(np.float32), used.T, stats, holes, passes.any(axis=0))
