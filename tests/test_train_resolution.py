"""Coarse-to-fine training: the schedule's levels, area downscaling, and that a reduced camera sees the
scene where the full one does (its render matches the area-downscaled full render)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from edgs.scene.cameras import Camera
from edgs.train.resolution import LevelImages, ResolutionSchedule, downscale_image


def test_the_schedule_splits_its_fraction_evenly_between_the_coarse_levels():
    schedule = ResolutionSchedule(levels=(4, 2, 1), fraction=0.3)
    factors = [schedule.factor(step, 1000) for step in range(1000)]
    assert factors[:150] == [4] * 150 and factors[150:300] == [2] * 150 and set(factors[300:]) == {1}
    assert all(ResolutionSchedule().factor(s, 1000) == 1 for s in (0, 10, 999))  # off by default
    with pytest.raises(ValueError):
        ResolutionSchedule(levels=(4, 2))
    with pytest.raises(ValueError):
        ResolutionSchedule(fraction=1.0)


def test_area_downscaling_gives_block_means():
    image = torch.rand(8, 12, 3, dtype=torch.float64)
    small = downscale_image(image, 6, 4)
    blocks = image.reshape(4, 2, 6, 2, 3).mean(dim=(1, 3))
    torch.testing.assert_close(small, blocks)


def _camera(width=96, height=64):
    return Camera(name="c", width=width, height=height, fx=80.0, fy=80.0, cx=width / 2, cy=height / 2,
                  world_to_camera=np.eye(4))


def test_a_reduced_camera_renders_what_the_full_one_sees_downscaled():
    from edgs.gaussians import Gaussians
    from edgs.train.rendering import gaussians_to_params, render_image

    gen = torch.Generator().manual_seed(0)
    n = 2000
    means = torch.stack([(torch.rand(n, generator=gen) - 0.5) * 2.4, (torch.rand(n, generator=gen) - 0.5) * 1.6,
                         3.0 + torch.rand(n, generator=gen)], dim=1)
    gaussians = Gaussians.create(means, torch.rand(n, 3, generator=gen), torch.full((n,), 0.06), opacity=0.8,
                                 sh_degree=0)
    params = gaussians_to_params(gaussians, "cpu")
    camera = _camera()
    full = render_image(params, camera, 0, (0.0, 0.0, 0.0))
    levels = LevelImages([full], [camera])
    small_camera, target = levels.get(0, 2)
    assert (small_camera.width, small_camera.height) == (48, 32)
    small = render_image(params, small_camera, 0, (0.0, 0.0, 0.0))
    def psnr(image):
        return 10 * np.log10(1 / float(((image - target) ** 2).mean()))

    aligned = psnr(small)
    quarter = psnr(render_image(params, dataclasses.replace(small_camera, cx=small_camera.cx + 0.25,
                                                            cy=small_camera.cy + 0.25), 0, (0.0, 0.0, 0.0)))
    assert aligned > 28.0 and aligned > quarter + 2.0, (aligned, quarter)  # measured 29.5 vs 26.0 dB
    assert levels.get(0, 1)[1] is full
