"""Rendering helpers shared by training and evaluation (thin wrappers over edgs.render.rasterize)."""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from edgs.gaussians import Gaussians, num_sh_bases
from edgs.scene.cameras import Camera
from edgs.train.inert import FIND, opacities_of

PARAM_NAMES = ("means", "quats", "scales", "opacities", "sh0", "shN")


def gaussians_to_params(gaussians: Gaussians, device) -> torch.nn.ParameterDict:
    """Gaussians -> gsplat-style ParameterDict (scales are log, opacities logit)."""
    g = gaussians.to(device)
    tensors = {
        "means": g.means, "quats": g.quats, "scales": g.log_scales,
        "opacities": g.opacity_logits, "sh0": g.sh0, "shN": g.shN,
    }
    return torch.nn.ParameterDict(
        {k: torch.nn.Parameter(v.detach().clone().float().contiguous()) for k, v in tensors.items()}
    )


def params_to_gaussians(params: Mapping[str, torch.Tensor]) -> Gaussians:
    """ParameterDict -> detached Gaussians (same device)."""
    return Gaussians(
        means=params["means"].detach().clone(), quats=params["quats"].detach().clone(),
        log_scales=params["scales"].detach().clone(), opacity_logits=params["opacities"].detach().clone(),
        sh0=params["sh0"].detach().clone(), shN=params["shN"].detach().clone(),
    )


def camera_tensors(cameras: list[Camera], device) -> tuple[torch.Tensor, torch.Tensor]:
    """viewmats (C,4,4) world-to-camera and Ks (C,3,3), float32 on `device`."""
    viewmats = torch.from_numpy(np.stack([c.world_to_camera for c in cameras])).float().to(device)
    Ks = torch.from_numpy(np.stack([c.K for c in cameras])).float().to(device)
    return viewmats, Ks


def render(params: Mapping[str, torch.Tensor], camera: Camera, sh_degree: int, background: torch.Tensor,
           absgrad: bool = False, live=FIND):
    """Render one camera: returns (rgb (H,W,3), alpha (H,W,1), info) with gsplat's info fields.

    params: tensors named as in PARAM_NAMES (raw: log scales, opacity logits).
    background: (3,) RGB in [0, 1].
    absgrad: also fill info["means2d"].absgrad (DefaultStrategy with absgrad=True).
    live: edgs.train.inert.live_rows(params) when the caller has it (lazy pruning's inert rows), else FIND.
    """
    from edgs.render import rasterize

    device = params["means"].device
    viewmats, Ks = camera_tensors([camera], device)
    k = num_sh_bases(sh_degree)
    on_cpu = not params["means"].is_cuda
    # on the CPU the kernels read sh0 and shN in place (bands past the degree are not read; their gradient is 0)
    colors = params["sh0"] if on_cpu else torch.cat([params["sh0"], params["shN"][:, : k - 1]], dim=1)
    rgb, alpha, info = rasterize(
        sh_rest=params["shN"] if on_cpu else None,
        means=params["means"],
        quats=params["quats"],
        scales=torch.exp(params["scales"]),
        opacities=opacities_of(params["opacities"], live),  # torch.sigmoid; with inert rows as if compacted
        colors=colors,
        viewmats=viewmats,
        Ks=Ks,
        width=camera.width,
        height=camera.height,
        sh_degree=sh_degree,
        backgrounds=background.reshape(1, 3).to(device),
        render_mode="RGB",
        packed=False,
        backend="cpu" if on_cpu else "auto",  # "cpu" falls back to the reference kernels
        absgrad=absgrad,
    )
    return rgb.squeeze(0), alpha.squeeze(0), info  # views: their backward copies nothing (rgb[0]'s fills + copies)


@torch.no_grad()
def render_image(params: Mapping[str, torch.Tensor], camera: Camera, sh_degree: int,
                 background) -> torch.Tensor:
    """(H, W, 3) float image in [0, 1] (clamped), no gradients."""
    bg = torch.as_tensor(np.asarray(background, dtype=np.float32), device=params["means"].device)
    rgb, _, _ = render(params, camera, sh_degree, bg)
    return rgb.clamp(0.0, 1.0)
