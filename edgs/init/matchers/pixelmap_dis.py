"""Offline default matcher: pixelmap correspondence + residual DIS refinement (design/matching.md).

Per direction: pixelmap's flow f0 (NaN holes filled by normalised Gaussian blur; optionally computed
on images reduced to `pixelmap_max_side` and scaled up), the second image pre-warped by f0, DIS
residual flow r between the first image and the pre-warped one, composed f(p) = r(p) + f0(p + r(p)). Confidence from the
forward-backward error of the two composed flows, exp(-(err / 1 px)^2).
"""
from __future__ import annotations

import cv2
import numpy as np

from edgs.errors import EdgsError
from edgs.init.matchers.base import (
    Match, Matcher, flow_to_warp, forward_backward_confidence, sample_field, to_gray, working_size,
)
from edgs.init.matchers.dis import dis_flow


def fill_holes(flow: np.ndarray) -> np.ndarray:
    """Replace NaN entries of a flow by normalised-Gaussian-blur averages of valid ones
    (growing sigma until everything is filled; zero motion if nothing is valid)."""
    valid = np.all(np.isfinite(flow), axis=-1).astype(np.float32)
    if valid.all():
        return flow.astype(np.float32)
    out = np.where(valid[..., None] > 0, flow, 0.0).astype(np.float32)
    if not valid.any():
        return out
    filled = valid > 0
    h, w = valid.shape
    sigma = 4.0
    while not filled.all() and sigma < 4 * max(h, w):
        num = cv2.GaussianBlur(out * valid[..., None], (0, 0), sigma)
        den = cv2.GaussianBlur(valid, (0, 0), sigma)
        new = (den > 1e-4) & ~filled
        out[new] = num[new] / den[new][:, None]
        filled |= new
        sigma *= 2.0
    return out


def upscale_flow(flow: np.ndarray, width: int, height: int) -> np.ndarray:
    """A displacement flow (h, w, 2) of a working grid resampled to (height, width, 2) and scaled to its
    pixels (pixel centres aligned, as cv2.resize does); unchanged at the same size."""
    h, w = flow.shape[:2]
    if (w, h) == (width, height):
        return flow
    up = cv2.resize(flow, (width, height), interpolation=cv2.INTER_LINEAR)
    return (up * np.array([width / w, height / h], np.float32)).astype(np.float32)


def refine_flow(gray_a: np.ndarray, gray_b: np.ndarray, flow0: np.ndarray) -> np.ndarray:
    """Compose the initial flow with a DIS residual on the pre-warped second image."""
    h, w = gray_a.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    warped_b = cv2.remap(gray_b, gx + flow0[..., 0], gy + flow0[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    residual = dis_flow(gray_a, warped_b, coarsest_scale=2)
    f0_at = sample_field(flow0, gx + residual[..., 0], gy + residual[..., 1], border=np.nan)
    out = residual + f0_at
    return out.astype(np.float32)


class PixelmapDISMatcher(Matcher):
    """pixelmap.correspond + hole filling + pre-warp + DIS residual + forward-backward check."""

    name = "pixelmap_dis"

    def __init__(self, max_side: int | None = None, quality: str = "low", seed: int = 0,
                 fb_sigma_px: float = 1.0, pixelmap_max_side: int | None = None) -> None:
        super().__init__(max_side)
        self.quality, self.seed, self.fb_sigma_px = quality, seed, fb_sigma_px
        self.pixelmap_max_side = pixelmap_max_side

    def _coarse_flows(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """pixelmap's (forward, backward) flows (H, W, 2) of same-size a, b, holes filled; computed at
        `pixelmap_max_side` (longest side) and scaled up when the images are larger."""
        import pixelmap

        h, w = a.shape[:2]
        ws, hs = working_size(w, h, self.pixelmap_max_side)
        if (ws, hs) != (w, h):
            a = cv2.resize(a, (ws, hs), interpolation=cv2.INTER_AREA)
            b = cv2.resize(b, (ws, hs), interpolation=cv2.INTER_AREA)
        try:
            corr = pixelmap.correspond(a, b, quality=self.quality, seed=self.seed)
        except pixelmap.PixelmapError as exc:  # e.g. images smaller than 32 px
            raise EdgsError(f"pixelmap matcher: {exc}") from exc
        flows = [fill_holes(corr.flow(backward=backward)) for backward in (False, True)]
        return tuple(upscale_flow(f, w, h) for f in flows)

    def _match_both(self, a: np.ndarray, b: np.ndarray) -> tuple[Match, Match]:
        flow_ab, flow_ba = self._coarse_flows(a, b)
        ga, gb = to_gray(a), to_gray(b)
        fw = refine_flow(ga, gb, flow_ab)
        bw = refine_flow(gb, ga, flow_ba)
        return (
            (flow_to_warp(fw), forward_backward_confidence(fw, bw, self.fb_sigma_px)),
            (flow_to_warp(bw), forward_backward_confidence(bw, fw, self.fb_sigma_px)),
        )
