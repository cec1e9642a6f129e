"""Differentiable Gaussian rasterisation: `rasterize` (gsplat 1.5.3 conventions) and a fused D-SSIM."""
from edgs import _env  # noqa: F401

from edgs.render.rasterize import rasterize

__all__ = ["rasterize"]
