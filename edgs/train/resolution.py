"""Coarse-to-fine training: early steps render and compare at a reduced resolution.

A schedule maps the step to an integer downscale factor (e.g. 4 -> 2 -> 1): the first
`fraction` of the run is split evenly between the coarse levels, the rest is at full resolution.
The camera of a level is Camera.scaled(factor) (pixel-centre convention); its target image is the
full image averaged over each output pixel's footprint (area resampling), computed once per level.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class ResolutionSchedule:
    """levels: downscale factors from coarsest to finest, the last being 1 (full resolution);
    fraction: share of the run spent below full resolution (0 = off)."""

    levels: tuple[int, ...] = (4, 2, 1)
    fraction: float = 0.0

    def __post_init__(self):
        if not self.levels or self.levels[-1] != 1 or any(f < 1 for f in self.levels):
            raise ValueError(f"coarse-to-fine levels must be factors >= 1 ending at 1, got {self.levels}")
        if not 0.0 <= self.fraction < 1.0:
            raise ValueError(f"coarse-to-fine fraction must be in [0, 1), got {self.fraction}")

    @property
    def enabled(self) -> bool:
        return self.fraction > 0 and len(self.levels) > 1

    def factor(self, step: int, steps: int) -> int:
        """The downscale factor at `step` (0-based) of a run of `steps`."""
        if not self.enabled:
            return 1
        coarse = len(self.levels) - 1
        end = self.fraction * steps
        if step >= end:
            return 1
        return self.levels[min(int(step * coarse / end), coarse - 1)]


def downscale_image(image: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """(H, W, C) image -> (height, width, C) by area averaging (exact block means for integer factors)."""
    if image.shape[0] == height and image.shape[1] == width:
        return image
    chw = image.permute(2, 0, 1)[None]
    return F.interpolate(chw, size=(height, width), mode="area")[0].permute(1, 2, 0).contiguous()


class LevelImages:
    """Per-level targets of the training images, built on first use: images[view] at `factor`."""

    def __init__(self, images: list[torch.Tensor], cameras: list):
        self.images = images
        self.cameras = cameras
        self._cache: dict[tuple[int, int], tuple[object, torch.Tensor]] = {}

    def get(self, view: int, factor: int):
        """(camera, target image) of training view `view` at downscale `factor`."""
        if factor == 1:
            return self.cameras[view], self.images[view]
        key = (view, factor)
        if key not in self._cache:
            camera = self.cameras[view].scaled(factor)
            self._cache[key] = (camera, downscale_image(self.images[view], camera.width, camera.height))
        return self._cache[key]
