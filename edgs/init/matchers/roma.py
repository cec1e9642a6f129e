"""RoMa (`romatch`, optional extra) as a dense matcher. Never downloads anything.

Weights are found, in order, from the paths given, the environment variables
EDGS_ROMA_WEIGHTS / EDGS_DINOV2_WEIGHTS, or the torch hub cache
(<torch.hub.get_dir()>/checkpoints/roma_outdoor.pth and dinov2_vitl14_pretrain.pth).
Both files are loaded explicitly and passed to `romatch.roma_outdoor`, so its
download-on-missing path is never reached. RoMa's warp is in normalised coordinates,
x_n in [-1, 1] with pixel centres at -1 + (2i + 1)/W, i.e. pixel = (x_n + 1) * W / 2,
which is exactly the edgs +0.5 pixel-centre convention.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from edgs.errors import EdgsError
from edgs.init.matchers.base import Match, Matcher, mask_outside, resize_match, to_uint8

ROMA_FILE = "roma_outdoor.pth"
DINOV2_FILE = "dinov2_vitl14_pretrain.pth"
ROMA_ENV = "EDGS_ROMA_WEIGHTS"
DINOV2_ENV = "EDGS_DINOV2_WEIGHTS"


def _hub_checkpoints() -> Path:
    import torch

    return Path(torch.hub.get_dir()) / "checkpoints"


def resolve_weights(roma_weights: str | None = None, dinov2_weights: str | None = None) -> tuple[Path, Path]:
    """The two weight files, or EdgsError naming what is missing and where to put it."""
    hub = _hub_checkpoints()
    found, missing = [], []
    for given, env, filename, what in (
        (roma_weights, ROMA_ENV, ROMA_FILE, "RoMa outdoor weights"),
        (dinov2_weights, DINOV2_ENV, DINOV2_FILE, "DINOv2 ViT-L/14 weights"),
    ):
        candidates = [Path(given)] if given else []
        if os.environ.get(env):
            candidates.append(Path(os.environ[env]))
        candidates.append(hub / filename)
        hit = next((c for c in candidates if c.is_file()), None)
        if given and not Path(given).is_file():
            raise EdgsError(f"{given}: {what} file not found")
        if hit is None:
            missing.append(f"{what} '{filename}' (pass its path, set {env}=PATH, or put it in {hub})")
        found.append(hit)
    if missing:
        raise EdgsError(
            "RoMa matcher needs weight files that were not found (nothing is downloaded): " + "; ".join(missing)
        )
    return found[0], found[1]


def build_roma_model(roma_path: Path, dinov2_path: Path, device: str = "cpu", coarse_res: int = 560,
                     upsample_res: int = 864):
    """romatch's outdoor model from explicit weight files (symmetric, as in RoMa)."""
    import torch

    try:
        import romatch
    except ImportError as exc:
        raise EdgsError(
            "RoMa matcher needs the optional package 'romatch' (pip install 'edgs[roma]'; it requires "
            "torchvision matching your torch)"
        ) from exc
    weights = torch.load(roma_path, map_location=device)
    dinov2 = torch.load(dinov2_path, map_location=device)
    on_cpu = str(device) == "cpu"
    return romatch.roma_outdoor(
        device, weights=weights, dinov2_weights=dinov2, coarse_res=coarse_res, upsample_res=upsample_res,
        amp_dtype=torch.float32 if on_cpu else torch.float16, symmetric=True, use_custom_corr=not on_cpu,
    )


def normalized_to_pixels(coords: np.ndarray, width: int, height: int) -> np.ndarray:
    """RoMa normalised (x_n, y_n) in [-1, 1] to edgs pixel coordinates."""
    return np.stack([(coords[..., 0] + 1) * width / 2, (coords[..., 1] + 1) * height / 2], axis=-1)


class RomaMatcher(Matcher):
    """RoMa outdoor; `model` may be given (anything with romatch's `match(PIL, PIL, device=)`)."""

    name = "roma"

    def __init__(self, roma_weights: str | None = None, dinov2_weights: str | None = None, device: str = "cpu",
                 coarse_res: int = 560, upsample_res: int = 864, model=None) -> None:
        super().__init__(None)
        self.device = device
        if model is None:
            roma_path, dinov2_path = resolve_weights(roma_weights, dinov2_weights)
            model = build_roma_model(roma_path, dinov2_path, device, coarse_res, upsample_res)
        self.model = model

    def _match_both(self, a, b):  # not used: RoMa resizes internally
        raise NotImplementedError

    def match_both(self, image_a: np.ndarray, image_b: np.ndarray) -> tuple[Match, Match]:
        from PIL import Image

        a, b = to_uint8(image_a), to_uint8(image_b)
        (ha, wa), (hb, wb) = a.shape[:2], b.shape[:2]
        warp, certainty = self.model.match(Image.fromarray(a), Image.fromarray(b), device=self.device)
        warp = warp.detach().float().cpu().numpy()[0]  # (h, 2w, 4): [x_a, y_a, x_b, y_b]
        cert = certainty.detach().float().cpu().numpy()[0]
        w = warp.shape[1] // 2
        a_to_b = normalized_to_pixels(warp[:, :w, 2:], wb, hb).astype(np.float32)
        b_to_a = normalized_to_pixels(warp[:, w:, :2], wa, ha).astype(np.float32)
        ab = mask_outside(*resize_match(a_to_b, cert[:, :w].copy(), (wa, ha), (wb, hb), (wb, hb)), wb, hb)
        ba = mask_outside(*resize_match(b_to_a, cert[:, w:].copy(), (wb, hb), (wa, ha), (wa, ha)), wa, ha)
        return ab, ba
