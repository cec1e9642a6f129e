"""Pixel grids, colour lookups and the focal length in pixels, in the edgs pixel convention (index (x, y) at
(x + 0.5, y + 0.5))."""
from __future__ import annotations

import cv2
import numpy as np

from edgs.scene.cameras import Camera


def sample_image(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colours (N, 3) of image (H, W, 3) at continuous pixel coordinates uv (N, 2),
    pixel centre convention (index (x, y) at (x + 0.5, y + 0.5)); edge pixels replicated."""
    uv = np.asarray(uv, np.float32)
    n = len(uv)
    cols = 1024  # cv2.remap maps must stay below 32767 rows and columns
    padded = np.zeros((-(-n // cols) * cols, 2), np.float32)
    padded[:n] = uv - 0.5
    map_x = padded[:, 0].reshape(-1, cols)
    map_y = padded[:, 1].reshape(-1, cols)
    if n == 0:
        return np.zeros((0, 3), np.float32)
    out = cv2.remap(np.ascontiguousarray(image, np.float32), map_x, map_y, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:n]


def pixel_centres(camera: Camera) -> np.ndarray:
    """(H*W, 2) continuous coordinates of all pixel centres, row-major."""
    gx, gy = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def mean_focal_px(camera: Camera) -> float:
    """The camera's focal length in pixels, the mean of fx and fy (the focal of the scale rule)."""
    return 0.5 * (camera.fx + camera.fy)
