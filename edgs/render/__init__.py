"""Differentiable Gaussian rasterisation: `rasterize` (gsplat 1.5.3 conventions) and a fused D-SSIM."""
from edgs import _env  # noqa: F401

from edgs.render.rasterize import rasterize
from edgs.render.ssim import dssim, fused_ssim

__all__ = ["rasterize", "fused_ssim", "dssim"]
