"""SH basis constants and the least-squares SH fit."""
import numpy as np

from edgs.init.sh_fit import eval_sh, fit_sh, sh_basis


def _dirs(n, rng):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def test_basis_is_orthonormal_on_the_sphere():
    # Lebedev-free check: Monte-Carlo with many samples, 4 pi * mean(Y_i Y_j) ~ delta_ij
    rng = np.random.default_rng(0)
    Y = sh_basis(_dirs(400_000, rng), 3)
    gram = 4 * np.pi * (Y.T @ Y) / len(Y)
    assert np.abs(gram - np.eye(16)).max() < 0.02


def test_basis_matches_published_3dgs_formulas():
    x, y, z = 0.3, -0.5, np.sqrt(1 - 0.34)
    Y = sh_basis(np.array([x, y, z]), 3)
    assert np.isclose(Y[0], 0.5 * np.sqrt(1 / np.pi))
    assert np.isclose(Y[1], -np.sqrt(3 / (4 * np.pi)) * y)
    assert np.isclose(Y[2], np.sqrt(3 / (4 * np.pi)) * z)
    assert np.isclose(Y[3], -np.sqrt(3 / (4 * np.pi)) * x)
    assert np.isclose(Y[6], 0.25 * np.sqrt(5 / np.pi) * (2 * z * z - x * x - y * y))
    assert np.isclose(Y[8], 0.25 * np.sqrt(15 / np.pi) * (x * x - y * y))
    assert np.isclose(Y[12], 0.25 * np.sqrt(7 / np.pi) * z * (2 * z * z - 3 * x * x - 3 * y * y))
    assert np.isclose(Y[15], -0.25 * np.sqrt(35 / (2 * np.pi)) * x * (x * x - 3 * y * y))


def test_fit_recovers_known_coefficients_with_16_or_more_views():
    rng = np.random.default_rng(1)
    n_pts = 50
    for n_views in (16, 24):
        H = rng.normal(0, 0.3, (n_pts, 16, 3))
        dirs = _dirs(n_pts * n_views, rng).reshape(n_pts, n_views, 3)
        colors = eval_sh(H, dirs)
        np.testing.assert_allclose(fit_sh(dirs, colors), H, atol=1e-8)


def test_fit_is_minimum_norm_least_squares_below_16_views():
    rng = np.random.default_rng(2)
    n_pts, n_views = 30, 5
    dirs = _dirs(n_pts * n_views, rng).reshape(n_pts, n_views, 3)
    colors = rng.uniform(0, 1, (n_pts, n_views, 3))
    H = fit_sh(dirs, colors)
    for i in range(n_pts):
        Y = sh_basis(dirs[i], 3)
        ref = np.linalg.lstsq(Y, colors[i] - 0.5, rcond=None)[0]  # numpy's min-norm solution
        np.testing.assert_allclose(H[i], ref, atol=1e-9)
        np.testing.assert_allclose(Y @ H[i] + 0.5, colors[i], atol=1e-9)  # interpolates


def test_masked_observations_are_ignored_and_dc_can_be_fixed():
    rng = np.random.default_rng(3)
    n_pts = 20
    dirs = _dirs(n_pts * 4, rng).reshape(n_pts, 4, 3)
    colors = rng.uniform(0, 1, (n_pts, 4, 3))
    mask = np.ones((n_pts, 4), bool)
    mask[:, 3] = False
    np.testing.assert_allclose(fit_sh(dirs, colors, mask), fit_sh(dirs[:, :3], colors[:, :3]), atol=1e-9)
    dc = rng.normal(0, 1, (n_pts, 3))
    H = fit_sh(dirs[:, :3], colors[:, :3], dc=dc)
    np.testing.assert_allclose(H[:, 0], dc)
    for i in range(n_pts):
        Y = sh_basis(dirs[i, :3], 3)
        ref = np.linalg.lstsq(Y[:, 1:], colors[i, :3] - 0.5 - Y[:, :1] * dc[i], rcond=None)[0]
        np.testing.assert_allclose(H[i, 1:], ref, atol=1e-9)


def test_basis_agrees_with_the_renderer():
    import pytest
    import torch

    try:
        from edgs.render.reference import sh_colors_reference
    except ImportError as exc:  # renderer not built
        pytest.skip(f"renderer not available: {exc}")
    rng = np.random.default_rng(4)
    means = rng.normal(size=(64, 3))
    coefs = rng.normal(0, 0.2, (64, 16, 3))
    w2c = np.eye(4)
    w2c[:3, 3] = [0.3, -0.2, 4.0]
    centre = -w2c[:3, 3]
    dirs = means - centre
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ours = np.maximum(eval_sh(coefs, dirs), 0.0)
    theirs = sh_colors_reference(torch.from_numpy(means), torch.from_numpy(coefs), torch.from_numpy(w2c)[None], 3)[0]
    np.testing.assert_allclose(ours, theirs.numpy(), atol=1e-6)
