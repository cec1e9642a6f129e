"""The dense-matcher interface and shared helpers.

`Matcher.match(image_a, image_b) -> (warp, confidence)`:
    image_a (Ha, Wa, 3), image_b (Hb, Wb, 3): float in [0, 1] or uint8 RGB.
    warp (Ha, Wa, 2) float32: for pixel index (x, y) of a, the absolute continuous pixel
        coordinate in b it matches, with the edgs convention that pixel index (x, y) has
        coordinate (x + 0.5, y + 0.5).
    confidence (Ha, Wa) float32 in [0, 1]; 0 where the match lands outside b or is missing.
Matching runs at a working resolution (longest side `max_side`, None = as given) and is
mapped back to the input resolution.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import cv2
import numpy as np

Match = tuple[np.ndarray, np.ndarray]


def to_uint8(image: np.ndarray) -> np.ndarray:
    """RGB uint8 (H, W, 3) from float [0, 1] or uint8 input."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return np.ascontiguousarray(image[..., :3])
    return np.ascontiguousarray((np.clip(image[..., :3], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))


def to_gray(image_u8: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image_u8, cv2.COLOR_RGB2GRAY)


def working_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """(w, h) with the longest side at most max_side (aspect kept); unchanged for None."""
    if max_side is None or max(width, height) <= max_side:
        return width, height
    s = max_side / max(width, height)
    return max(32, int(round(width * s))), max(32, int(round(height * s)))


def flow_to_warp(flow: np.ndarray) -> np.ndarray:
    """Displacement flow (H, W, 2) in pixel-index units to absolute coordinates (centre +0.5)."""
    h, w = flow.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return np.stack([gx + 0.5 + flow[..., 0], gy + 0.5 + flow[..., 1]], axis=-1).astype(np.float32)


def sample_field(field: np.ndarray, x_index: np.ndarray, y_index: np.ndarray, border=np.nan) -> np.ndarray:
    """Bilinear sample of field (H, W[, C]) at pixel-index coordinates (cv2.remap)."""
    return cv2.remap(
        np.ascontiguousarray(field, np.float32), x_index.astype(np.float32), y_index.astype(np.float32),
        cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=border,
    )


def forward_backward_confidence(flow_fw: np.ndarray, flow_bw: np.ndarray, sigma_px: float = 1.0) -> np.ndarray:
    """exp(-(|f_fw(p) + f_bw(p + f_fw(p))| / sigma)^2), 0 where p + f_fw(p) leaves the image."""
    h, w = flow_fw.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    tx, ty = gx + flow_fw[..., 0], gy + flow_fw[..., 1]
    back = sample_field(flow_bw, tx, ty)
    err = np.linalg.norm(flow_fw + back, axis=-1)
    conf = np.exp(-((err / sigma_px) ** 2))
    outside = ~np.isfinite(err) | (tx < -0.5) | (ty < -0.5) | (tx > w - 0.5) | (ty > h - 0.5)
    conf[outside] = 0.0
    return conf.astype(np.float32)


def mask_outside(warp: np.ndarray, confidence: np.ndarray, width_b: int, height_b: int) -> Match:
    """Zero the confidence where the warp leaves [0, W_b] x [0, H_b] or is not finite."""
    warp = np.asarray(warp, np.float32).copy()
    conf = np.clip(np.nan_to_num(np.asarray(confidence, np.float32), nan=0.0), 0.0, 1.0)
    finite = np.all(np.isfinite(warp), axis=-1)
    inside = finite & (warp[..., 0] >= 0) & (warp[..., 1] >= 0) & (warp[..., 0] <= width_b) & (warp[..., 1] <= height_b)
    conf = np.where(inside, conf, 0.0).astype(np.float32)
    warp[~finite] = -1.0
    return warp, conf


def resize_match(warp: np.ndarray, confidence: np.ndarray, size_a: tuple[int, int], size_b_from: tuple[int, int],
                 size_b_to: tuple[int, int]) -> Match:
    """Map a match computed at a working resolution to the full resolution.

    warp/confidence: (h, w, 2)/(h, w) on the working grid of a, coordinates in b's working
    frame of size size_b_from = (w_b, h_b). size_a = (W_a, H_a) target grid of a;
    size_b_to = (W_b, H_b). cv2.resize aligns pixel centres, and continuous coordinates
    with the +0.5 convention scale linearly with the image.
    """
    wa, ha = size_a
    if warp.shape[:2] != (ha, wa):
        warp = cv2.resize(warp, (wa, ha), interpolation=cv2.INTER_LINEAR)
        # a minimum filter keeps interpolated matches across occlusion edges unconfident
        confidence = cv2.resize(cv2.erode(confidence, np.ones((3, 3), np.uint8)), (wa, ha), interpolation=cv2.INTER_LINEAR)
    sx, sy = size_b_to[0] / size_b_from[0], size_b_to[1] / size_b_from[1]
    warp = warp * np.array([sx, sy], np.float32)
    return warp.astype(np.float32), confidence.astype(np.float32)


class Matcher(ABC):
    """Dense matcher. Subclasses implement `_match_both` at the working resolution."""

    name = "base"

    def __init__(self, max_side: int | None = None) -> None:
        self.max_side = max_side

    @abstractmethod
    def _match_both(self, a: np.ndarray, b: np.ndarray) -> tuple[Match, Match]:
        """Both directions for same-size uint8 RGB images; warps in absolute coordinates."""

    def match_both(self, image_a: np.ndarray, image_b: np.ndarray) -> tuple[Match, Match]:
        """(warp_ab, conf_ab), (warp_ba, conf_ba) at the input resolutions."""
        a, b = to_uint8(image_a), to_uint8(image_b)
        (ha, wa), (hb, wb) = a.shape[:2], b.shape[:2]
        w, h = working_size(wa, ha, self.max_side)
        a_w = a if (w, h) == (wa, ha) else cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
        b_w = b if (w, h) == (wb, hb) else cv2.resize(b, (w, h), interpolation=cv2.INTER_AREA)
        (warp_ab, conf_ab), (warp_ba, conf_ba) = self._match_both(a_w, b_w)
        ab = mask_outside(*resize_match(warp_ab, conf_ab, (wa, ha), (w, h), (wb, hb)), wb, hb)
        ba = mask_outside(*resize_match(warp_ba, conf_ba, (wb, hb), (w, h), (wa, ha)), wa, ha)
        return ab, ba

    def match(self, image_a: np.ndarray, image_b: np.ndarray) -> Match:
        """(warp [Ha, Wa, 2] absolute pixel coordinates in b, confidence [Ha, Wa] in [0, 1])."""
        return self.match_both(image_a, image_b)[0]
