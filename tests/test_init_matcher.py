"""Dense matchers against the exact flow of generated views (ray-cast depth + true cameras)."""
import numpy as np
import pytest

from edgs.init.matchers.base import mask_outside, resize_match
from edgs.init.matchers.dis import DISMatcher
from edgs.init.matchers.pixelmap_dis import PixelmapDISMatcher, fill_holes, upscale_flow

from _init_helpers import true_flow, view_angle_degrees


@pytest.fixture(scope="module")
def pairs():
    from edgs.scene.synthetic import make_cameras, make_world

    world = make_world(0)
    cams = make_cameras(24, 256, 192, seed=0)
    chosen = []
    for i in range(len(cams)):
        for j in range(i + 1, len(cams)):
            if 10 <= view_angle_degrees(cams[i], cams[j]) <= 25 and len(chosen) < 2 and all(i != c[0] for c in chosen):
                chosen.append((i, j))
    out = []
    for i, j in chosen:
        rgb_a, depth_a = world.render(cams[i])
        rgb_b, depth_b = world.render(cams[j])
        gt, vis = true_flow(world, cams[i], cams[j], depth_a, depth_b)
        out.append((rgb_a, rgb_b, gt, vis, view_angle_degrees(cams[i], cams[j])))
    return out


@pytest.mark.parametrize("pixelmap_max_side", [None, 128])
def test_pixelmap_dis_accuracy_and_coverage(pairs, pixelmap_max_side):
    # 128: pixelmap on images halved, its flow scaled up; the full-size DIS refinement keeps the bounds
    matcher = PixelmapDISMatcher(pixelmap_max_side=pixelmap_max_side)
    assert len(pairs) == 2
    for rgb_a, rgb_b, gt, vis, angle in pairs:
        warp, conf = matcher.match(rgb_a, rgb_b)
        assert warp.shape == gt.shape and conf.shape == vis.shape
        assert conf.min() >= 0 and conf.max() <= 1
        epe = np.linalg.norm(warp - gt, axis=-1)
        confident = conf > 0.05  # InitConfig.tau_corr
        coverage = (confident & vis).sum() / vis.sum()
        median = np.median(epe[confident & vis])
        assert coverage >= 0.60, (angle, coverage)
        assert median <= 0.5, (angle, median)
        strict = conf > 0.5
        assert np.median(epe[strict & vis]) <= 0.3
        assert (epe[strict & vis] > 3).mean() < 0.02
        # occluded pixels are rarely confident
        assert (strict & ~vis).sum() / max(1, (~vis).sum()) < 0.05


def test_dis_accuracy_on_small_motion(pairs):
    # DIS alone: shift an image by a known sub-pixel amount (a small-baseline stand-in)
    import cv2

    rgb_a = pairs[0][0]
    h, w = rgb_a.shape[:2]
    shift = np.array([3.3, -2.2], np.float32)
    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    rgb_b = cv2.warpAffine(rgb_a, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    warp, conf = DISMatcher().match(rgb_a, rgb_b)
    gx, gy = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    gt = np.stack([gx + shift[0], gy + shift[1]], -1)
    interior = np.zeros((h, w), bool)
    interior[8:-8, 8:-8] = True
    epe = np.linalg.norm(warp - gt, axis=-1)
    ok = (conf > 0.5) & interior
    assert ok.sum() / interior.sum() > 0.8
    assert np.median(epe[ok]) < 0.2


def test_outside_matches_get_zero_confidence_and_resize_keeps_convention():
    warp = np.zeros((4, 6, 2), np.float32)
    warp[..., 0], warp[..., 1] = 3.0, 2.0
    warp[0, 0] = (-0.1, 1.0)
    warp[1, 1] = (6.5, 1.0)  # b is 6 px wide: beyond its right edge
    warp[2, 2] = (np.nan, 1.0)
    w, c = mask_outside(warp, np.ones((4, 6), np.float32), 6, 4)
    assert c[0, 0] == 0 and c[1, 1] == 0 and c[2, 2] == 0 and c[3, 3] == 1
    assert np.all(np.isfinite(w))
    # identity warp at half resolution maps to the identity at full resolution (pixel centres)
    h, wd = 8, 10
    gx, gy = np.meshgrid(np.arange(wd) + 0.5, np.arange(h) + 0.5)
    ident = np.stack([gx, gy], -1).astype(np.float32)
    big, _ = resize_match(ident, np.ones((h, wd), np.float32), (2 * wd, 2 * h), (wd, h), (2 * wd, 2 * h))
    GX, GY = np.meshgrid(np.arange(2 * wd) + 0.5, np.arange(2 * h) + 0.5)
    inner = (slice(1, -1), slice(1, -1))
    np.testing.assert_allclose(big[..., 0][inner], GX[inner], atol=1e-5)
    np.testing.assert_allclose(big[..., 1][inner], GY[inner], atol=1e-5)


def test_working_resolution_matches_are_mapped_back(pairs):
    rgb_a, rgb_b, gt, vis, _ = pairs[0]
    warp, conf = PixelmapDISMatcher(max_side=160).match(rgb_a, rgb_b)
    assert warp.shape == gt.shape
    ok = (conf > 0.5) & vis
    assert ok.sum() / vis.sum() > 0.4
    assert np.median(np.linalg.norm(warp - gt, axis=-1)[ok]) < 0.6  # ~1.6x coarser pixels


def test_fill_holes_fills_everything_smoothly():
    flow = np.ones((40, 50, 2), np.float32) * np.array([2.0, -1.0], np.float32)
    flow[10:30, 10:30] = np.nan
    out = fill_holes(flow)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, np.broadcast_to([2.0, -1.0], out.shape), atol=1e-4)


def test_upscale_flow_is_exact_for_an_affine_motion():
    # a working-grid flow of the affine map q = A p + t (pixel-centre coordinates) becomes, on a grid
    # s times finer, the flow of q = A p + s t: bilinear resampling reproduces it exactly inside
    h, w, s = 12, 16, 3
    A, t = np.array([[1.02, 0.03], [-0.01, 0.97]]), np.array([2.5, -1.25])
    def affine_flow(hh, ww, shift):
        gx, gy = np.meshgrid(np.arange(ww) + 0.5, np.arange(hh) + 0.5)
        p = np.stack([gx, gy], -1)
        return (p @ A.T + shift - p).astype(np.float32)
    up = upscale_flow(affine_flow(h, w, t), s * w, s * h)
    expected = affine_flow(s * h, s * w, s * t)
    inner = (slice(s, -s), slice(s, -s))
    np.testing.assert_allclose(up[inner], expected[inner], atol=1e-4)
    assert upscale_flow(expected, s * w, s * h) is expected


@pytest.mark.parametrize("field", ["match_max_side", "pixelmap_max_side"])
def test_working_sizes_below_pixelmaps_minimum_are_refused(field):
    from edgs.errors import EdgsError
    from edgs.init.config import InitConfig

    InitConfig(**{field: 32}).validate()
    with pytest.raises(EdgsError, match=field):
        InitConfig(**{field: 31}).validate()
