"""A two-view plane-sweep stereo matcher with the known poses, for `bench_init_render.py --plane-sweep`
(tried for issue 12 and not kept in the package: docs/results.md, "the init's ceiling").

For view a against view b: fronto-parallel planes of a at inverse depths spaced so that a's centre pixel
moves ~1 px along its epipolar line in b between planes (32-256 planes over the depths of the scene's sparse
points, widened by 0.8x / 1.25x); b warped onto each plane (homography), ZNCC over 7x7 windows, cost 1 - ZNCC
(1 on textureless windows), semi-global aggregation along 4 paths, the best plane with a parabolic
refinement. A match is kept (confidence exp(-(e / 1 px)^2), e the left-right error of the two directions'
matches) where the aggregated best beats the second best outside +-2 planes by 5 %, the window is textured
and its ZNCC at some plane exceeds 0.3.
"""
from __future__ import annotations

import cv2
import numpy as np

WINDOW_RADIUS = 3
MIN_STD = 0.002  # grey-level standard deviation (0..1) of a textured window
SGM_P1, SGM_P2 = 0.1, 0.6  # penalties of a 1-plane and of a larger jump between neighbouring pixels


def relative_pose(cam_a, cam_b) -> tuple[np.ndarray, np.ndarray]:
    """(R, t): camera a's frame to camera b's."""
    T = cam_b.world_to_camera @ np.linalg.inv(cam_a.world_to_camera)
    return T[:3, :3], T[:3, 3]


def plane_homography(cam_a, cam_b, depth: float) -> np.ndarray:
    """(3, 3) homography of a's pixel indices to b's for the points of a at camera depth `depth`."""
    R, t = relative_pose(cam_a, cam_b)
    H = cam_b.K @ (R + np.outer(t, [0.0, 0.0, 1.0 / depth])) @ np.linalg.inv(cam_a.K)
    to_centre, to_index = np.eye(3), np.eye(3)
    to_centre[:2, 2], to_index[:2, 2] = 0.5, -0.5  # pixel index (x, y) has the coordinate (x + 0.5, y + 0.5)
    return to_index @ H @ to_centre


def project_depths(cam_a, cam_b, depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(K, 2) coordinates in b of a's pixel coordinates uv (K, 2) at camera depths `depth` (K,)."""
    rays = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(cam_a.K).T
    R, t = relative_pose(cam_a, cam_b)
    X = (rays * depth[:, None]) @ R.T + t
    return X[:, :2] / X[:, 2:3] * np.array([cam_b.fx, cam_b.fy]) + np.array([cam_b.cx, cam_b.cy])


def plane_depths(cam_a, cam_b, points: np.ndarray, max_planes: int = 256) -> np.ndarray:
    """Camera depths of a's planes, far to near, uniform in inverse depth, ~1 px apart in b."""
    _, z = cam_a.project(points)
    near, far = np.percentile(z[z > 0], [1, 99]) * np.array([0.8, 1.25])
    centre = np.array([[cam_a.cx, cam_a.cy]] * 2)
    ends = project_depths(cam_a, cam_b, np.array([near, far]), centre)
    count = int(np.clip(np.linalg.norm(ends[0] - ends[1]), 32, max_planes))
    return 1.0 / np.linspace(1.0 / far, 1.0 / near, count)


def box(image: np.ndarray) -> np.ndarray:
    size = 2 * WINDOW_RADIUS + 1
    return cv2.boxFilter(image, cv2.CV_32F, (size, size), normalize=True, borderType=cv2.BORDER_REFLECT)


def zncc_volume(gray_a, gray_b, cam_a, cam_b, depths) -> tuple[np.ndarray, np.ndarray]:
    """(D, H, W) ZNCC of a's windows with b warped onto each plane (-1 where b does not cover the window)
    and (H, W) the standard deviation of a's windows."""
    h, w = gray_a.shape
    mean_a = box(gray_a)
    var_a = np.maximum(box(gray_a * gray_a) - mean_a * mean_a, 0)
    volume = np.empty((len(depths), h, w), np.float32)
    ones = np.ones_like(gray_b)
    flags = cv2.WARP_INVERSE_MAP
    for k, depth in enumerate(depths):
        H = plane_homography(cam_a, cam_b, depth)
        warped = cv2.warpPerspective(gray_b, H, (w, h), flags=cv2.INTER_LINEAR | flags, borderValue=0)
        covered = cv2.warpPerspective(ones, H, (w, h), flags=cv2.INTER_NEAREST | flags, borderValue=0)
        mean_b = box(warped)
        var_b = np.maximum(box(warped * warped) - mean_b * mean_b, 0)
        zncc = (box(gray_a * warped) - mean_a * mean_b) / np.sqrt(var_a * var_b + 1e-10)
        zncc[box(covered) < 0.999] = -1.0
        volume[k] = zncc
    return volume, np.sqrt(var_a)


def sgm_aggregate(cost: np.ndarray) -> np.ndarray:
    """Sum over 4 paths (left, right, up, down) of the semi-global aggregation of cost (D, H, W)."""
    total = np.zeros_like(cost)
    for axis in (2, 1):
        for order in (range(cost.shape[axis]), range(cost.shape[axis] - 1, -1, -1)):
            previous = None
            for i in order:
                c = cost[:, :, i] if axis == 2 else cost[:, i, :]
                if previous is None:
                    current = c.copy()
                else:
                    low = previous.min(0, keepdims=True)
                    shifted = np.full_like(previous, np.inf)
                    shifted[1:] = previous[:-1]
                    shifted[:-1] = np.minimum(shifted[:-1], previous[1:])
                    current = c + np.minimum(np.minimum(previous, shifted + SGM_P1), low + SGM_P2) - low
                (total[:, :, i] if axis == 2 else total[:, i, :])[...] += current
                previous = current
    return total


def best_planes(aggregated: np.ndarray, depths: np.ndarray, exclude: int = 2):
    """Per pixel: the depth of the lowest aggregated cost with a parabolic refinement in inverse depth, that
    cost and the lowest cost outside +-exclude planes of it."""
    count = len(depths)
    k = np.argmin(aggregated, 0)
    pick = lambda index: np.take_along_axis(aggregated, index[None], 0)[0]  # noqa: E731
    best, before, after = pick(k), pick(np.clip(k - 1, 0, count - 1)), pick(np.clip(k + 1, 0, count - 1))
    curvature = before - 2 * best + after
    inner = (curvature > 1e-6) & (k > 0) & (k < count - 1)
    offset = np.where(inner, 0.5 * (before - after) / np.where(inner, curvature, 1.0), 0.0).clip(-0.5, 0.5)
    inverse = 1.0 / depths
    depth = 1.0 / (inverse[k] + offset * (inverse[1] - inverse[0]))
    far_from_best = np.abs(np.arange(count)[:, None, None] - k[None]) > exclude
    second = np.where(far_from_best, aggregated, np.inf).min(0)
    return depth, best, second


def gray(image: np.ndarray) -> np.ndarray:
    u8 = (np.clip(image[..., :3], 0, 1) * 255).astype(np.uint8)
    return cv2.cvtColor(u8, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


class PlaneSweepMatcher:
    """tasks.match_pair's `match_views` interface; needs the scene's sparse points for the depth range."""

    def __init__(self, uniqueness: float = 0.05, min_zncc: float = 0.3) -> None:
        self.uniqueness, self.min_zncc = uniqueness, min_zncc

    def _depth_map(self, scene, a: int, b: int):
        """a's depth (H, W) against b and whether each pixel's depth can be trusted (H, W) bool."""
        cam_a, cam_b = scene.cameras[a], scene.cameras[b]
        depths = plane_depths(cam_a, cam_b, scene.points)
        volume, std = zncc_volume(gray(scene.image(a)), gray(scene.image(b)), cam_a, cam_b, depths)
        cost = 1.0 - volume
        cost[:, std <= MIN_STD] = 1.0
        depth, best, second = best_planes(sgm_aggregate(cost), depths)
        trusted = (second - best > self.uniqueness * np.abs(best)) & (std > MIN_STD) & (volume.max(0) > self.min_zncc)
        return depth, trusted

    def match_views(self, scene, a: int, b: int):
        if scene.points is None or len(scene.points) == 0:
            raise SystemExit("plane sweep: the scene has no sparse points to take the depth range from")
        maps = {a: self._depth_map(scene, a, b), b: self._depth_map(scene, b, a)}
        warps = {}
        for i, j in ((a, b), (b, a)):
            cam = scene.cameras[i]
            gx, gy = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
            uv = np.stack([gx.ravel(), gy.ravel()], 1)
            warps[i] = (project_depths(cam, scene.cameras[j], maps[i][0].ravel(), uv)
                        .reshape(cam.height, cam.width, 2).astype(np.float32), uv.reshape(cam.height, cam.width, 2))
        out = []
        for i, j in ((a, b), (b, a)):
            warp, grid = warps[i]
            back = cv2.remap(warps[j][0], warp[..., 0] - 0.5, warp[..., 1] - 0.5, cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=-1e6)
            error = np.linalg.norm(back - grid, axis=-1)
            cam_j = scene.cameras[j]
            inside = (warp[..., 0] >= 0) & (warp[..., 1] >= 0) & (warp[..., 0] <= cam_j.width) & (warp[..., 1] <= cam_j.height)
            confidence = np.where(maps[i][1] & inside & np.isfinite(error), np.exp(-error ** 2), 0.0)
            out.append((warp, confidence.astype(np.float32)))
        return out[0], out[1]
