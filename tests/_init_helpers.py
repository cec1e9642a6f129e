"""Ground truth for init tests: true flow between generated views (independent of the matchers)."""
from __future__ import annotations

import numpy as np


def view_angle_degrees(cam_a, cam_b) -> float:
    za, zb = cam_a.world_to_camera[2, :3], cam_b.world_to_camera[2, :3]
    return float(np.degrees(np.arccos(np.clip(za @ zb, -1.0, 1.0))))


def true_flow(world, cam_a, cam_b, depth_a=None, depth_b=None):
    """(H, W, 2) true coordinates in b of a's pixel centres and (H, W) bool visibility in b.

    Back-projects a's pixel centres with the ray-cast depth, projects into b, and calls a
    pixel visible when it lands inside b and b's own depth at the nearest pixel agrees
    within 1 % (occlusion test).
    """
    if depth_a is None:
        depth_a = world.render(cam_a, supersample=1)[1]
    if depth_b is None:
        depth_b = world.render(cam_b, supersample=1)[1]
    gx, gy = np.meshgrid(np.arange(cam_a.width) + 0.5, np.arange(cam_a.height) + 0.5)
    z = depth_a.ravel().astype(np.float64)
    cam_pts = np.stack([(gx.ravel() - cam_a.cx) / cam_a.fx * z, (gy.ravel() - cam_a.cy) / cam_a.fy * z, z], 1)
    R, t = cam_a.world_to_camera[:3, :3], cam_a.world_to_camera[:3, 3]
    world_pts = (cam_pts - t) @ R
    uv, zb = cam_b.project(world_pts)
    inside = (zb > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam_b.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam_b.height)
    ix = np.clip(uv[:, 0].astype(int), 0, cam_b.width - 1)
    iy = np.clip(uv[:, 1].astype(int), 0, cam_b.height - 1)
    visible = inside & (np.abs(depth_b[iy, ix] - zb) < 0.01 * zb)
    shape = (cam_a.height, cam_a.width)
    return uv.reshape(*shape, 2), visible.reshape(shape)
