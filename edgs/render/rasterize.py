"""`rasterize`: gsplat-1.5.3-compatible differentiable 3D Gaussian splatting on CPU or CUDA.

Conventions (gsplat's): viewmats are world-to-camera 4x4 in OpenCV axes (x right, y down,
z forward), Ks 3x3 in pixels with pixel centres at +0.5, quats wxyz (normalised inside),
scales linear standard deviations, opacities in [0, 1] of shape [N].
"""
from __future__ import annotations

import math
import warnings
from typing import Literal

import torch
from torch import Tensor

from edgs.errors import EdgsError

TILE_SIZE = 16
RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    sh_degree: int | None = None,
    backgrounds: Tensor | None = None,
    render_mode: Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"] = "RGB",
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    packed: bool = False,
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    radius_clip: float = 0.0,
    backend: Literal["auto", "cpu", "gsplat", "reference"] = "auto",
    absgrad: bool = False,
    tile_size: int = TILE_SIZE,
    sh_rest: Tensor | None = None,
) -> tuple[Tensor, Tensor, dict]:
    """Render N Gaussians into C cameras.

    Args:
        means [N,3], quats [N,4] (wxyz), scales [N,3] (linear), opacities [N] (post-sigmoid).
        colors: [N,D] or [C,N,D] post-activation features when sh_degree is None, else SH
            coefficients [N,K,3] or [C,N,K,3] with (sh_degree+1)^2 <= K; colour =
            max(SH(mean - camera centre) + 0.5, 0).
        viewmats [C,4,4] world-to-camera, Ks [C,3,3] pixels; width, height in pixels.
        backgrounds: [C,D] colours behind the Gaussians (optional).
        render_mode: "RGB", "D" (sum of w z), "ED" (D / alpha), "RGB+D", "RGB+ED" (depth last).
        packed: info holds only visible (camera, Gaussian) pairs ([nnz, ...] + camera_ids, gaussian_ids).
        rasterize_mode: "antialiased" multiplies opacities by sqrt(det(S) / det(S + eps2d I)).
        backend: "cpu" (compiled CPU kernels), "gsplat" (CUDA), "reference" (slow torch), "auto".
        absgrad: also fill info["means2d"].absgrad (cpu/gsplat backends).
        sh_rest: SH bands 1.. [N,K-1,3] kept apart from colors = band 0 [N,1,3] (gsplat's sh0 / shN): the
            same render as colors=torch.cat([colors, sh_rest], 1); the cpu backend reads both in place.

    Returns:
        render_colors [C,H,W,X], render_alphas [C,H,W,1], info (gsplat's fields: radii [C,N,2]
        int32, means2d [C,N,2] (call .retain_grad() before backward for the strategies), depths,
        conics, opacities, width, height, n_cameras, tile_size, tile_width, tile_height,
        camera_ids / gaussian_ids in packed mode).
    """
    if render_mode not in RENDER_MODES:
        raise EdgsError(f"rasterize: unknown render_mode {render_mode!r}, expected one of {RENDER_MODES}")
    if rasterize_mode not in ("classic", "antialiased"):
        raise EdgsError(f"rasterize: unknown rasterize_mode {rasterize_mode!r}")
    backend = _choose_backend(backend, means)
    if sh_rest is not None:
        if sh_degree is None or colors.dim() != 3 or colors.shape[1] != 1 or sh_rest.dim() != 3:
            raise EdgsError(f"rasterize: sh_rest needs sh_degree, colors [N,1,3] and sh_rest [N,K-1,3], got "
                            f"colors {tuple(colors.shape)}, sh_rest {tuple(sh_rest.shape)}")
        if backend != "cpu":
            colors, sh_rest = torch.cat([colors, sh_rest], dim=1), None
    if backend == "gsplat":
        import gsplat

        return gsplat.rasterization(
            means, quats, scales, opacities, colors, viewmats, Ks, width, height,
            near_plane=near_plane, far_plane=far_plane, radius_clip=radius_clip, eps2d=eps2d,
            sh_degree=sh_degree, packed=packed, tile_size=tile_size, backgrounds=backgrounds,
            render_mode=render_mode, absgrad=absgrad, rasterize_mode=rasterize_mode,
        )
    all_bands = colors if sh_rest is None else torch.empty(  # the concatenation's shape (no memory), for the checks
        colors.shape[0], 1 + sh_rest.shape[1], 3, device="meta")
    _check_shapes(means, quats, scales, opacities, all_bands, viewmats, Ks, sh_degree, width, height, backgrounds)
    if sh_rest is not None and tuple(sh_rest.shape[::2]) != (means.shape[0], 3):
        raise EdgsError(f"rasterize: sh_rest must be [N,K-1,3] with N={means.shape[0]}, got {tuple(sh_rest.shape)}")
    if tile_size != TILE_SIZE:
        raise EdgsError(f"rasterize: backend {backend!r} supports tile_size={TILE_SIZE} only")
    width, height = int(width), int(height)
    C, N = viewmats.shape[0], means.shape[0]
    antialiased = rasterize_mode == "antialiased"

    if backend == "cpu":
        from edgs.render import cpu as impl
    else:
        from edgs.render import reference as impl  # noqa: F811
    # 1. projection (+ SH colours fused on the cpu backend)
    if backend == "cpu":
        radii, means2d, depths, conics, opac, sh_colors = impl.project(
            means, quats, scales, opacities, colors if sh_degree is not None else None, viewmats, Ks,
            width, height, eps2d, near_plane, far_plane, radius_clip, antialiased, sh_degree, sh_rest=sh_rest,
        )
    else:
        radii, means2d, depths, conics, opac = impl.project_reference(
            means, quats, scales, opacities, viewmats, Ks, width, height, eps2d, near_plane, far_plane,
            radius_clip, antialiased,
        )
        sh_colors = impl.sh_colors_reference(means, colors, viewmats, sh_degree, radii) if sh_degree is not None else None
    if sh_degree is not None:
        feats = sh_colors  # [C, N, 3]
    elif colors.dim() == 2:
        feats = colors[None].expand(C, -1, -1)
    else:
        feats = colors

    info: dict = {"camera_ids": None, "gaussian_ids": None}
    camera_ids = gaussian_ids = None
    if packed:
        camera_ids, gaussian_ids = torch.nonzero((radii > 0).all(-1), as_tuple=True)
        radii = radii[camera_ids, gaussian_ids]
        means2d = means2d[camera_ids, gaussian_ids]
        depths = depths[camera_ids, gaussian_ids]
        conics = conics[camera_ids, gaussian_ids]
        opac = opac[camera_ids, gaussian_ids]
        feats = feats[camera_ids, gaussian_ids]
        info.update(camera_ids=camera_ids, gaussian_ids=gaussian_ids)
    info.update(radii=radii, means2d=means2d, depths=depths, conics=conics, opacities=opac)

    # 2. channels to composite
    bgs = backgrounds
    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, depths[..., None]], dim=-1)
        if bgs is not None:
            bgs = torch.cat([bgs, torch.zeros_like(bgs[:, :1])], dim=-1)
    elif render_mode in ("D", "ED"):
        feats = depths[..., None]
        if bgs is not None:
            bgs = torch.zeros(C, 1, dtype=bgs.dtype, device=bgs.device)

    # 3. compositing
    if backend == "cpu":
        render_colors, render_alphas = impl.composite(
            means2d, conics, feats, opac, depths, radii, width, height, bgs, camera_ids, C, absgrad=absgrad
        )
    else:
        render_colors, render_alphas = impl.composite_reference(
            means2d, conics, feats, opac, depths, radii, width, height, bgs, camera_ids, C
        )
    if render_mode in ("ED", "RGB+ED"):
        render_colors = torch.cat(
            [render_colors[..., :-1], render_colors[..., -1:] / render_alphas.clamp(min=1e-10)], dim=-1
        )
    info.update(
        width=width, height=height, n_cameras=C, n_batches=1, tile_size=TILE_SIZE,
        tile_width=math.ceil(width / TILE_SIZE), tile_height=math.ceil(height / TILE_SIZE),
    )
    return render_colors, render_alphas, info


def _choose_backend(backend: str, means: Tensor) -> str:
    if backend not in ("auto", "cpu", "gsplat", "reference"):
        raise EdgsError(f"rasterize: unknown backend {backend!r}")
    if backend == "auto":
        if means.is_cuda and torch.cuda.is_available():
            return "gsplat"
        backend = "cpu"
    if backend == "gsplat" and not (means.is_cuda and torch.cuda.is_available()):
        raise EdgsError("rasterize: backend='gsplat' needs CUDA tensors and torch.cuda.is_available()")
    if backend == "cpu" and means.is_cuda:
        raise EdgsError("rasterize: backend='cpu' needs CPU tensors")
    if backend == "cpu":
        from edgs.render import cpu

        if not cpu.available():
            warnings.warn(f"edgs: CPU rasteriser kernels unavailable ({cpu.unavailable_reason()}); "
                          "falling back to the slow reference backend", RuntimeWarning, stacklevel=3)
            return "reference"
    return backend


def _check_shapes(means, quats, scales, opacities, colors, viewmats, Ks, sh_degree, width, height, backgrounds):
    N = means.shape[0] if means.dim() == 2 else -1
    if means.dim() != 2 or means.shape[1] != 3:
        raise EdgsError(f"rasterize: means must be [N,3], got {tuple(means.shape)}")
    if tuple(quats.shape) != (N, 4) or tuple(scales.shape) != (N, 3) or tuple(opacities.shape) != (N,):
        raise EdgsError(f"rasterize: expected quats [N,4], scales [N,3], opacities [N] with N={N}, got "
                        f"{tuple(quats.shape)}, {tuple(scales.shape)}, {tuple(opacities.shape)}")
    if viewmats.dim() != 3 or viewmats.shape[1:] != (4, 4) or Ks.shape != (viewmats.shape[0], 3, 3):
        raise EdgsError(f"rasterize: expected viewmats [C,4,4] and Ks [C,3,3], got {tuple(viewmats.shape)}, "
                        f"{tuple(Ks.shape)}")
    C = viewmats.shape[0]
    if C < 1 or int(width) < 1 or int(height) < 1:
        raise EdgsError(f"rasterize: need C >= 1 cameras and a positive image size, got C={C}, {width}x{height}")
    if sh_degree is None:
        ok = (colors.dim() == 2 and colors.shape[0] == N) or (colors.dim() == 3 and colors.shape[:2] == (C, N))
    else:
        K = (sh_degree + 1) ** 2
        ok = ((colors.dim() == 3 and colors.shape[0] == N) or (colors.dim() == 4 and colors.shape[:2] == (C, N)))
        ok = ok and colors.shape[-1] == 3 and colors.shape[-2] >= K and 0 <= sh_degree <= 3
    if not ok:
        raise EdgsError(f"rasterize: colors of shape {tuple(colors.shape)} do not fit sh_degree={sh_degree}, "
                        f"N={N}, C={C}")
    if backgrounds is not None and (backgrounds.dim() != 2 or backgrounds.shape[0] != C):
        raise EdgsError(f"rasterize: backgrounds must be [C,D], got {tuple(backgrounds.shape)}")
