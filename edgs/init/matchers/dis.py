"""OpenCV DIS optical flow in both directions with a forward-backward confidence.

Fast and accurate for small baselines (motion below ~40 px); fails at wide baselines.
"""
from __future__ import annotations

import cv2
import numpy as np

from edgs.init.matchers.base import Match, Matcher, flow_to_warp, forward_backward_confidence, to_gray


def dis_flow(gray_a: np.ndarray, gray_b: np.ndarray, coarsest_scale: int | None = None) -> np.ndarray:
    """DIS (preset MEDIUM, finest scale 0) flow a -> b, (H, W, 2) float32 pixel displacements."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setFinestScale(0)
    if coarsest_scale is not None:
        dis.setCoarsestScale(coarsest_scale)
    return dis.calc(gray_a, gray_b, None)


class DISMatcher(Matcher):
    """DIS alone; confidence = exp(-(forward-backward error / 1 px)^2)."""

    name = "dis"

    def __init__(self, max_side: int | None = None, fb_sigma_px: float = 1.0) -> None:
        super().__init__(max_side)
        self.fb_sigma_px = fb_sigma_px

    def _match_both(self, a: np.ndarray, b: np.ndarray) -> tuple[Match, Match]:
        ga, gb = to_gray(a), to_gray(b)
        fw, bw = dis_flow(ga, gb), dis_flow(gb, ga)
        return (
            (flow_to_warp(fw), forward_backward_confidence(fw, bw, self.fb_sigma_px)),
            (flow_to_warp(bw), forward_backward_confidence(bw, fw, self.fb_sigma_px)),
        )
