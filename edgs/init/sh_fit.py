"""Real spherical harmonics (3DGS / gsplat basis and constants) and the per-point SH fit.

SH_C0 (the DC constant) lives with the Gaussians (edgs/gaussians.py); the constants of the higher bands
live here, next to the only basis that uses them.

Convention (the trainer's): colour(dir) = sum_k coef_k * Y_k(dir) + 0.5, with dir the unit
vector from the camera centre to the Gaussian, k = 0..(degree+1)^2 - 1 in the 3DGS order.
"""
from __future__ import annotations

import numpy as np
import torch

from edgs.gaussians import SH_C0

SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
SH_C3 = (
    -0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
    -0.4570457994644658, 1.445305721320277, -0.5900435899266435,
)


def sh_basis(dirs: np.ndarray, degree: int = 3) -> np.ndarray:
    """Real SH basis (..., (degree+1)^2) at unit directions (..., 3), 3DGS order and signs."""
    dirs = np.asarray(dirs, np.float64)
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    out = [np.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        out += [
            SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz, SH_C2[4] * (xx - yy),
        ]
    if degree >= 3:
        out += [
            SH_C3[0] * y * (3 * xx - yy),
            SH_C3[1] * xy * z,
            SH_C3[2] * y * (4 * zz - xx - yy),
            SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
            SH_C3[4] * x * (4 * zz - xx - yy),
            SH_C3[5] * z * (xx - yy),
            SH_C3[6] * x * (xx - 3 * yy),
        ]
    return np.stack(out, axis=-1)


def min_norm_lstsq(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Batched minimum-norm least squares X = pinv(A) B for A (N, n, k), B (N, n, c)."""
    At = torch.from_numpy(np.ascontiguousarray(A, np.float64))
    Bt = torch.from_numpy(np.ascontiguousarray(B, np.float64))
    return (torch.linalg.pinv(At, rtol=1e-10) @ Bt).numpy()


def fit_sh(
    dirs: np.ndarray,
    colors: np.ndarray,
    mask: np.ndarray | None = None,
    degree: int = 3,
    dc: np.ndarray | None = None,
) -> np.ndarray:
    """Least-squares SH coefficients of N points from V colour observations each.

    Args:
        dirs: (N, V, 3) unit viewing directions (camera centre -> point).
        colors: (N, V, 3) observed RGB in [0, 1].
        mask: (N, V) bool, which observations exist (None = all). Masked rows are
            zeroed, which leaves the minimum-norm solution of the others unchanged.
        degree: SH degree (K = (degree+1)^2 coefficients).
        dc: None -> solve all K coefficients: H = pinv(Y) (O - 0.5), exact when the
            n >= K observations determine them, the minimum-norm least-squares solution
            otherwise. (N, 3) -> the DC coefficient is fixed to it and only the K - 1
            higher ones are fitted (min-norm) to O - 0.5 - Y_0 dc.
    Returns:
        (N, K, 3) coefficients, index 0 = DC.
    """
    Y = sh_basis(dirs, degree)  # (N, V, K)
    target = np.asarray(colors, np.float64) - 0.5
    if mask is not None:
        m = np.asarray(mask, bool)[..., None]
        Y = Y * m
        target = target * m
    if dc is None:
        return min_norm_lstsq(Y, target)
    dc = np.asarray(dc, np.float64)
    residual = target - Y[..., :1] * dc[:, None, :]
    rest = min_norm_lstsq(Y[..., 1:], residual)
    return np.concatenate([dc[:, None, :], rest], axis=1)


def eval_sh(coefs: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Colour (..., 3) = sum_k coef_k Y_k(dir) + 0.5 (unclamped) for coefs (N, K, 3), dirs (N, ..., 3)."""
    degree = int(round(np.sqrt(coefs.shape[-2]))) - 1
    Y = sh_basis(dirs, degree)
    return np.einsum("n...k,nkc->n...c", Y, coefs) + 0.5
