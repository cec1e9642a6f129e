"""CPU backend: compiled C++ kernels (see csrc/) inside torch.autograd.Functions.

Two differentiable stages, as in gsplat, so that info["means2d"] is a real node of the
graph (its .grad is what densification strategies read):

1. `project`: means, quats, scales, opacities, SH -> radii, means2d, depths, conics,
   effective opacities, colours (EWA projection and SH evaluation fused in one kernel,
   hand-written backward).
2. `composite`: 16x16 tile binning (per-tile lists in depth order), front-to-back
   blending parallel over tiles, backward parallel over tiles into a per-intersection
   buffer then summed in a fixed order (deterministic, no atomics).

float32 and float64 are supported; memory is O(N C + intersections + pixels).
"""
from __future__ import annotations

import contextlib
import ctypes
import os

import torch

from edgs.render import _build

TILE_SIZE = 16
MAX_CHANNELS = 64  # as in csrc/raster.cpp
_P = ctypes.c_void_p
_I = ctypes.c_int
_L = ctypes.c_int64
_fns: dict = {}
OPTIONAL_KERNELS = ("project_split_fwd", "project_split_bwd", "features", "l1_grad_add_hwc")  # newer than some revisions benchmarked
WRITES_EVERY_ROW = 1  # edgs_features_v bit: the projection kernels write every row of their outputs


def available() -> bool:
    return _lib() is not None


def unavailable_reason() -> str:
    _lib()
    return _build.error() or ""


def _lib():
    lib = _build.load()
    if lib is not None and not _fns:
        _fns.update(bind(lib))
    return lib


def bind(lib: ctypes.CDLL) -> dict:
    """{(kernel name, "f32" | "f64"): ctypes function with its argument types} of a kernel library."""
    fns = {}
    for suffix, real in (("f32", ctypes.c_float), ("f64", ctypes.c_double)):
        proj_common = [_I, _I, _P, _P, _P, _P, _P, _I, _I, _L, _P, _P, _I, _I, real, real, real, real, _I, _I]
        signatures = {
            "project_fwd": (proj_common + [_P] * 6, None),
            "project_bwd": (proj_common + [_P] * 11, None),
            "project_split_fwd": (proj_common + [_P] * 6 + [_P, _I], None),
            "project_split_bwd": (proj_common + [_P] * 11 + [_P, _I, _P], None),
            "bin_count": ([_L, _L, _P, _P, _P, _P, _P, _P, _I, _I, _I, _I, _P, _P, _P], _L),
            "bin_fill": ([_L, _L, _P, _P, _P, _P, _P, _I, _I, _I, _I, _P, _P, _P, _P, _P], None),
            "raster_fwd": ([_I, _I, _I, _I] + [_P] * 8 + [_I] + [_P] * 4, None),
            "raster_bwd": ([_I, _I, _I, _I] + [_P] * 8 + [_I, _L] + [_P] * 4 + [_I] + [_P] * 6, None),
            "ssim_fwd": ([_I, _I, _I, _P, _P, _P, _P, _I], ctypes.c_double),
            "ssim_bwd": ([_I, _I, _I, _P, _P, _P, real, _P, _P, _I], None),
            "l1_grad_add_hwc": ([_I, _I, _I, _I, _P, _P, _P, real, _P, _I], None),
        }
        for name, (argtypes, restype) in signatures.items():
            if name in OPTIONAL_KERNELS and not hasattr(lib, f"edgs_{name}_{suffix}"):
                continue  # an earlier revision's library (A/B benchmarks): callers fall back
            f = lib[f"edgs_{name}_{suffix}"]
            f.argtypes, f.restype = argtypes, restype
            fns[(name, suffix)] = f
    fns["features"] = lib.edgs_features_v() if hasattr(lib, "edgs_features_v") else 0
    return fns


@contextlib.contextmanager
def use_library(path):
    """Run the block on the kernels of another compiled library (built by _build.build_library from
    sources with the same C interface: _build.abi_signature), e.g. an earlier revision's for an A/B
    benchmark in one process; the package's own kernels come back afterwards."""
    _lib()
    saved = dict(_fns)
    _fns.clear()
    _fns.update(bind(ctypes.CDLL(str(path))))
    try:
        yield
    finally:
        _fns.clear()
        _fns.update(saved)


def has_kernel(name: str, dtype: torch.dtype) -> bool:
    """Does the loaded kernel library have `name` (see OPTIONAL_KERNELS)?"""
    return _lib() is not None and (name, "f64" if dtype == torch.float64 else "f32") in _fns


def _alloc(writes_every_row: bool):
    """torch.empty where the loaded kernels write every row of a buffer (edgs_features_v), else torch.zeros."""
    _lib()
    return torch.empty if writes_every_row and _fns.get("features", 0) & WRITES_EVERY_ROW else torch.zeros


def kernel(name: str, dtype: torch.dtype):
    if _lib() is None:
        raise RuntimeError(f"edgs CPU kernels unavailable: {unavailable_reason()}")
    if dtype == torch.float32:
        return _fns[(name, "f32")]
    if dtype == torch.float64:
        return _fns[(name, "f64")]
    raise TypeError(f"edgs CPU kernels support float32 and float64, not {dtype}")


def ptr(t: torch.Tensor | None):
    return None if t is None else t.data_ptr()


def n_threads() -> int:
    """Kernel threads: $EDGS_NUM_THREADS if set, else torch.get_num_threads()."""
    env = os.environ.get("EDGS_NUM_THREADS")
    if env:
        return max(1, int(env))
    return max(1, torch.get_num_threads())


def _c(t: torch.Tensor, dtype) -> torch.Tensor:
    return t.detach().to(dtype).contiguous()


# ------------------------------------------------------------------------------------------
# projection + SH
# ------------------------------------------------------------------------------------------
class _Project(torch.autograd.Function):
    """sh: every SH band [N,K,3] or [C,N,K,3]; or with sh_rest [N,K_rest,3] the DC band sh [N,1,3] and the
    rest apart (gsplat's sh0 / shN parameters: no concatenation, gradients straight into both)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, sh, sh_rest, viewmats, Ks, settings):
        width, height, eps2d, near, far, radius_clip, antialiased, sh_degree = settings
        dtype = means.dtype
        N, C = means.shape[0], viewmats.shape[0]
        means_c, quats_c, scales_c, opac_c = (_c(t, dtype) for t in (means, quats, scales, opacities))
        view_c, Ks_c = _c(viewmats, dtype), _c(Ks, dtype)
        sh_c = _c(sh, dtype) if sh is not None else None
        rest_c = _c(sh_rest, dtype) if sh_rest is not None else None
        K = sh.shape[-2] if sh is not None else 0
        cam_stride = N * K * 3 if (sh is not None and sh.dim() == 4) else 0
        radii = _alloc(True)(C, N, 2, dtype=torch.int32)
        means2d = torch.empty(C, N, 2, dtype=dtype)
        depths = torch.empty(C, N, dtype=dtype)
        conics = torch.empty(C, N, 3, dtype=dtype)
        opac_eff = torch.empty(C, N, dtype=dtype)
        colors = torch.empty(C, N, 3, dtype=dtype) if sh is not None else None
        args = (N, C, ptr(means_c), ptr(quats_c), ptr(scales_c), ptr(opac_c), ptr(sh_c), K,
                sh_degree if sh is not None else 0, cam_stride, ptr(view_c), ptr(Ks_c), width, height, eps2d, near,
                far, radius_clip, int(antialiased), n_threads())
        outputs = (ptr(radii), ptr(means2d), ptr(depths), ptr(conics), ptr(opac_eff), ptr(colors))
        if N > 0 and rest_c is not None:
            kernel("project_split_fwd", dtype)(*args, *outputs, ptr(rest_c), rest_c.shape[1])
        elif N > 0:
            kernel("project_fwd", dtype)(*args, *outputs)
        else:
            means2d.zero_(), depths.zero_(), conics.zero_(), opac_eff.zero_()
        saved = [means_c, quats_c, scales_c, opac_c, view_c, Ks_c, radii]
        ctx.save_for_backward(*saved, *[t for t in (sh_c, rest_c) if t is not None])
        ctx.args = args
        ctx.has_sh, ctx.has_rest = sh is not None, rest_c is not None
        ctx.mark_non_differentiable(radii)
        if colors is None:
            colors = torch.zeros(C, N, 0, dtype=dtype)
        return radii, means2d, depths, conics, opac_eff, colors

    @staticmethod
    def backward(ctx, _v_radii, v_means2d, v_depths, v_conics, v_opac, v_colors):
        saved = ctx.saved_tensors
        means_c, quats_c, scales_c, opac_c, view_c, Ks_c, radii = saved[:7]
        sh_c = saved[7] if ctx.has_sh else None
        rest_c = saved[8] if ctx.has_rest else None
        dtype = means_c.dtype
        N = means_c.shape[0]
        C = view_c.shape[0]

        def grad(v, shape):
            return torch.zeros(shape, dtype=dtype) if v is None else v.to(dtype).contiguous()

        v_means2d = grad(v_means2d, (C, N, 2))
        v_depths = grad(v_depths, (C, N))
        v_conics = grad(v_conics, (C, N, 3))
        v_opac = grad(v_opac, (C, N))
        v_colors = grad(v_colors, (C, N, 3)) if ctx.has_sh else None
        alloc = _alloc(True)  # the kernel writes every row (no zero fill: ~60 floats per Gaussian)
        g_means = alloc(N, 3, dtype=dtype)
        g_quats = alloc(N, 4, dtype=dtype)
        g_scales = alloc(N, 3, dtype=dtype)
        g_opac = alloc(N, dtype=dtype)
        g_sh = alloc(sh_c.shape, dtype=dtype) if sh_c is not None else None
        g_rest = alloc(rest_c.shape, dtype=dtype) if rest_c is not None else None
        grads = (ptr(radii), ptr(v_means2d), ptr(v_depths), ptr(v_conics), ptr(v_opac), ptr(v_colors), ptr(g_means),
                 ptr(g_quats), ptr(g_scales), ptr(g_opac), ptr(g_sh))
        if N > 0 and rest_c is not None:
            kernel("project_split_bwd", dtype)(*ctx.args, *grads, ptr(rest_c), rest_c.shape[1], ptr(g_rest))
        elif N > 0:
            kernel("project_bwd", dtype)(*ctx.args, *grads)
        return g_means, g_quats, g_scales, g_opac, g_sh, g_rest, None, None, None


def project(means, quats, scales, opacities, sh, viewmats, Ks, width, height, eps2d, near_plane, far_plane,
            radius_clip, antialiased, sh_degree, sh_rest=None):
    """Fused projection (+ SH colours when sh is given). Shapes as in reference.project_reference; sh_rest:
    SH bands 1.. [N,K_rest,3] apart from sh = band 0 [N,1,3] (concatenated here when the loaded kernels
    predate the split entry point). Returns (radii, means2d, depths, conics, opacities, colors or None)."""
    if sh_rest is not None and not has_kernel("project_split_fwd", means.dtype):
        sh, sh_rest = torch.cat([sh, sh_rest], dim=1), None
    settings = (int(width), int(height), float(eps2d), float(near_plane), float(far_plane), float(radius_clip),
                bool(antialiased), int(sh_degree) if sh_degree is not None else 0)
    radii, means2d, depths, conics, opac, colors = _Project.apply(
        means, quats, scales, opacities, sh, sh_rest, viewmats, Ks, settings)
    return radii, means2d, depths, conics, opac, (colors if sh is not None else None)


# ------------------------------------------------------------------------------------------
# binning + compositing
# ------------------------------------------------------------------------------------------
def bin_tiles(means2d, radii, depths, camera_ids, C, N_dense, width, height, conics, opacities):
    """Per-tile lists of entries in depth order: (tile_offsets [C*T+1] int64, tile_list [n_isect] int32).

    An entry goes to the tiles of its radii box whose pixel centres its alpha >= 1/255 ellipse reaches."""
    dtype = means2d.dtype
    M = means2d.shape[0]
    tiles = ((width + TILE_SIZE - 1) // TILE_SIZE) * ((height + TILE_SIZE - 1) // TILE_SIZE)
    cam = camera_ids.to(torch.int32).contiguous() if camera_ids is not None else None
    order = torch.empty(max(M, 1), dtype=torch.int32)
    pos = torch.empty(M + 1, dtype=torch.int64)
    masks = torch.empty(max(M, 1), dtype=torch.int64)  # per-entry tile-hit bits (boxes of <= 64 tiles)
    total = kernel("bin_count", dtype)(M, N_dense, ptr(cam), ptr(means2d), ptr(radii), ptr(conics), ptr(opacities),
                                       ptr(depths), C, width, height, n_threads(), ptr(order), ptr(pos), ptr(masks))
    offsets = torch.empty(C * tiles + 1, dtype=torch.int64)
    tile_list = torch.empty(max(int(total), 1), dtype=torch.int32)
    kernel("bin_fill", dtype)(M, N_dense, ptr(cam), ptr(means2d), ptr(radii), ptr(conics), ptr(opacities), C, width,
                              height, n_threads(), ptr(order), ptr(pos), ptr(masks), ptr(offsets), ptr(tile_list))
    tile_list = tile_list[: int(total)]
    return offsets, tile_list


class _Composite(torch.autograd.Function):
    """Inputs keep their caller's shapes ([C,N,...] dense or [nnz,...] packed) so that
    absgrad can be attached to the very tensor the caller holds (info["means2d"])."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, backgrounds, depths, radii, camera_ids, geometry):
        C, N_dense, width, height, absgrad = geometry
        dtype = means2d.dtype
        D = colors.shape[-1]
        ctx.in_shapes = (means2d.shape, conics.shape, colors.shape, opacities.shape)
        m2d = _c(means2d, dtype).reshape(-1, 2)
        con = _c(conics, dtype).reshape(-1, 3)
        col = _c(colors, dtype).reshape(-1, D)
        opa = _c(opacities, dtype).reshape(-1)
        rad = radii.to(torch.int32).reshape(-1, 2).contiguous()
        dep = _c(depths, dtype).reshape(-1)
        bgs = _c(backgrounds, dtype) if backgrounds is not None else None
        offsets, tile_list = bin_tiles(m2d, rad, dep, camera_ids, C, N_dense, width, height, con, opa)
        out_colors = torch.empty(C, height, width, D, dtype=dtype)
        out_alphas = torch.empty(C, height, width, 1, dtype=dtype)
        trans = torch.empty(C, height, width, dtype=dtype)
        last = torch.empty(C, height, width, dtype=torch.int32)
        kernel("raster_fwd", dtype)(C, D, width, height, ptr(offsets), ptr(tile_list), ptr(m2d), ptr(con), ptr(col),
                                    ptr(opa), ptr(rad), ptr(bgs), n_threads(), ptr(out_colors), ptr(out_alphas),
                                    ptr(trans), ptr(last))
        ctx.save_for_backward(m2d, con, col, opa, rad, offsets, tile_list, trans, last,
                              *([bgs] if bgs is not None else []))
        ctx.geometry = geometry
        ctx.has_bg = bgs is not None
        ctx.means2d_input = means2d if absgrad else None
        return out_colors, out_alphas

    @staticmethod
    def backward(ctx, v_colors, v_alphas):
        saved = ctx.saved_tensors
        m2d, con, col, opa, rad, offsets, tile_list, trans, last = saved[:9]
        bgs = saved[9] if ctx.has_bg else None
        C, N_dense, width, height, absgrad = ctx.geometry
        dtype = m2d.dtype
        M, D = col.shape[0], col.shape[-1]
        if v_colors is None:
            v_colors = torch.zeros(C, height, width, D, dtype=dtype)
        v_colors = v_colors.to(dtype).contiguous()
        if v_alphas is None:
            v_alphas = torch.zeros(C, height, width, 1, dtype=dtype)
        v_alphas = v_alphas.to(dtype).contiguous()
        n_isect = tile_list.shape[0]
        stride = 6 + D + (2 if absgrad else 0)
        isect = torch.empty(max(n_isect * stride, 1), dtype=dtype)
        g_m2d = torch.zeros(M, 2, dtype=dtype)
        g_con = torch.zeros(M, 3, dtype=dtype)
        g_opa = torch.zeros(M, dtype=dtype)
        g_col = torch.zeros(M, D, dtype=dtype)
        g_abs = torch.zeros(M, 2, dtype=dtype) if absgrad else None
        kernel("raster_bwd", dtype)(C, D, width, height, ptr(offsets), ptr(tile_list), ptr(m2d), ptr(con), ptr(col),
                                    ptr(opa), ptr(rad), ptr(bgs), n_threads(), n_isect, ptr(v_colors),
                                    ptr(v_alphas), ptr(trans), ptr(last), int(absgrad), ptr(isect), ptr(g_m2d),
                                    ptr(g_con), ptr(g_opa), ptr(g_col), ptr(g_abs))
        g_bg = None
        if ctx.has_bg and ctx.needs_input_grad[4]:
            g_bg = (v_colors * trans[..., None]).sum(dim=(1, 2))
        if ctx.means2d_input is not None:
            ctx.means2d_input.absgrad = g_abs.reshape(ctx.in_shapes[0])
        s = ctx.in_shapes
        return (g_m2d.reshape(s[0]), g_con.reshape(s[1]), g_col.reshape(s[2]), g_opa.reshape(s[3]), g_bg,
                None, None, None, None)


def composite(means2d, conics, colors, opacities, depths, radii, width, height, backgrounds=None, camera_ids=None,
              n_cameras=None, absgrad=False):
    """Tile compositing. Dense inputs [C,N,...] or packed [nnz,...] with camera_ids.
    Returns render_colors [C,H,W,D], render_alphas [C,H,W,1]."""
    if camera_ids is None:
        C, N = means2d.shape[:2]
    else:
        C, N = int(n_cameras), 1
    geometry = (int(C), int(N), int(width), int(height), bool(absgrad))
    D = colors.shape[-1]
    if D <= MAX_CHANNELS:
        return _Composite.apply(means2d, conics, colors, opacities, backgrounds, depths.detach(), radii, camera_ids,
                                geometry)
    # the kernels keep per-tile buffers for at most MAX_CHANNELS channels: composite in chunks
    outs, alphas = [], None
    for start in range(0, D, MAX_CHANNELS):
        bg = backgrounds[..., start:start + MAX_CHANNELS] if backgrounds is not None else None
        c, a = _Composite.apply(means2d, conics, colors[..., start:start + MAX_CHANNELS], opacities, bg,
                                depths.detach(), radii, camera_ids, geometry if start == 0 else geometry[:4] + (False,))
        outs.append(c)
        alphas = a if alphas is None else alphas
    return torch.cat(outs, dim=-1), alphas
