"""Triangulation against exact synthetic correspondences and known answers."""
import numpy as np
import pytest

from edgs.init.triangulation import (
    epipolar_distance, fundamental_matrix, in_front, project, refine_multiview, reprojection_error, triangulate_pair, triangulate_views,
)
from edgs.scene.cameras import Camera


def _look_at(centre, target, name, f=300.0, w=320, h=240, cx=None, cy=None):
    centre, target = np.asarray(centre, float), np.asarray(target, float)
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    w2c = np.eye(4)
    w2c[:3, :3] = R
    w2c[:3, 3] = -R @ centre
    return Camera(name, w, h, f, f * 1.01, w / 2 + 7.3 if cx is None else cx, h / 2 - 4.1 if cy is None else cy, w2c)


def _cams(scale=1.0):
    a = _look_at(np.array([0.0, 0.0, -4.0]) * scale, [0, 0, 0], "a")
    b = _look_at(np.array([1.5, 0.3, -3.7]) * scale, [0, 0, 0], "b")
    c = _look_at(np.array([-1.2, -0.5, -3.8]) * scale, [0, 0, 0], "c")
    return a, b, c


@pytest.mark.parametrize("scale,offset", [(1.0, 0.0), (1000.0, 0.0), (1.0, 5e3)])
def test_dlt_exact_on_noise_free_correspondences(scale, offset):
    rng = np.random.default_rng(0)
    a, b, _ = _cams(scale)
    pts = (rng.uniform(-1, 1, (500, 3)) * scale)
    if offset:  # far from the origin: conditioning matters
        for cam in (a, b):
            cam.world_to_camera[:3, 3] -= cam.world_to_camera[:3, :3] @ np.full(3, offset)
        pts = pts + offset
    uva, _ = a.project(pts)
    uvb, _ = b.project(pts)
    X = triangulate_pair(a.projection, a.K, b.projection, b.K, uva, uvb)
    rel = np.linalg.norm(X - pts, axis=1) / np.linalg.norm(pts - a.center, axis=1)
    assert rel.max() < 1e-6


def test_multiview_dlt_exact_and_weights_select_views():
    rng = np.random.default_rng(1)
    cams = _cams()
    pts = rng.uniform(-1, 1, (200, 3))
    uv = np.stack([c.project(pts)[0] for c in cams], axis=1)
    P = np.stack([c.projection for c in cams])
    K = np.stack([c.K for c in cams])
    X = triangulate_views(P, K, uv)
    assert np.abs(X - pts).max() < 1e-6
    # corrupt view 2; with weight 0 on it the result is exact again
    uv_bad = uv.copy()
    uv_bad[:, 2] += 15.0
    w = np.ones((200, 3))
    w[:, 2] = 0
    assert np.abs(triangulate_views(P, K, uv_bad, w) - pts).max() < 1e-6
    assert np.abs(triangulate_views(P, K, uv_bad) - pts).max() > 1e-3


def test_dlt_under_noise_equals_a_per_point_least_squares_reference():
    """The batched solver (a numba kernel) against numpy lstsq on the same conditioned, unit-norm DLT rows
    of each point, with noisy pixels, soft weights, and rays made parallel (NaN)."""
    from edgs.init.triangulation import _conditioned

    rng = np.random.default_rng(3)
    cams = _cams()
    pts = rng.uniform(-1, 1, (60, 3))
    uv = np.stack([c.project(pts)[0] for c in cams], axis=1) + rng.normal(0, 2.0, (60, 3, 2))
    weights = rng.uniform(0.1, 1.0, (60, 3))
    P = np.stack([c.projection for c in cams])
    K = np.stack([c.K for c in cams])
    got = triangulate_views(P, K, uv, weights)
    Pc, uvc, H = _conditioned(P, K, uv)
    for i in range(len(pts)):
        rows = np.concatenate([uvc[i, v, :, None] * Pc[v, 2] - Pc[v, :2] for v in range(3)])
        rows /= np.linalg.norm(rows, axis=1, keepdims=True)
        rows *= np.sqrt(np.repeat(weights[i], 2))[:, None]
        x = np.linalg.lstsq(rows[:, :3], -rows[:, 3], rcond=None)[0]
        np.testing.assert_allclose(got[i], H[:3, :3] @ x + H[:3, 3], rtol=0, atol=1e-9)
    assert np.abs(got - pts).max() > 1e-3  # the noise moved the points: the comparison is not trivial
    same = np.stack([cams[0].project(pts)[0]] * 2, axis=1)  # one camera twice: parallel rays
    P2 = np.stack([cams[0].projection] * 2)
    assert np.isnan(triangulate_views(P2, np.stack([cams[0].K] * 2), same)).all()


def test_reprojection_error_known_answers():
    a, _, _ = _cams()
    pts = np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0]])
    uv, z = a.project(pts)
    shifted = uv + np.array([[3.0, 4.0], [0.0, -2.0]])
    np.testing.assert_allclose(reprojection_error(a.projection, pts, shifted), [5.0, 2.0], atol=1e-9)
    # independent: pixel = K (R X + t) / z by hand
    cam = a.world_to_camera[:3, :3] @ pts[0] + a.world_to_camera[:3, 3]
    by_hand = np.array([a.fx * cam[0] / cam[2] + a.cx, a.fy * cam[1] / cam[2] + a.cy])
    np.testing.assert_allclose(project(a.projection, pts[:1])[0][0], by_hand, atol=1e-9)
    np.testing.assert_allclose(project(a.projection, pts[:1])[1][0], cam[2], atol=1e-12)
    # a point behind the camera has infinite error even if its projection coincides
    behind = 2 * a.center - pts[:1]  # mirrored through the camera centre
    uv_b, _ = project(a.projection, behind)
    assert np.isinf(reprojection_error(a.projection, behind, uv_b))[0]


def test_points_behind_cameras_are_detected():
    a, b, _ = _cams()
    front = np.array([[0.0, 0.0, 0.0]])
    back = np.array([[0.0, 0.0, -8.0]])  # behind both cameras (they sit at z ~ -4, look +z)
    assert in_front(a.projection, front)[0] and in_front(b.projection, front)[0]
    assert not in_front(a.projection, back)[0] and not in_front(b.projection, back)[0]
    # pixels of a behind-camera point triangulate to that point, and in_front rejects it
    uva, _ = project(a.projection, back)
    uvb, _ = project(b.projection, back)
    X = triangulate_pair(a.projection, a.K, b.projection, b.K, uva, uvb)
    assert np.allclose(X, back, atol=1e-6)
    assert not in_front(a.projection, X)[0]


def test_multiview_refinement_reduces_reprojection_error_under_noise():
    rng = np.random.default_rng(2)
    cams = _cams()
    pts = rng.uniform(-1, 1, (300, 3))
    uv = np.stack([c.project(pts)[0] for c in cams], axis=1) + rng.normal(0, 0.5, (300, 3, 2))
    P = np.stack([c.projection for c in cams])
    K = np.stack([c.K for c in cams])
    w = np.ones((300, 3))
    X0 = triangulate_views(P, K, uv)
    X1 = refine_multiview(P, uv, w, X0)

    def sse(X):
        return sum(reprojection_error(P[v], X, uv[:, v]) ** 2 for v in range(3))

    assert np.all(sse(X1) <= sse(X0) + 1e-9)
    # Gauss-Newton converges to a stationary point: the gradient vanishes
    from scipy.optimize import minimize

    def sse_one(x, i):
        return sum(reprojection_error(P[v], x[None], uv[i:i + 1, v])[0] ** 2 for v in range(3))

    ref = np.array([minimize(sse_one, X0[i], args=(i,), method="Nelder-Mead",
                             options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 4000}).x for i in range(5)])
    assert np.abs(X1[:5] - ref).max() < 1e-5


def test_epipolar_distance_zero_for_true_matches_and_exact_for_displaced_ones():
    rng = np.random.default_rng(1)
    a, b, _ = _cams()
    pts = rng.uniform(-1, 1, (300, 3))
    uva, _ = a.project(pts)
    uvb, _ = b.project(pts)
    F = fundamental_matrix(a, b)
    assert np.abs(epipolar_distance(F, uva, uvb)).max() < 1e-6
    # move each match by a known amount perpendicular to its epipolar line (the line through
    # the true match and the epipole's image of a second point on the same ray)
    far, _ = b.project(a.center + 3.0 * (pts - a.center))
    along = (far - uvb) / np.linalg.norm(far - uvb, axis=1, keepdims=True)
    normal = np.stack([-along[:, 1], along[:, 0]], axis=1)
    shift = rng.uniform(0.1, 5.0, len(pts))
    d = epipolar_distance(F, uva, uvb + normal * shift[:, None])
    assert np.allclose(d, shift, atol=1e-6)
    # moving along the line leaves the distance at zero
    assert np.abs(epipolar_distance(F, uva, uvb + along * shift[:, None])).max() < 1e-6
