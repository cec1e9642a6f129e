"""The per-splat rules shared by the matched and the point-cloud path: scale, DC colour and the SH fit."""
import dataclasses

import numpy as np
import pytest

from edgs.gaussians import rgb_to_sh0
from edgs.init.config import InitConfig
from edgs.init.sh_fit import fit_sh
from edgs.init.splats import dc_only, fit_sh_coefficients, pixel_scale


def test_pixel_scale_is_k_pixels_at_the_depth():
    depth = np.array([1.0, 2.5, 10.0])
    np.testing.assert_array_equal(pixel_scale(depth, 500.0, 2.0), 2.0 * depth / 500.0)
    # a splat of sigma = k * depth / f covers k pixels: its projected size is sigma * f / depth
    assert pixel_scale(4.0, 200.0, 3.0) * 200.0 / 4.0 == pytest.approx(3.0)


def test_dc_only_holds_the_colour_in_the_dc_and_nothing_else():
    colours = np.array([[0.0, 0.5, 1.0], [0.2, 0.4, 0.6]])
    sh = dc_only(colours)
    assert sh.shape == (2, 16, 3) and sh.dtype == np.float64
    np.testing.assert_array_equal(sh[:, 0], rgb_to_sh0(colours))
    assert np.all(sh[:, 1:] == 0)


@pytest.fixture
def observations():
    rng = np.random.default_rng(3)
    dirs = rng.normal(size=(50, 4, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    colours = rng.uniform(size=(50, 4, 3))
    observed = rng.uniform(size=(50, 4)) < 0.7
    observed[:, 0] = True
    return rgb_to_sh0(colours[:, 0]), dirs, colours, observed


def test_sh_rest_modes(observations):
    dc, dirs, colours, observed = observations
    residual = fit_sh_coefficients(dc, dirs, colours, observed, InitConfig(sh_rest_mode="residual"))
    paper = fit_sh_coefficients(dc, dirs, colours, observed, InitConfig(sh_rest_mode="paper"))
    full = fit_sh(dirs, colours, observed, 3)
    np.testing.assert_array_equal(residual, fit_sh(dirs, colours, observed, 3, dc=dc))
    np.testing.assert_array_equal(paper[:, 1:], full[:, 1:])  # the supplement: all bands by the pseudo-inverse,
    np.testing.assert_array_equal(paper[:, 0], dc)            # then index 0 from the splat's colour
    assert not np.allclose(paper[:, 1:], residual[:, 1:])
    free = dataclasses.replace(InitConfig(), dc_from_reference=False)
    np.testing.assert_array_equal(fit_sh_coefficients(dc, dirs, colours, observed, free), full)
    low = fit_sh_coefficients(dc, dirs, colours, observed, InitConfig(sh_degree=1))
    assert low.shape == (50, 4, 3)
