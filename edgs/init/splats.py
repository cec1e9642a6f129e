"""What each initial splat gets (paper Sec. 3.5 and the supplement's implementation details) and the union
of all references' splats into one set of Gaussians (Sec. 3.4, last paragraph).

* colour: the DC coefficient from a colour in [0, 1] (`edgs.gaussians.rgb_to_sh0`);
* spherical harmonics: a least-squares fit to the splat's colour observations (`fit_sh_coefficients`,
  shared by the matched and the point-cloud path so both follow `InitConfig.sh_rest_mode`);
* scale: isotropic, k pixels wide in the view it was seen from (`pixel_scale`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from edgs.gaussians import Gaussians, knn_scales, rgb_to_sh0
from edgs.init.config import InitConfig
from edgs.init.holes import HoleCandidates
from edgs.init.sh_fit import fit_sh

SH_COEFFICIENTS = 16  # SH degree 3, the layout of every initial splat


def pixel_scale(depth, focal_px, k: float):
    """Isotropic sigma (world units) of a splat k pixels wide: k * depth / focal_px.

    The paper sets each splat's initial scale "proportional to its distance from the reference camera"
    (supplement, implementation details); dividing by the focal length makes k a size in pixels of that
    view, whatever the image resolution. depth: camera depths (world units, any shape); focal_px: the
    focal length in pixels (scalar or broadcastable). Evaluated as (k * depth) / focal_px.
    """
    return k * depth / focal_px


def hole_scales(depth, candidates: HoleCandidates, kept: np.ndarray, config: InitConfig) -> np.ndarray:
    """Isotropic sigma (world units) of the kept hole samples at camera depths `depth` (F_kept,): the pixel
    rule 1 / sqrt(fill_holes) wider than a matched sample's, or inf (assemble's kNN cap alone) for those on
    flat colour (candidates.flat) when scale_knn is set."""
    scales = pixel_scale(depth, candidates.focal, config.scale_k) / np.sqrt(config.fill_holes)
    return np.where(candidates.flat[kept] & (config.scale_knn is not None), np.inf, scales)


def dc_only(colours: np.ndarray) -> np.ndarray:
    """(M, 16, 3) float64 SH coefficients: the DC of `colours` (M, 3) in [0, 1], higher bands zero."""
    sh = np.zeros((len(colours), SH_COEFFICIENTS, 3))
    sh[:, 0] = rgb_to_sh0(colours)
    return sh


def fits_sh(config: InitConfig) -> bool:
    """Whether the higher SH bands are fitted (else the splats keep DC only)."""
    return config.fit_sh and config.sh_degree > 0


def fit_sh_coefficients(dc: np.ndarray, dirs: np.ndarray, colours: np.ndarray, observed: np.ndarray,
                        config: InitConfig) -> np.ndarray:
    """(M, K, 3) SH coefficients, K = (sh_degree + 1)^2, of M splats from V colour observations each.

    dc (M, 3): the DC coefficient of the splat's own colour (reference pixel or point cloud);
    dirs (M, V, 3): unit viewing directions; colours (M, V, 3): observed RGB in [0, 1];
    observed (M, V) bool. With dc_from_reference, sh_rest_mode "residual" fits the higher bands to what
    the DC leaves unexplained, "paper" (the supplement) solves all K by the pseudo-inverse and then
    replaces index 0 by the DC. Without dc_from_reference the DC comes from the fit too.
    """
    if config.sh_rest_mode == "residual" and config.dc_from_reference:
        return fit_sh(dirs, colours, observed, config.sh_degree, dc=dc)
    coefficients = fit_sh(dirs, colours, observed, config.sh_degree)
    if config.dc_from_reference:
        coefficients[:, 0] = dc
    return coefficients


@dataclass
class ReferencePoints:
    """The splats one reference view contributes (all arrays over its M sampled pixels)."""

    reference: int
    points: np.ndarray          # (M, 3) world
    pixels: np.ndarray          # (M,) flat pixel indices in the reference
    colors: np.ndarray          # (M, 3) reference colour
    sh: np.ndarray              # (M, 16, 3) SH coefficients (index 0 = DC)
    scales: np.ndarray          # (M,) isotropic sigma, world units (inf: the kNN cap of assemble alone)
    neighbour_used: np.ndarray  # (M, J) bool: neighbours whose match produced the point
    stats: dict = field(default_factory=dict)
    holes: HoleCandidates | None = None  # unmatched samples waiting for `fill_holes`
    covered: np.ndarray | None = None  # (H*W,) bool pixels that passed with some neighbour (kept for the preview)

    def append(self, pixels, points, colors, scales) -> None:
        """Add DC-only points (no neighbour observation) for flat reference pixels."""
        self.points = np.concatenate([self.points, points])
        self.pixels = np.concatenate([self.pixels, pixels])
        self.colors = np.concatenate([self.colors, colors.astype(np.float32)])
        self.sh = np.concatenate([self.sh, dc_only(colors).astype(np.float32)])
        self.scales = np.concatenate([self.scales, scales.astype(np.float32)])
        unused = np.zeros((len(points), self.neighbour_used.shape[1]), bool)
        self.neighbour_used = np.concatenate([self.neighbour_used, unused])

    def keep(self, mask: np.ndarray) -> None:
        """Drop the points where mask (M,) is False."""
        for name in ("points", "pixels", "colors", "sh", "scales", "neighbour_used"):
            setattr(self, name, getattr(self, name)[mask])


def assemble(parts: list[ReferencePoints], config: InitConfig) -> Gaussians:
    """The union over references -> Gaussians (float32, SH degree 3, identity rotation, the configured
    opacity); with scale_knn, sigma = min(its pixel rule, scale_knn x RMS distance to 3 nearest points)
    (a part's inf scale: the kNN term alone, see pipeline.fill_holes)."""
    if not parts or sum(len(p.points) for p in parts) == 0:
        from edgs.errors import EdgsError

        raise EdgsError("init: no point passed the confidence and reprojection tests (check poses and images)")
    means = np.concatenate([p.points for p in parts])
    sh = np.concatenate([p.sh for p in parts])
    scales = np.concatenate([p.scales for p in parts])
    if config.scale_knn is not None:
        scales = np.minimum(scales, config.scale_knn * knn_scales(means))
    rgb = np.concatenate([p.colors for p in parts])
    sh = torch.from_numpy(sh.astype(np.float32, copy=False))
    g = Gaussians.create(torch.from_numpy(means), torch.from_numpy(rgb).float(), torch.from_numpy(scales).float(),
                         opacity=config.opacity, sh_degree=3, shN=sh[:, 1:])
    g.sh0 = sh[:, :1].contiguous()
    return g

