"""The point-cloud path: Gaussians from a user-supplied coloured point cloud (.ply, e.g. LiDAR) instead of
dense matches. Each point becomes one splat with the colour of the cloud (DC), SH fitted over the training
views that see it (the same rule as the matched path, `splats.fit_sh_coefficients`) and the scale rule
k * depth / focal of the nearest such view.
"""
from __future__ import annotations

import numpy as np

from edgs.gaussians import num_sh_bases
from edgs.init.config import InitConfig
from edgs.init.matchers.pointcloud import load_point_cloud, visibility
from edgs.init.pixels import mean_focal_px, sample_image
from edgs.init.splats import ReferencePoints, dc_only, fit_sh_coefficients, fits_sh, pixel_scale
from edgs.scene.cameras import Camera
from edgs.scene.scene import Scene
from edgs.timing import StageTimer

FALLBACK_DEPTH_OVER_FOCAL = 1.0  # for a cloud no training view sees at all


def nearest_views(cams: list[Camera], points: np.ndarray, max_views: int,
                  progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Per point (P,), the up to `max_views` training views that see it (z-buffer over the cloud), nearest
    in depth / focal first: (order (V, P) indices into cams, depth_over_focal (V, P), inf where fewer views
    see the point), V = min(max_views, len(cams))."""
    from tqdm.auto import tqdm

    depth_over_focal = np.full((len(cams), len(points)), np.inf)
    for v, cam in enumerate(tqdm(cams, desc="edgs init: point-cloud visibility", disable=not progress, unit="view")):
        vis, _, z = visibility(cam, points)
        depth_over_focal[v, vis] = z[vis] / mean_focal_px(cam)
    order = np.argsort(depth_over_focal, axis=0)[:max_views]
    return order, np.take_along_axis(depth_over_focal, order, 0)


def cloud_scales(depth_over_focal: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(P,) sigma (world units) from the nearest view's depth / focal (depth_over_focal[0]), the median of
    the seen points for points no view sees; and the (P,) bool mask of the seen points."""
    nearest = depth_over_focal[0]
    seen = np.isfinite(nearest)
    fallback = np.median(nearest[seen]) if seen.any() else FALLBACK_DEPTH_OVER_FOCAL
    # the depth is already in units of the focal length, hence focal_px = 1
    return pixel_scale(np.where(seen, nearest, fallback), 1.0, k), seen


def cloud_observations(scene: Scene, points: np.ndarray, order: np.ndarray,
                       depth_over_focal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the nearest views see of each point: unit viewing directions (P, V, 3) ((0, 0, 1) where not
    observed), colours (P, V, 3) in [0, 1] and the (P, V) bool observation mask (order and
    depth_over_focal as `nearest_views` returns them)."""
    cams = scene.train_cameras
    used = np.isfinite(depth_over_focal).T
    dirs = np.zeros((len(points), order.shape[0], 3))
    colours = np.zeros((len(points), order.shape[0], 3))
    for slot in range(order.shape[0]):
        for v in np.unique(order[slot][used[:, slot]]):
            sel = used[:, slot] & (order[slot] == v)
            d = points[sel] - cams[v].center
            dirs[sel, slot] = d / np.linalg.norm(d, axis=1, keepdims=True)
            uv, _ = cams[v].project(points[sel])
            colours[sel, slot] = sample_image(scene.image(scene.train_ids[v]), uv)
    dirs[~used] = np.array([0.0, 0.0, 1.0])
    return dirs, colours, used


def pointcloud_gaussians(scene: Scene, points: np.ndarray, colors: np.ndarray, config: InitConfig,
                         timer: StageTimer, max_views: int = 8, progress: bool = False) -> tuple[list, dict]:
    """Splats from a point cloud: points (P, 3) world, colors (P, 3) in [0, 1]. Colour from the cloud
    (DC), SH fitted over up to `max_views` training views that see the point, scale from the nearest such
    view (k * depth / focal); points no training view sees are kept with the scale of the median.
    Returns ([one ReferencePoints with reference -1], info)."""
    with timer.stage("sampling"):
        order, depth_over_focal = nearest_views(scene.train_cameras, points, max_views, progress)
        scales, seen = cloud_scales(depth_over_focal, config.scale_k)
    with timer.stage("colour_sh"):
        sh = dc_only(colors)
        if fits_sh(config):
            dirs, colours, used = cloud_observations(scene, points, order, depth_over_focal)
            sh[:, :num_sh_bases(config.sh_degree)] = fit_sh_coefficients(sh[:, 0].copy(), dirs, colours, used, config)
    n = len(points)
    part = ReferencePoints(-1, points, np.arange(n), colors.astype(np.float64), sh, scales,
                           np.zeros((n, 0), bool), {"points": n, "seen": int(seen.sum())})
    return [part], {"source": str(config.point_cloud), "points_unseen": int((~seen).sum())}


def pointcloud_parts(scene: Scene, config: InitConfig, timer: StageTimer, progress: bool = False):
    """The point-cloud path of `initialize`: (parts, info, preview None) from config.point_cloud."""
    with timer.stage("assemble"):
        points, colors = load_point_cloud(config.point_cloud, config.point_cloud_max_points, config.seed)
    parts, info = pointcloud_gaussians(scene, points, colors, config, timer, progress=progress)
    return parts, info, None
