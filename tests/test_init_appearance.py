"""The init's colours and footprints (or opacities) from the training views (edgs/init/appearance.py)."""
import numpy as np
import pytest
import torch

from edgs.gaussians import Gaussians, sh0_to_rgb
from edgs.init.appearance import (Observations, alpha_boost, balance_appearance, colour_spread, layer_boost, observe,
                                  refine_colours)
from edgs.init.config import InitConfig
from edgs.scene.cameras import Camera, look_at


class Views:
    """The two things balance_appearance reads of a scene: cameras and image(v)."""

    def __init__(self, cameras, images):
        self.cameras, self.images = cameras, images

    def image(self, v):
        return self.images[v]


def cameras_facing_plane(count: int, size: int = 48) -> list:
    """`count` pinhole cameras 6 units in front of the plane z = 0, side by side along x, looking along +z."""
    cams = []
    for i in range(count):
        eye = np.array([0.3 * (i - (count - 1) / 2), 0.0, -6.0])
        cams.append(Camera(f"c{i}", size, size, 60.0, 60.0, size / 2, size / 2,
                           look_at(eye, eye + np.array([0.0, 0.0, 6.0]), up=(0.0, -1.0, 0.0))))
    return cams


def grid_gaussians(z: float, spacing: float, sigma: float, opacity: float, rgb, half: float = 1.5) -> Gaussians:
    xs = np.arange(-half, half + 1e-9, spacing)
    gx, gy = np.meshgrid(xs, xs)
    means = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], 1)
    colours = torch.tensor(rgb, dtype=torch.float32).expand(len(means), 3)
    return Gaussians.create(torch.from_numpy(means).float(), colours, torch.full((len(means),), sigma), opacity)


def test_layer_boost_is_the_layer_count_to_the_target_and_alpha_boost_its_mean():
    # log(1 - 0.99) / log(1 - a): a = 0.9 -> 2, a = 0.5 -> 6.64 (clipped to 4), a = 0.999 -> 0.67 (-> 1), a = 0 -> 4
    np.testing.assert_allclose(layer_boost(np.array([0.9, 0.5, 0.999, 0.0, 0.99]), 0.99, 4.0), [2, 4, 1, 4, 1],
                               rtol=1e-6)
    np.testing.assert_allclose(layer_boost(np.array([0.75]), 0.9375, 8.0), [2.0], rtol=1e-6)  # 1 - 0.25^2
    obs = Observations(np.zeros((3, 3)), np.array([3, 1, 0]), np.array([2.0 + 2.0 + 4.0, 1.0, 0.0]))
    np.testing.assert_allclose(alpha_boost(obs), [8 / 3, 1.0, 1.0])


def test_observe_sees_the_front_layer_and_not_what_it_hides():
    cams = cameras_facing_plane(3)
    images = [np.full((48, 48, 3), 0.2 * (i + 1), np.float32) for i in range(3)]
    front = grid_gaussians(0.0, 0.1, 0.1, 0.99, [0.9, 0.1, 0.1], half=1.0)
    back = grid_gaussians(1.0, 0.25, 0.05, 0.99, [0.1, 0.9, 0.1], half=0.5)  # hidden behind `front` in every view
    both = Gaussians.cat([front, back])
    obs = observe(both, cams, images)
    n_front = len(front)
    inner = np.abs(front.means[:, :2].numpy()).max(1) < 0.6  # inside every view, away from the layer's edge
    assert (obs.count[:n_front][inner] == 3).all()
    assert (obs.count[n_front:] == 0).all()
    np.testing.assert_allclose(obs.colour_sum[:n_front][inner] / 3, 0.4, atol=1e-6)  # mean of 0.2, 0.4, 0.6


def test_balance_gives_the_views_mean_colour_and_widens_or_raises_a_sparse_layer():
    cams = cameras_facing_plane(3)
    # a colour that differs per view (a surface whose look depends on the view): the mean is 0.5
    images = [np.full((48, 48, 3), c, np.float32) for c in (0.3, 0.5, 0.7)]
    # one Gaussian seen alone, 10 px wide: its centre's alpha is ~ its opacity 0.9
    single = Gaussians.create(torch.zeros(1, 3), torch.tensor([[0.1, 0.2, 0.9]]), torch.tensor([10 * 6.0 / 60.0]), 0.9)
    scene = Views(cams, images)
    plain = InitConfig(colour_refine_passes=0)  # the refinement has its own test
    scaled, stats = balance_appearance(single, scene, [0, 1, 2], plain)  # default: alpha_boost "scale"
    np.testing.assert_allclose(sh0_to_rgb(scaled.sh0[0, 0]).numpy(), [0.5, 0.5, 0.5], atol=1e-5)
    # e = log(0.01) / log(1 - 0.9 * exp(-d^2 / 200)), d <= 0.71 px -> e in [2.0, 2.021]
    grown = torch.exp(2 * (scaled.log_scales - single.log_scales))[0]  # area ratio, every axis alike
    assert 2.0 <= float(grown.min()) <= float(grown.max()) <= 2.021
    torch.testing.assert_close(scaled.opacity_logits, single.opacity_logits)
    assert stats == {"views": 3, "recoloured": 1, "boosted": 1, "colour_floaters": 0, "median_observations": 3.0}
    out, _ = balance_appearance(single, scene, [0, 1, 2], InitConfig(alpha_boost="opacity", colour_refine_passes=0))
    opacity = float(torch.sigmoid(out.opacity_logits[0]))  # o -> 1 - 0.1^e
    assert 1 - 0.1 ** 2.0 <= opacity <= 1 - 0.1 ** 2.021
    torch.testing.assert_close(out.log_scales, single.log_scales)
    off, _ = balance_appearance(single, scene, [0, 1, 2], InitConfig(alpha_target=None, colour_refine_passes=0))
    torch.testing.assert_close(off.opacity_logits, single.opacity_logits)


def test_a_gaussian_seen_once_keeps_its_reference_colour():
    cams = cameras_facing_plane(2)
    images = [np.full((48, 48, 3), 0.5, np.float32) for _ in range(2)]
    g = Gaussians.create(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[0.1, 0.2, 0.3]]), torch.tensor([0.5]), 0.9)
    out, stats = balance_appearance(g, Views(cams, images), [0], InitConfig())
    np.testing.assert_allclose(sh0_to_rgb(out.sh0[0, 0]).numpy(), [0.1, 0.2, 0.3], atol=1e-6)
    assert stats["recoloured"] == 0


def test_colour_spread_is_the_standard_deviation_and_drops_floaters():
    cams = cameras_facing_plane(2)
    colours = np.array([[0.1, 0.2, 0.3], [0.9, 0.4, 0.5], [0.5, 0.6, 0.1]])
    obs = Observations(colours.copy(), np.array([1, 1, 1]), np.zeros(3), colours ** 2)
    obs.colour_sum[0] += colours[1]
    obs.colour_sq_sum[0] += colours[1] ** 2
    obs.count[0] = 2
    np.testing.assert_allclose(colour_spread(obs), [np.std(colours[:2], 0).mean(), 0.0, 0.0], rtol=1e-12)
    # one Gaussian that the two views show as 0.1 and 0.9 (std 0.4), one they show as 0.45 and 0.55 (0.05)
    g = Gaussians.create(torch.tensor([[-0.8, 0.0, 0.0], [0.8, 0.0, 0.0]]), torch.full((2, 3), 0.5),
                         torch.tensor([0.05, 0.05]), 0.9)
    images = [np.zeros((48, 48, 3), np.float32) for _ in range(2)]
    images[0][:, :24], images[1][:, :24] = 0.1, 0.9  # x < 0 is the left half of the image
    images[0][:, 24:], images[1][:, 24:] = 0.45, 0.55
    out, stats = balance_appearance(g, Views(cams, images), [0, 1], InitConfig(colour_refine_passes=0))
    assert stats["colour_floaters"] == 1 and len(out) == 1
    np.testing.assert_allclose(out.means.numpy(), [[0.8, 0.0, 0.0]])
    kept, stats = balance_appearance(g, Views(cams, images), [0, 1], InitConfig(colour_refine_passes=0,
                                                                                max_colour_spread=None))
    assert stats["colour_floaters"] == 0 and len(kept) == 2


@pytest.mark.parametrize("background,expected", [(None, 0.9), ((1.0, 1.0, 1.0), 0.4), ((0.0, 0.0, 0.0), 0.9)])
def test_refine_moves_the_colour_by_the_residual_of_the_render(background, expected):
    # one Gaussian of opacity 0.5, 10 px wide, colour 0.6 on images of 0.6: at its centre the render is
    # 0.5 * 0.6 + 0.5 * background (to 0.25 %), so the residual is 0.3 (black) or -0.2 (white)
    cams = cameras_facing_plane(3)
    images = [np.full((48, 48, 3), 0.6, np.float32) for _ in range(3)]
    g = Gaussians.create(torch.zeros(1, 3), torch.full((1, 3), 0.6), torch.tensor([10 * 6.0 / 60.0]), 0.5)
    out = refine_colours(g, cams, images, background)
    np.testing.assert_allclose(sh0_to_rgb(out.sh0[0, 0]).numpy(), expected, atol=2e-3)
    bright = refine_colours(g, cams, [np.full((48, 48, 3), 0.9, np.float32)] * 3)  # 0.6 + 0.9 - 0.3 -> clipped
    np.testing.assert_allclose(sh0_to_rgb(bright.sh0[0, 0]).numpy(), 1.0, atol=1e-6)
    once = refine_colours(g, cams[:1], images[:1])  # seen by one view: unchanged
    torch.testing.assert_close(once.sh0, g.sh0)


@pytest.mark.parametrize("field,value", [("colour_views", -1), ("alpha_target", 1.0), ("alpha_max_boost", 0.5),
                                         ("alpha_boost", "both"), ("max_colour_spread", 0.0),
                                         ("colour_refine_passes", -1)])
def test_bad_settings_are_refused(field, value):
    from edgs.errors import EdgsError

    with pytest.raises(EdgsError, match=field):
        InitConfig(**{field: value}).validate()
