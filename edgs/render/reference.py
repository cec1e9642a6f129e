"""Slow pure-torch reference rasteriser (test oracle and last-resort fallback).

Projection and spherical harmonics are gsplat 1.5.3's private pure-torch functions
(`gsplat.cuda._torch_impl`, called, not copied); compositing is a dense per-tile
front-to-back alpha blend written with differentiable torch ops, so autograd gives
the gradients and float64 works. Memory and time are O(pixels x Gaussians per tile):
use it on small scenes only (<= ~5k Gaussians at <= ~160x120).
"""
from __future__ import annotations

import math

import torch

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
TRANSMITTANCE_MIN = 1e-4
TILE_SIZE = 16


def _torch_impl():
    try:
        from gsplat.cuda import _torch_impl
    except ImportError as exc:  # pragma: no cover - gsplat is a test dependency
        raise ImportError("backend='reference' needs gsplat==1.5.3 (pip install gsplat==1.5.3 packaging)") from exc
    return _torch_impl


def compute_radii(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    depths: torch.Tensor,
    opacities: torch.Tensor,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    radius_clip: float,
) -> torch.Tensor:
    """gsplat 1.5.3's (CUDA) culling and opacity-aware radii, [C, N, 2] int32.

    opacities: [C, N] effective opacities (after the antialiasing compensation).
    The extent is min(3.33, sqrt(2 ln(255 o))) standard deviations of the blurred 2D
    covariance, ceil'ed per axis; 0 marks a culled Gaussian.
    """
    with torch.no_grad():
        a, b, c = conics.unbind(-1)
        det = a * c - b * b
        safe_det = torch.where(det > 0, det, torch.ones_like(det))
        var_x = c / safe_det  # conic = inverse 2D covariance, so the covariance is its inverse
        var_y = a / safe_det
        extend = torch.clamp(torch.sqrt(2.0 * torch.log(torch.clamp(opacities, min=ALPHA_MIN) / ALPHA_MIN)), max=3.33)
        rx = torch.ceil(extend * torch.sqrt(var_x.clamp(min=0)))
        ry = torch.ceil(extend * torch.sqrt(var_y.clamp(min=0)))
        valid = (det > 0) & (depths >= near_plane) & (depths <= far_plane) & (opacities >= ALPHA_MIN)
        valid &= ~((rx <= radius_clip) & (ry <= radius_clip))
        mx, my = means2d[..., 0], means2d[..., 1]
        valid &= (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height)
        radii = torch.stack([rx, ry], dim=-1)
        radii = torch.where(valid[..., None], radii, torch.zeros_like(radii))
        return radii.to(torch.int32)


def project_reference(means, quats, scales, opacities, viewmats, Ks, width, height, eps2d, near_plane, far_plane,
                      radius_clip, antialiased):
    """Differentiable EWA projection. Returns radii [C,N,2] int32, means2d [C,N,2], depths [C,N],
    conics [C,N,3], opacities [C,N] (times the compensation in antialiased mode)."""
    impl = _torch_impl()
    covars, _ = impl._quat_scale_to_covar_preci(quats, scales, compute_covar=True, compute_preci=False)
    _, means2d, depths, conics, compensations = impl._fully_fused_projection(
        means, covars, viewmats, Ks, width, height, eps2d=eps2d, near_plane=near_plane, far_plane=far_plane,
        calc_compensations=antialiased,
    )
    opac = opacities[None, :].expand(viewmats.shape[0], -1)
    if antialiased:
        opac = opac * compensations
    radii = compute_radii(means2d, conics, depths, opac, width, height, near_plane, far_plane, radius_clip)
    return radii, means2d, depths, conics, opac


def sh_colors_reference(means, coeffs, viewmats, sh_degree, radii=None):
    """colour = max(SH(mean - camera centre) + 0.5, 0) for each camera, [C, N, 3].

    coeffs: [N, K, 3] or [C, N, K, 3]. radii (optional [C, N, 2]): invisible Gaussians get 0.
    """
    impl = _torch_impl()
    cam_centres = torch.linalg.inv(viewmats)[:, :3, 3]  # [C, 3]
    dirs = means[None, :, :] - cam_centres[:, None, :]
    if coeffs.dim() == 3:
        coeffs = coeffs[None].expand(viewmats.shape[0], -1, -1, -1)
    colors = torch.clamp_min(impl._spherical_harmonics(sh_degree, dirs, coeffs) + 0.5, 0.0)
    if radii is not None:
        colors = torch.where((radii > 0).all(-1)[..., None], colors, torch.zeros_like(colors))
    return colors


def composite_reference(means2d, conics, colors, opacities, depths, radii, width, height, backgrounds=None,
                        camera_ids=None, n_cameras=None):
    """Front-to-back alpha compositing, dense per 16x16 tile.

    Dense layout: means2d [C,N,2], conics [C,N,3], colors [C,N,D], opacities [C,N], depths [C,N],
    radii [C,N,2]. Packed layout: the same with a leading [nnz] and camera_ids [nnz].
    Returns render_colors [C,H,W,D], render_alphas [C,H,W,1].
    """
    if camera_ids is None:
        C = means2d.shape[0]
        per_camera = [(means2d[c], conics[c], colors[c], opacities[c], depths[c], radii[c]) for c in range(C)]
    else:
        C = int(n_cameras)
        per_camera = []
        for c in range(C):
            sel = camera_ids == c
            per_camera.append((means2d[sel], conics[sel], colors[sel], opacities[sel], depths[sel], radii[sel]))
    D = colors.shape[-1]
    dtype, device = means2d.dtype, means2d.device
    tiles_x, tiles_y = math.ceil(width / TILE_SIZE), math.ceil(height / TILE_SIZE)
    out_colors, out_alphas = [], []
    for c, (m2d, con, col, opa, dep, rad) in enumerate(per_camera):
        image = torch.zeros(height, width, D, dtype=dtype, device=device)
        alpha_image = torch.zeros(height, width, 1, dtype=dtype, device=device)
        visible = (rad > 0).all(-1)
        idx = torch.nonzero(visible).flatten()
        idx = idx[torch.argsort(dep[idx].detach(), stable=True)]
        rx, ry = rad[idx, 0].to(dtype), rad[idx, 1].to(dtype)
        mx, my = m2d[idx, 0].detach(), m2d[idx, 1].detach()
        # tile ranges as in gsplat's isect_tiles: [floor((m - r)/16), ceil((m + r)/16)) clamped
        tx0 = torch.clamp(torch.floor((mx - rx) / TILE_SIZE), 0, tiles_x)
        tx1 = torch.clamp(torch.ceil((mx + rx) / TILE_SIZE), 0, tiles_x)
        ty0 = torch.clamp(torch.floor((my - ry) / TILE_SIZE), 0, tiles_y)
        ty1 = torch.clamp(torch.ceil((my + ry) / TILE_SIZE), 0, tiles_y)
        rows, cols = [], []
        for ty in range(tiles_y):
            row_c, row_a = [], []
            for tx in range(tiles_x):
                x0, y0 = tx * TILE_SIZE, ty * TILE_SIZE
                x1, y1 = min(x0 + TILE_SIZE, width), min(y0 + TILE_SIZE, height)
                hit = (tx0 <= tx) & (tx < tx1) & (ty0 <= ty) & (ty < ty1)
                g = idx[hit]
                tile_c, tile_a = _composite_tile(m2d[g], con[g], col[g], opa[g], x0, x1, y0, y1, D, dtype, device)
                row_c.append(tile_c)
                row_a.append(tile_a)
            rows.append(torch.cat(row_c, dim=1))
            cols.append(torch.cat(row_a, dim=1))
        image = torch.cat(rows, dim=0)
        alpha_image = torch.cat(cols, dim=0)
        if backgrounds is not None:
            image = image + (1.0 - alpha_image) * backgrounds[c]
        out_colors.append(image)
        out_alphas.append(alpha_image)
    return torch.stack(out_colors), torch.stack(out_alphas)


def _composite_tile(m2d, con, col, opa, x0, x1, y0, y1, D, dtype, device):
    """One tile, Gaussians already in depth order. Returns colour [h,w,D] and alpha [h,w,1]."""
    h, w = y1 - y0, x1 - x0
    if m2d.shape[0] == 0:
        return torch.zeros(h, w, D, dtype=dtype, device=device), torch.zeros(h, w, 1, dtype=dtype, device=device)
    ys, xs = torch.meshgrid(
        torch.arange(y0, y1, dtype=dtype, device=device) + 0.5,
        torch.arange(x0, x1, dtype=dtype, device=device) + 0.5,
        indexing="ij",
    )
    px, py = xs.reshape(-1, 1), ys.reshape(-1, 1)  # [P, 1]
    dx = m2d[None, :, 0] - px  # [P, M]
    dy = m2d[None, :, 1] - py
    a, b, c = con[None, :, 0], con[None, :, 1], con[None, :, 2]
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp(opa[None, :] * torch.exp(-sigma), max=ALPHA_MAX)
    valid = (sigma >= 0) & (alpha >= ALPHA_MIN)
    alpha = torch.where(valid, alpha, torch.zeros_like(alpha))
    # a Gaussian is composited while the transmittance after it stays above 1e-4
    with torch.no_grad():
        after = torch.cumprod(1.0 - alpha, dim=1)
        keep = valid & (after > TRANSMITTANCE_MIN)
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    one_minus = 1.0 - alpha
    trans = torch.cumprod(torch.cat([torch.ones_like(one_minus[:, :1]), one_minus[:, :-1]], dim=1), dim=1)
    weights = alpha * trans  # [P, M]
    color = weights @ col  # [P, D]
    acc = weights.sum(dim=1, keepdim=True)
    return color.reshape(h, w, D), acc.reshape(h, w, 1)
