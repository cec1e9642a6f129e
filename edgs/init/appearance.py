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
  as e layers of it).

A Lambertian surface with exact points loses a little: its reference pixel is right for every view, and the
views' colours at a point a fraction of a pixel off vary on fine texture (the generated scene of
tests/test_init_pipeline.py holds the DC error against its unseen test views below 0.025 where the
reference pixels give ~0.004).

Entry point: `balance_appearance(gaussians, scene, views, config) -> (Gaussians, stats)`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from edgs.gaussians import Gaussians, rgb_to_sh0

DEPTH_TOLERANCE = 0.01  # an observation's centre may lie this share of the rendered depth behind it
MIN_OBSERVATIONS = 2


@dataclass
class Observations:
    """Per Gaussian (N,): colour_sum (N, 3) of the images at its observations, count, and boost_sum = the
    sum over them of min(log(1 - alpha_target) / log(1 - rendered alpha), max_boost), each at least 1."""

    colour_sum: np.ndarray
    count: np.ndarray
    boost_sum: np.ndarray


def depth_and_alpha(gaussians: Gaussians, camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) expected camera depth (alpha-normalised) and (H, W) alpha of `gaussians` in `camera`."""
    from edgs.render import rasterize
    from edgs.train.rendering import camera_tensors

    g = gaussians
    viewmats, Ks = camera_tensors([camera], g.means.device)
    with torch.no_grad():
        depth, alpha, _ = rasterize(g.means, g.quats, torch.exp(g.log_scales), torch.sigmoid(g.opacity_logits), g.sh0,
                                    viewmats, Ks, camera.width, camera.height, sh_degree=0, render_mode="ED",
                                    sh_rest=g.shN)
    return depth[0, ..., 0].cpu().numpy(), alpha[0, ..., 0].cpu().numpy()


def observe(gaussians: Gaussians, cameras: list, images: list[np.ndarray], alpha_target: float | None = 0.99,
            max_boost: float = 4.0) -> Observations:
    """The observations of every Gaussian's centre in `cameras` with (H, W, 3) `images` (module docstring);
    boost_sum stays 0 when alpha_target is None."""
    from edgs.init.pixels import sample_image
    from edgs.init.triangulation import project

    means = gaussians.means.detach().cpu().numpy().astype(np.float64)
    n = len(means)
    obs = Observations(np.zeros((n, 3)), np.zeros(n, np.int64), np.zeros(n))
    for camera, image in zip(cameras, images):
        depth, alpha = depth_and_alpha(gaussians, camera)
        uv, z = project(camera.projection, means)
        with np.errstate(invalid="ignore"):
            x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            inside = (z > 0) & (x >= 0) & (y >= 0) & (x < camera.width) & (y < camera.height)
        idx = np.flatnonzero(inside)
        xi, yi = x[idx].astype(np.int64), y[idx].astype(np.int64)
        seen = z[idx] <= (1 + DEPTH_TOLERANCE) * depth[yi, xi]
        idx, xi, yi = idx[seen], xi[seen], yi[seen]
        obs.colour_sum[idx] += sample_image(image[..., :3], uv[idx])
        obs.count[idx] += 1
        if alpha_target is not None:
            obs.boost_sum[idx] += layer_boost(alpha[yi, xi], alpha_target, max_boost)
    return obs


def layer_boost(alpha: np.ndarray, target: float, max_boost: float) -> np.ndarray:
    """log(1 - target) / log(1 - alpha), clipped to [1, max_boost]: how many times as many layers of what
    renders alpha would reach target (alpha 0 -> max_boost)."""
    with np.errstate(divide="ignore"):
        return np.clip(np.log1p(-target) / np.log1p(-np.clip(alpha, 0.0, 1.0 - 1e-6)), 1.0, max_boost)


def alpha_boost(obs: Observations) -> np.ndarray:
    """(N,) e >= 1: the mean layer_boost over a Gaussian's observations; 1 where no view sees it."""
    return np.where(obs.count > 0, obs.boost_sum / np.maximum(obs.count, 1), 1.0)


def balance_appearance(gaussians: Gaussians, scene, views: list[int], config) -> tuple[Gaussians, dict]:
    """The Gaussians with DC colours and scales (or opacities) from the training `views` (module docstring;
    config: InitConfig's alpha_target, alpha_max_boost, alpha_boost) and stats."""
    obs = observe(gaussians, [scene.cameras[v] for v in views], [scene.image(v) for v in views],
                  config.alpha_target, config.alpha_max_boost)
    enough = obs.count >= MIN_OBSERVATIONS
    g = gaussians
    sh0 = g.sh0.clone()
    colour = torch.from_numpy(obs.colour_sum[enough] / obs.count[enough, None]).float()
    sh0[torch.from_numpy(enough)] = rgb_to_sh0(colour)[:, None, :]
    opacity_logits, log_scales = g.opacity_logits.clone(), g.log_scales.clone()
    boost = np.ones(len(enough))
    if config.alpha_target:
        boost = alpha_boost(obs)
        e = torch.from_numpy(boost).float()
        if config.alpha_boost == "scale":
            log_scales += 0.5 * torch.log(e)[:, None]
        else:
            clear = torch.sigmoid(-g.opacity_logits.float()) ** e  # (1 - o)^e
            opacity = (1 - clear).clamp(1e-4, 0.999)
            opacity_logits = torch.log(opacity / (1 - opacity))
    out = Gaussians(means=g.means, quats=g.quats, log_scales=log_scales, opacity_logits=opacity_logits,
                    sh0=sh0.contiguous(), shN=g.shN)
    stats = {"views": len(views), "recoloured": int(enough.sum()), "boosted": int((boost > 1.01).sum()),
             "median_observations": float(np.median(obs.count)) if len(obs.count) else 0.0}
    return out, stats
