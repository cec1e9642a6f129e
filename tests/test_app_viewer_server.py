"""`edgs view --render server`: frames rendered here with full SH and streamed to the browser.

The test scene is a ball of Gaussians whose degree-1 SH turns it pink seen from +x and green seen from -x
(DC alone is grey). Headless Chromium must show, from each of two camera poses, the colours that
render_image gives for that pose; camera conventions and the resolution policy are checked without a browser.
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from _browser import Browser
from edgs.gaussians import Gaussians

SH_C1 = 0.4886025119029199  # the degree-1 real SH constant: colour += -C1 y c1 + C1 z c2 - C1 x c3


def view_dependent_ball(n: int = 400, seed: int = 0) -> Gaussians:
    """Grey DC; the x-band coefficient makes colour = 0.5 + (0.4, -0.4, 0) * (-x of the viewing direction)."""
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=gen)
    means = d / d.norm(dim=1, keepdim=True) * 0.5 * torch.rand(n, 1, generator=gen) ** (1 / 3)
    g = Gaussians.create(means, torch.full((n, 3), 0.5), torch.full((n,), 0.12), opacity=0.95, sh_degree=1)
    g.shN[:, 2] = torch.tensor([0.4, -0.4, 0.0]) / SH_C1
    return g


def test_viser_camera_follows_opencv_axes_and_the_vertical_fov():
    """Independent of viser: a look-at pose built by hand; the target projects to the image centre, a point
    up / right of it above / right of the centre, and a point at half the vertical fov onto the top edge."""
    from scipy.spatial.transform import Rotation

    from edgs.app.server_render import viser_camera

    position, target, up = np.array([2.0, -1.0, 0.5]), np.array([0.1, 0.2, -0.3]), np.array([0.0, 0.0, 1.0])
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c2w = np.stack([right, down, forward], axis=1)  # columns: camera x, y, z in world
    x, y, z, w = Rotation.from_matrix(c2w).as_quat()
    fov = math.radians(50.0)
    cam = viser_camera((w, x, y, z), position, fov, 640, 360)
    uv, depth = cam.project(np.stack([target, target + 0.1 * right, target - 0.1 * down]))
    np.testing.assert_allclose(uv[0], [320.0, 180.0], atol=1e-9)
    assert depth[0] > 0 and uv[1, 0] > 320 + 1 and uv[2, 1] < 180 - 1
    edge = position + forward - math.tan(fov / 2) * down  # on the top edge of the view
    np.testing.assert_allclose(cam.project(edge[None])[0][0], [320.0, 0.0], atol=1e-9)


def test_resolution_drops_while_moving_and_is_full_when_still():
    from edgs.app.server_render import ResolutionPolicy

    policy = ResolutionPolicy(moving_seconds=0.1, max_side=1000, scale=0.5)
    assert policy.size(1600, 900, moving=False) == (1000, 562)  # capped at max_side
    assert policy.size(800, 450, moving=False) == (800, 450)
    assert policy.size(800, 450, moving=True) == (400, 225)
    policy.observe(0.4, moving=True)  # 4x too slow: half the side (a quarter of the pixels)
    assert policy.size(800, 450, moving=True) == (200, 112)
    policy.observe(0.4, moving=False)  # still frames do not steer the moving size
    assert math.isclose(policy.scale, 0.25)
    for _ in range(20):
        policy.observe(0.001, moving=True)
    assert policy.scale == 1.0
    policy.scale = 0.01
    assert max(policy.size(800, 450, moving=True)) == policy.min_side


def test_server_frames_copy_the_trainers_parameters():
    from edgs.app.server_render import render_params
    from edgs.train.rendering import gaussians_to_params

    params = gaussians_to_params(view_dependent_ball(10), "cpu")
    copy = render_params(params)
    with torch.no_grad():
        params["means"] += 1.0  # the optimiser steps in place
    assert not torch.allclose(copy["means"], params["means"])


def _client(viewer):
    clients = viewer.server.get_clients()
    assert len(clients) == 1, clients
    return next(iter(clients.values()))


def _wait_for_still_frame(viewer, client_id, position=None, after=0.0, timeout=60.0):
    """The still frame the renderer sent after time.monotonic() `after` (for a camera at `position`)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        frame = viewer.renderer.frames.get(client_id)
        if (frame is not None and not frame.moving and frame.sent > after
                and (position is None or np.allclose(frame.camera.center, position, atol=1e-4))):
            return frame
        time.sleep(0.1)
    raise AssertionError(f"no still frame for a camera at {position}: {viewer.renderer.frames.get(client_id)}")


def _compare_with_render(browser, viewer, client_id, params, background, timeout=30.0):
    """Screenshot vs render_image of the latest still frame's camera over the screen's centre (away from
    viser's panels): (the frame, mean |difference|, the render's and the screenshot's median colour of the
    ball), once they agree. The browser echoes each pose back, which may bring a reduced (blurred) moving
    frame and then a new still one, so both the pixels and the ball's colour must agree before we stop."""
    from edgs.train.rendering import render_image

    deadline = time.monotonic() + timeout
    rendered_for = None
    while True:
        frame = viewer.renderer.frames.get(client_id)
        if frame is not None and not frame.moving:
            if frame is not rendered_for:
                expected = render_image(params, frame.camera, 1, background).numpy()
                h, w = expected.shape[:2]
                rows, cols = slice(int(0.3 * h), int(0.9 * h)), slice(int(0.3 * w), int(0.7 * w))
                ball = np.abs(expected[rows, cols] - np.asarray(background)).sum(-1) > 0.3
                rendered_for = frame
            shot = browser.screenshot().astype(np.float64) / 255.0
            assert shot.shape[:2] == (h, w), (shot.shape, (h, w))  # the frame has the canvas' size
            diff = float(np.abs(shot[rows, cols] - expected[rows, cols]).mean())
            rendered, shown = np.median(expected[rows, cols][ball], 0), np.median(shot[rows, cols][ball], 0)
            agree = diff < 0.02 and np.abs(shown - rendered).max() < 0.03
            if agree or time.monotonic() > deadline:
                return frame, diff, rendered, shown
        elif time.monotonic() > deadline:
            raise AssertionError(f"no still frame within {timeout} s: {frame}")
        time.sleep(0.5)


def test_browser_shows_the_view_dependent_colour_of_the_server_render(chromium):
    from edgs.app.server_render import ResolutionPolicy, render_params
    from edgs.app.viewer import LiveViewer

    gaussians = view_dependent_ball()
    background = (1.0, 1.0, 1.0)
    viewer = LiveViewer(port=0, verbose=False, render="server", background=background)
    browser = None
    try:
        viewer.renderer.policy = ResolutionPolicy(moving_seconds=0.005, scale=0.3)  # small moving frames
        viewer.update(gaussians)
        viewer.look_at(np.zeros(3), np.array([3.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
        browser = Browser(chromium, viewer.url)
        assert viewer.wait_for_client(30), "the page never connected to the viewer"
        client = _client(viewer)
        params = render_params(gaussians)
        colours = {}
        for name, x in (("+x", 3.0), ("-x", -3.0)):
            client.camera.position = (x, 0.0, 0.0)
            client.camera.look_at = (0.0, 0.0, 0.0)
            _wait_for_still_frame(viewer, client.client_id, (x, 0.0, 0.0))
            frame, diff, rendered, shown = _compare_with_render(browser, viewer, client.client_id, params, background)
            assert (frame.camera.width, frame.camera.height) == (client.camera.image_width, client.camera.image_height)
            np.testing.assert_allclose(frame.camera.center, (x, 0.0, 0.0), atol=1e-4)
            assert diff < 0.02, (name, diff)  # the browser shows our render, pixel for pixel (JPEG aside)
            np.testing.assert_allclose(shown, rendered, atol=0.03)
            colours[name] = shown
        # view-dependent: pink from +x, green from -x; the DC-only colour would be grey from both
        assert colours["+x"][0] > 0.8 and colours["+x"][1] < 0.25, colours
        assert colours["-x"][1] > 0.8 and colours["-x"][0] < 0.25, colours

        # moving: reduced frames while the camera changes, then one full frame when it stops
        sent = []
        viewer.renderer.on_frame = lambda client_id, frame: sent.append(frame)
        for k in range(15):
            angle = math.pi + 0.04 * (k + 1)
            client.camera.position = (3.0 * math.cos(angle), 3.0 * math.sin(angle), 0.0)
            time.sleep(0.05)
        # (the browser echoes each pose back, so the final one is the browser's, not necessarily the last set)
        frame = _wait_for_still_frame(viewer, client.client_id, after=time.monotonic())
        time.sleep(0.3)  # on_frame runs just after the frame is recorded
        moving = [f for f in sent if f.moving]
        assert moving and max(f.camera.width for f in moving) < frame.camera.width, [(f.moving, f.camera.width) for f in sent]
        assert sent[-1] is frame and frame.camera.width == client.camera.image_width
    finally:
        if browser is not None:
            browser.close()
        viewer.close()
