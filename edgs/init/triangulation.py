"""Batched triangulation in pixel coordinates (pixel centre at +0.5, edgs cameras).

Each view contributes the two DLT rows  u * P[2] - P[0]  and  v * P[2] - P[1]  (P[2] is
the w row of the 3x4 projection K [R | t], whose value is the camera depth z). The
equations are conditioned before solving (Hartley): pixel coordinates are centred and
scaled per view, world coordinates are centred and scaled by the cameras involved, and
every row is scaled to unit norm. With the homogeneous coordinate fixed to 1, the least-squares point
solves the 3x3 normal equations, in closed form (Cramer's rule) by a numba kernel.
"""
from __future__ import annotations

import numba
import numpy as np


def _image_conditioning(camera_K: np.ndarray) -> np.ndarray:
    """3x3 T mapping pixels to roughly [-1, 1] (centre at the principal point, scale by focal)."""
    fx, fy, cx, cy = camera_K[0, 0], camera_K[1, 1], camera_K[0, 2], camera_K[1, 2]
    s = 1.0 / max(fx, fy)
    return np.array([[s, 0.0, -s * cx], [0.0, s, -s * cy], [0.0, 0.0, 1.0]])


def _world_conditioning(projections: np.ndarray) -> np.ndarray:
    """4x4 H with X_world = H X_cond, centred on the camera centres and scaled by their spread."""
    centres = []
    for P in projections:
        _, _, vt = np.linalg.svd(P)
        c = vt[-1]
        centres.append(c[:3] / c[3])
    centres = np.array(centres)
    mean = centres.mean(0)
    spread = float(np.linalg.norm(centres - mean, axis=1).max())
    if not np.isfinite(spread) or spread <= 0:
        spread = 1.0
    H = np.eye(4)
    H[:3, :3] *= spread
    H[:3, 3] = mean
    return H


def _conditioned(projections: np.ndarray, intrinsics: np.ndarray, uv: np.ndarray):
    """Conditioned projections (V, 3, 4), pixels (N, V, 2) and the world de-conditioning H."""
    H = _world_conditioning(projections)
    Ps, uvs = [], []
    for v in range(projections.shape[0]):
        T = _image_conditioning(intrinsics[v])
        Ps.append(T @ projections[v] @ H)
        uvs.append(uv[:, v] * T[0, 0] + T[:2, 2])
    return np.stack(Ps), np.stack(uvs, axis=1), H


def triangulate_views(
    projections: np.ndarray,
    intrinsics: np.ndarray,
    uv: np.ndarray,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Linear (DLT) triangulation of N points seen in V views.

    Solves the conditioned, row-normalised equations A [X, 1]^T = 0 in least squares
    (3x3 normal equations, closed form), then maps back to world coordinates.

    Args:
        projections: (V, 3, 4) pixel projection matrices K [R | t].
        intrinsics: (V, 3, 3) the K of each view (for conditioning only).
        uv: (N, V, 2) pixel coordinates (pixel centre at +0.5).
        weights: (N, V) 0/1 (or soft) view weights; None = all views. Points need
            two views with non-zero weight.
    Returns:
        (N, 3) float64 world points; NaN where the rays are (nearly) parallel.
    """
    projections = np.asarray(projections, np.float64)
    uv = np.asarray(uv, np.float64)
    Pc, uvc, H = _conditioned(projections, np.asarray(intrinsics, np.float64), uv)
    if weights is None:
        root_weights = np.ones(uv.shape[:2])
    else:
        root_weights = np.sqrt(np.asarray(weights, np.float64))
    return _solve_points(np.ascontiguousarray(Pc), np.ascontiguousarray(uvc), np.ascontiguousarray(root_weights), H)


@numba.njit(cache=True, error_model="numpy")  # numpy: x / 0 -> inf, no exception
def _solve_points(Pc, uvc, root_weights, H):
    """Per point: unit-norm rows u P[2] - P[0], v P[2] - P[1] (times the root weight), the 3x3 normal
    equations of [X, 1], solved by Cramer's rule; NaN where nearly singular. Pc (V, 3, 4), uvc (N, V, 2)
    conditioned; returns (N, 3) world points (H de-conditions)."""
    n, nv = uvc.shape[0], uvc.shape[1]
    out = np.empty((n, 3))
    row = np.empty(4)
    M = np.empty((4, 4))
    for i in range(n):
        M[:] = 0.0
        for v in range(nv):
            for r in range(2):
                norm2 = 0.0
                for c in range(4):
                    row[c] = uvc[i, v, r] * Pc[v, 2, c] - Pc[v, r, c]
                    norm2 += row[c] * row[c]
                scale = root_weights[i, v] / (np.sqrt(norm2) + 1e-300)
                for c in range(4):
                    row[c] *= scale
                for a in range(4):
                    for c in range(4):
                        M[a, c] += row[a] * row[c]
        # cofactors of the symmetric 3x3 A = M[:3, :3]; A^-1 = adj / det
        c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
        c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
        c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
        c11 = M[2, 2] * M[0, 0] - M[2, 0] * M[0, 2]
        c12 = M[2, 0] * M[0, 1] - M[2, 1] * M[0, 0]
        c22 = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
        b0, b1, b2 = -M[0, 3], -M[1, 3], -M[2, 3]
        x0 = (c00 * b0 + c01 * b1 + c02 * b2) / det
        x1 = (c01 * b0 + c11 * b1 + c12 * b2) / det
        x2 = (c02 * b0 + c12 * b1 + c22 * b2) / det
        trace = M[0, 0] + M[1, 1] + M[2, 2]
        if not (abs(det) > 1e-15 * trace ** 3) or not (np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)):
            out[i, 0] = out[i, 1] = out[i, 2] = np.nan
            continue
        for a in range(3):
            out[i, a] = H[a, 0] * x0 + H[a, 1] * x1 + H[a, 2] * x2 + H[a, 3]
    return out


def triangulate_pair(P_a, K_a, P_b, K_b, uv_a, uv_b) -> np.ndarray:
    """DLT triangulation of matched pixels (N, 2) in views a and b; (N, 3) world points."""
    uv = np.stack([np.asarray(uv_a, np.float64), np.asarray(uv_b, np.float64)], axis=1)
    return triangulate_views(np.stack([P_a, P_b]), np.stack([K_a, K_b]), uv)


def project(projection: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and w = camera depth (N,) of world points under a 3x4 pixel projection."""
    homo = points @ projection[:, :3].T + projection[:, 3]
    w = homo[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return homo[:, :2] / w[:, None], w


def reprojection_error(projection: np.ndarray, points: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Euclidean pixel distance (N,) between the projection of points and uv; inf behind the camera."""
    proj, w = project(projection, points)
    err = np.linalg.norm(proj - uv, axis=1)
    err[~(w > 0) | ~np.isfinite(err)] = np.inf
    return err


def in_front(projection: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) True where the point has positive depth in the camera (and is finite)."""
    _, w = project(projection, points)
    return np.isfinite(w) & (w > 0)


def refine_multiview(
    projections: np.ndarray,
    uv: np.ndarray,
    weights: np.ndarray,
    points: np.ndarray,
    iterations: int = 3,
) -> np.ndarray:
    """Gauss-Newton minimisation of the summed squared pixel reprojection error.

    Args:
        projections: (V, 3, 4); uv: (N, V, 2); weights: (N, V) 0/1 view masks;
        points: (N, 3) initial points (e.g. from `triangulate_views`).
    Returns:
        (N, 3) refined points; a point keeps its initial value if a step fails or
        makes its error larger.
    """
    x = np.array(points, np.float64, copy=True)
    nv = projections.shape[0]

    def cost(pts):
        total = np.zeros(len(pts))
        for v in range(nv):
            proj, w = project(projections[v], pts)
            r2 = ((proj - uv[:, v]) ** 2).sum(1)
            r2[~(w > 0)] = np.inf
            total += np.where(weights[:, v] > 0, r2 * weights[:, v], 0.0)
        return total

    current = cost(x)
    for _ in range(iterations):
        JtJ = np.zeros((len(x), 3, 3))
        Jtr = np.zeros((len(x), 3))
        for v in range(nv):
            P = projections[v]
            homo = x @ P[:, :3].T + P[:, 3]
            w = homo[:, 2:3]
            proj = homo[:, :2] / w
            r = proj - uv[:, v]  # (N, 2)
            # d(proj)/dX = (P[:2,:3] - proj * P[2,:3]) / w
            J = (P[None, :2, :3] - proj[:, :, None] * P[None, 2:3, :3]) / w[:, :, None]  # (N, 2, 3)
            wv = weights[:, v][:, None, None]
            JtJ += wv * np.einsum("nki,nkj->nij", J, J)
            Jtr += weights[:, v][:, None] * np.einsum("nki,nk->ni", J, r)
        JtJ += 1e-12 * np.trace(JtJ, axis1=1, axis2=2)[:, None, None] * np.eye(3)
        ok = np.all(np.isfinite(JtJ), axis=(1, 2)) & np.all(np.isfinite(Jtr), axis=1)
        step = np.zeros_like(x)
        if ok.any():
            step[ok] = np.linalg.solve(JtJ[ok], -Jtr[ok][:, :, None])[:, :, 0]
        candidate = x + step
        new = cost(candidate)
        better = ok & (new <= current)
        x[better] = candidate[better]
        current = np.where(better, new, current)
    return x


def fundamental_matrix(camera_a, camera_b) -> np.ndarray:
    """(3, 3) F with x_b^T F x_a = 0 for matching pixels (homogeneous, pixel-centre +0.5
    coordinates of edgs cameras): F = K_b^-T [t]_x R K_a^-1 for the relative pose
    (R, t) taking camera a's coordinates to camera b's."""
    rel = camera_b.world_to_camera @ np.linalg.inv(camera_a.world_to_camera)
    R, t = rel[:3, :3], rel[:3, 3]
    t_cross = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(camera_b.K).T @ t_cross @ R @ np.linalg.inv(camera_a.K)


def epipolar_distance(F: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """(N,) distance in pixels of uv_b (N, 2) from the epipolar line F [uv_a, 1] in image b
    (NaN where the line is degenerate or a coordinate is not finite)."""
    xa = np.concatenate([uv_a, np.ones((len(uv_a), 1))], axis=1)
    lines = xa @ F.T  # (N, 3): a u + b v + c = 0 in image b
    norm = np.hypot(lines[:, 0], lines[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.abs(lines[:, 0] * uv_b[:, 0] + lines[:, 1] * uv_b[:, 1] + lines[:, 2]) / norm
    return np.where(norm > 0, d, np.nan)
