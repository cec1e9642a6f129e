"""OpenCV lens distortion of normalised image coordinates, in float64 numpy.

Used to render distorted synthetic cameras exactly (the loaders undistort real ones
through pycolmap, an independent implementation).
"""
from __future__ import annotations

import numpy as np

from edgs.errors import SceneError


def distort_normalized(x, y, model: str, coeffs):
    """Apply OpenCV distortion to normalised coordinates (x, y) = (X/Z, Y/Z).

    model "opencv": k1 k2 p1 p2 [k3 [k4 k5 k6]] (rational radial term as in OpenCV /
    COLMAP FULL_OPENCV); "fisheye": k1 k2 k3 k4 (equidistant, OpenCV fisheye).
    """
    c = np.zeros(8)
    c[: len(coeffs)] = coeffs
    if model == "opencv":
        k1, k2, p1, p2, k3, k4, k5, k6 = c
        r2 = x * x + y * y
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd
    if model == "fisheye":
        k1, k2, k3, k4 = c[:4]
        r = np.sqrt(x * x + y * y)
        theta = np.arctan(r)
        theta_d = theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)
        scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
        return x * scale, y * scale
    raise SceneError(f"unknown distortion model '{model}'")


def undistort_normalized(xd, yd, model: str, coeffs, iterations: int = 30):
    """Invert distort_normalized by Gauss-Newton with a numerical Jacobian (float64, to ~1e-12)."""
    x, y = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
    h = 1e-7
    for _ in range(iterations):
        fx, fy = distort_normalized(x, y, model, coeffs)
        ex, ey = fx - xd, fy - yd
        ax, ay = distort_normalized(x + h, y, model, coeffs)
        bx, by = distort_normalized(x, y + h, model, coeffs)
        j11, j21 = (ax - fx) / h, (ay - fy) / h
        j12, j22 = (bx - fx) / h, (by - fy) / h
        det = j11 * j22 - j12 * j21
        det = np.where(np.abs(det) > 1e-12, det, 1e-12)
        x = x - (j22 * ex - j12 * ey) / det
        y = y - (-j21 * ex + j11 * ey) / det
        if max(np.abs(ex).max(initial=0), np.abs(ey).max(initial=0)) < 1e-13:
            break
    return x, y
