"""Init post-processing done by the harness: noise on positions / colours, duplication.

Paper Sec. 4.4 ("Robustness to noise"): additive N(0, sigma) noise, independently on the
coordinates or the colours of the initialised Gaussians. Supplement F ("denser COLMAP"):
the SfM points duplicated x10 / x50 with N(0, sigma) noise on the coordinates.

Position sigmas are given in normalised scene units (camera centres within radius 1, see
`edgs.scene.cameras.Normalization`) and converted to the Gaussians' world frame with
`world_per_unit` = 1 / normalization.scale. Colour sigmas apply to RGB in [0, 1] (the DC
colour), without clamping, so the injected noise has exactly the requested spread.
"""
from __future__ import annotations

import dataclasses

import torch

from edgs.gaussians import Gaussians, rgb_to_sh0, sh0_to_rgb


def add_noise(gaussians: Gaussians, sigma_means: float = 0.0, sigma_colors: float = 0.0,
              world_per_unit: float = 1.0, seed: int = 0) -> Gaussians:
    """A copy with N(0, sigma_means * world_per_unit) added to every coordinate of the means
    and N(0, sigma_colors) to every RGB channel of the DC colour."""
    gen = torch.Generator().manual_seed(int(seed))
    means, sh0 = gaussians.means, gaussians.sh0
    if sigma_means > 0:
        noise = torch.randn(means.shape, generator=gen, dtype=torch.float64) * (sigma_means * world_per_unit)
        means = (means.double() + noise).to(gaussians.means.dtype)
    if sigma_colors > 0:
        rgb = sh0_to_rgb(sh0.double())
        rgb = rgb + torch.randn(rgb.shape, generator=gen, dtype=torch.float64) * sigma_colors
        sh0 = rgb_to_sh0(rgb).to(gaussians.sh0.dtype)
    return dataclasses.replace(gaussians, means=means.contiguous(), sh0=sh0.contiguous())


def duplicate(gaussians: Gaussians, times: int, sigma_means: float = 0.0,
              world_per_unit: float = 1.0, seed: int = 0) -> Gaussians:
    """Every Gaussian repeated `times` times (copies adjacent), then position noise on all."""
    if times < 1:
        raise ValueError(f"duplicate: times must be >= 1, got {times}")
    index = torch.arange(len(gaussians)).repeat_interleave(times)
    out = gaussians.subset(index)
    if sigma_means > 0:
        out = add_noise(out, sigma_means=sigma_means, world_per_unit=world_per_unit, seed=seed)
    return out
