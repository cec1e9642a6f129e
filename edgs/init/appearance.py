"""The init's colours and footprints from what the training views see of it (not in the paper).

Each reference gives its splats the colour of one pixel (Sec. 3.5), so a surface whose look changes between
views (dtu_scan24's roofs: grey in the references, white from the side) starts in one view's colour, and a
thinly sampled surface (weak texture, hole samples) lets the background show through. After the union, the
init is rendered (expected depth and alpha) into up to `colour_views` training views; a Gaussian is observed
in a view when its centre projects into the image no more than 1 % behind the rendered depth there. Then

* DC colour = the mean colour the views show at its centre (bilinear) where >= 2 views see it (else its
  reference pixel's): the constant colour that fits those views best;
* its footprint grows e times in area, e = log(1 - alpha_target) / log(1 - alpha) of the rendered alpha at
  its centre, clipped to [1, alpha_max_boost] in each view that sees it and averaged over them (one
  suffices): where the init renders less opaque than alpha_target, as many more neighbours then overlap it
  as reach alpha_target (`alpha_boost = "opacity"`: its opacity o becomes 1 - (1 - o)^e instead, as opaque
  as e layers of it);
* Gaussians whose observed colours spread more than `max_colour_spread` (standard deviation, mean over RGB)
  are dropped: a point that shows one colour in some views and another in the rest is a floater in front
  of what those views see (dtu_scan24: 2.1k of 80k Gaussians, among them splats that the side views see in
  front of the black backdrop and the top views on the white table);
* `colour_refine_passes` times, the init is rendered (colour and depth) into the same views and every
  observed Gaussian's DC moves by the mean residual (image - render) at its centre, clipped to [0, 1]: the
  rendered colour blends each splat with its neighbours and the background, and this corrects the blend
  towards the images (a Jacobi step on the training views' colours at the centres).

A Lambertian surface with exact points loses a little: its reference pixel is right for every view, and the
views' colours at a point a fraction of a pixel off vary on fine texture (the generated scene of
tests/test_init_pipeline.py holds the DC error against its unseen test views below 0.025 where the
reference pixels give ~0.004). The refinement trades more of it: the DC then stands for what renders right
with the splats' present opacities (brighter where the init is see-through; there the DC error leaves that
bound while the held-out views' PSNR rises, the test's measured 11.22 -> 11.34 dB), and the optimiser moves both on.

Entry point: `balance_appearance(gaussians, scene, views, config, background) -> (Gaussians, stats)`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from edgs.gaussians import Gaussians, rgb_to_sh0, sh0_to_rgb

DEPTH_TOLERANCE = 0.01  # an observation's centre may lie this share of the rendered depth behind it
MIN_OBSERVATIONS = 2


@dataclass
class Observations:
    """Per Gaussian (N,): colour_sum (N, 3) of the images at its observations, count, boost_sum = the
    sum over them of min(log(1 - alpha_target) / log(1 - rendered alpha), max_boost), each at least 1, and
    colour_sq_sum (N, 3) of the squared colours."""

    colour_sum: np.ndarray
    count: np.ndarray
    boost_sum: np.ndarray
    colour_sq_sum: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.colour_sq_sum is None:
            self.colour_sq_sum = np.zeros_like(self.colour_sum)


def render_view(gaussians: Gaussians, camera, render_mode: str = "ED", background=None) -> np.ndarray:
    """(H, W, C) render of `gaussians` in `camera` at SH degree 0 (`render_mode` as rasterize's, plus alpha
    as the last channel), composited onto `background` ((3,) RGB or None = black) for the colour modes."""
    from edgs.render import rasterize
    from edgs.train.rendering import camera_tensors

    g = gaussians
    viewmats, Ks = camera_tensors([camera], g.means.device)
    bg = None if background is None or render_mode == "ED" else torch.as_tensor(
        np.asarray(background, np.float32).reshape(1, 3), device=g.means.device)
    with torch.no_grad():
        out, alpha, _ = rasterize(g.means, g.quats, torch.exp(g.log_scales), torch.sigmoid(g.opacity_logits), g.sh0,
                                  viewmats, Ks, camera.width, camera.height, sh_degree=0, render_mode=render_mode,
                                  sh_rest=g.shN, backgrounds=bg)
    return torch.cat([out[0], alpha[0]], -1).cpu().numpy()


def depth_and_alpha(gaussians: Gaussians, camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) expected camera depth (alpha-normalised) and (H, W) alpha of `gaussians` in `camera`."""
    out = render_view(gaussians, camera, "ED")
    return out[..., 0], out[..., 1]


def seen_centres(means: np.ndarray, camera, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (K,) of the centres `means` (N, 3) that `camera` observes (inside the image, at most
    DEPTH_TOLERANCE behind the rendered `depth` (H, W) there) and their (K, 2) pixel coordinates."""
    from edgs.init.triangulation import project

    uv, z = project(camera.projection, means)
    with np.errstate(invalid="ignore"):
        x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
        inside = (z > 0) & (x >= 0) & (y >= 0) & (x < camera.width) & (y < camera.height)
    idx = np.flatnonzero(inside)
    xi, yi = x[idx].astype(np.int64), y[idx].astype(np.int64)
    idx = idx[z[idx] <= (1 + DEPTH_TOLERANCE) * depth[yi, xi]]
    return idx, uv[idx]


def observe(gaussians: Gaussians, cameras: list, images: list[np.ndarray], alpha_target: float | None = 0.99,
            max_boost: float = 4.0) -> Observations:
    """The observations of every Gaussian's centre in `cameras` with (H, W, 3) `images` (module docstring);
    boost_sum stays 0 when alpha_target is None."""
    from edgs.init.pixels import sample_image

    means = gaussians.means.detach().cpu().numpy().astype(np.float64)
    n = len(means)
    obs = Observations(np.zeros((n, 3)), np.zeros(n, np.int64), np.zeros(n))
    for camera, image in zip(cameras, images):
        depth, alpha = depth_and_alpha(gaussians, camera)
        idx, uv = seen_centres(means, camera, depth)
        colour = sample_image(image[..., :3], uv).astype(np.float64)
        obs.colour_sum[idx] += colour
        obs.colour_sq_sum[idx] += colour * colour
        obs.count[idx] += 1
        if alpha_target is not None:
            xi, yi = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
            obs.boost_sum[idx] += layer_boost(alpha[yi, xi], alpha_target, max_boost)
    return obs


def refine_colours(gaussians: Gaussians, cameras: list, images: list[np.ndarray], background=None) -> Gaussians:
    """One pass of DC += the mean residual (image - render) at the centres over the views that observe
    them (>= MIN_OBSERVATIONS; module docstring), colours clipped to [0, 1]."""
    from edgs.init.pixels import sample_image

    means = gaussians.means.detach().cpu().numpy().astype(np.float64)
    residual, count = np.zeros((len(means), 3)), np.zeros(len(means), np.int64)
    for camera, image in zip(cameras, images):
        out = render_view(gaussians, camera, "RGB+ED", background)
        idx, uv = seen_centres(means, camera, out[..., 3])
        residual[idx] += sample_image(image[..., :3], uv) - sample_image(np.ascontiguousarray(out[..., :3]), uv)
        count[idx] += 1
    enough = torch.from_numpy(count >= MIN_OBSERVATIONS)
    colour = sh0_to_rgb(gaussians.sh0[:, 0].float())
    step = torch.from_numpy(residual / np.maximum(count, 1)[:, None]).float()
    colour[enough] = (colour[enough] + step[enough]).clamp(0, 1)
    g = gaussians
    return Gaussians(means=g.means, quats=g.quats, log_scales=g.log_scales, opacity_logits=g.opacity_logits,
                     sh0=rgb_to_sh0(colour)[:, None, :].contiguous(), shN=g.shN)


def layer_boost(alpha: np.ndarray, target: float, max_boost: float) -> np.ndarray:
    """log(1 - target) / log(1 - alpha), clipped to [1, max_boost]: how many times as many layers of what
    renders alpha would reach target (alpha 0 -> max_boost)."""
    with np.errstate(divide="ignore"):
        return np.clip(np.log1p(-target) / np.log1p(-np.clip(alpha, 0.0, 1.0 - 1e-6)), 1.0, max_boost)


def alpha_boost(obs: Observations) -> np.ndarray:
    """(N,) e >= 1: the mean layer_boost over a Gaussian's observations; 1 where no view sees it."""
    return np.where(obs.count > 0, obs.boost_sum / np.maximum(obs.count, 1), 1.0)


def colour_spread(obs: Observations) -> np.ndarray:
    """(N,) the standard deviation of a Gaussian's observed colours (per channel, averaged over RGB); 0 where
    fewer than MIN_OBSERVATIONS views see it."""
    n = np.maximum(obs.count, 1)[:, None]
    mean = obs.colour_sum / n
    spread = np.sqrt(np.maximum(obs.colour_sq_sum / n - mean * mean, 0.0)).mean(1)
    return np.where(obs.count >= MIN_OBSERVATIONS, spread, 0.0)


def boosted(g: Gaussians, boost: np.ndarray, mode: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(log_scales, opacity_logits) of `g` with the footprint ("scale": area x boost) or the opacity ("opacity":
    o -> 1 - (1 - o)^boost) raised by `boost` (N,) >= 1."""
    e = torch.from_numpy(boost).float()
    if mode == "scale":
        return g.log_scales + 0.5 * torch.log(e)[:, None], g.opacity_logits.clone()
    opacity = (1 - torch.sigmoid(-g.opacity_logits.float()) ** e).clamp(1e-4, 0.999)  # 1 - (1 - o)^e
    return g.log_scales.clone(), torch.log(opacity / (1 - opacity))


def balance_appearance(gaussians: Gaussians, scene, views: list[int], config, background=None
                       ) -> tuple[Gaussians, dict]:
    """The Gaussians with DC colours and scales (or opacities) from the training `views` (module docstring;
    config: InitConfig's alpha_target, alpha_max_boost, alpha_boost, max_colour_spread, colour_refine_passes;
    background: (3,) RGB the trainer composites onto, None = black), and stats."""
    cameras, images = [scene.cameras[v] for v in views], [scene.image(v) for v in views]
    obs = observe(gaussians, cameras, images, config.alpha_target, config.alpha_max_boost)
    consistent = np.ones(len(obs.count), bool)
    if config.max_colour_spread is not None:
        consistent = colour_spread(obs) <= config.max_colour_spread
    enough = obs.count >= MIN_OBSERVATIONS
    g = gaussians
    sh0 = g.sh0.clone()
    colour = torch.from_numpy(obs.colour_sum[enough] / obs.count[enough, None]).float()
    sh0[torch.from_numpy(enough)] = rgb_to_sh0(colour)[:, None, :]
    boost = alpha_boost(obs) if config.alpha_target else np.ones(len(enough))
    log_scales, opacity_logits = boosted(g, boost, config.alpha_boost) if config.alpha_target else (
        g.log_scales, g.opacity_logits)
    out = Gaussians(means=g.means, quats=g.quats, log_scales=log_scales, opacity_logits=opacity_logits,
                    sh0=sh0.contiguous(), shN=g.shN).subset(torch.from_numpy(consistent))
    for _ in range(config.colour_refine_passes):
        out = refine_colours(out, cameras, images, background)
    stats = {"views": len(views), "recoloured": int((enough & consistent).sum()),
             "boosted": int(((boost > 1.01) & consistent).sum()), "colour_floaters": int((~consistent).sum()),
             "median_observations": float(np.median(obs.count)) if len(obs.count) else 0.0}
    return out, stats
