"""The viser viewer seen through headless Chromium (Debian's chromium, software WebGL).

Screenshots are taken over the Chrome DevTools protocol (websockets, a viser dependency).
Splats of saturated colours must appear in the centre of the page: red after the first
update, green (and no red) after a live update, neither before any update.
"""
from __future__ import annotations

import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
import torch

from _browser import Browser
from edgs.gaussians import Gaussians


def colour_fractions(image: np.ndarray) -> dict[str, float]:
    """Fractions of strongly red / green pixels in the central 40 % of the screenshot
    (away from viser's panels and notifications)."""
    h, w = image.shape[:2]
    centre = image[int(0.3 * h): int(0.7 * h), int(0.3 * w): int(0.7 * w)].astype(int)
    r, g, b = centre[..., 0], centre[..., 1], centre[..., 2]
    return {
        "red": float(np.mean((r > 150) & (g < 90) & (b < 90))),
        "green": float(np.mean((g > 120) & (r < 90) & (b < 90))),
        "std": float(centre.std()),
    }


def wait_for(browser: Browser, predicate, timeout: float = 60.0) -> tuple[np.ndarray, dict]:
    deadline = time.monotonic() + timeout
    while True:
        shot = browser.screenshot()
        stats = colour_fractions(shot)
        if predicate(stats) or time.monotonic() > deadline:
            return shot, stats
        time.sleep(1.0)


def ball_of_splats(rgb, n: int = 1500, seed: int = 0) -> Gaussians:
    gen = torch.Generator().manual_seed(seed)
    direction = torch.randn(n, 3, generator=gen)
    means = direction / direction.norm(dim=1, keepdim=True) * 0.6 * torch.rand(n, 1, generator=gen) ** (1 / 3)
    colours = torch.tensor(rgb, dtype=torch.float32).expand(n, 3)
    return Gaussians.create(means, colours, torch.full((n,), 0.06), opacity=0.95, sh_degree=1)


def test_splat_arrays_match_the_gaussians():
    from scipy.spatial.transform import Rotation

    from edgs.app.viewer import splat_arrays

    g = ball_of_splats([0.2, 0.4, 0.9], n=5)
    rotations = Rotation.random(5, random_state=1)
    xyzw = rotations.as_quat()
    g.quats = torch.tensor(xyzw[:, [3, 0, 1, 2]] * 3.0, dtype=torch.float32)  # unnormalised wxyz
    g.log_scales = torch.log(torch.tensor([[0.1, 0.2, 0.3]] * 5))
    arrays = splat_arrays(g)
    R = rotations.as_matrix()
    expected = R @ np.diag([0.01, 0.04, 0.09]) @ R.transpose(0, 2, 1)
    np.testing.assert_allclose(arrays["covariances"], expected, atol=1e-6)
    np.testing.assert_allclose(arrays["rgbs"], [[0.2, 0.4, 0.9]] * 5, atol=1e-5)
    np.testing.assert_allclose(arrays["opacities"], 0.95, atol=1e-5)
    assert arrays["opacities"].shape == (5, 1)


def test_live_viewer_shows_and_updates_splats_in_chromium(chromium):
    from edgs.app.viewer import LiveViewer
    from edgs.train.rendering import gaussians_to_params

    viewer = LiveViewer(host="127.0.0.1", port=0, verbose=False)
    browser = None
    try:
        assert viewer.url.startswith("http://127.0.0.1:")
        viewer.look_at(np.zeros(3), np.array([2.0, 2.0, 1.5]), np.array([0.0, 0.0, 1.0]))
        browser = Browser(chromium, viewer.url)
        assert viewer.wait_for_client(30), "the page never connected to the viewer"
        time.sleep(3.0)
        empty = colour_fractions(browser.screenshot())
        assert empty["red"] < 0.002 and empty["green"] < 0.002, empty

        viewer.update(ball_of_splats([1.0, 0.0, 0.0]), step=10)
        shot, red = wait_for(browser, lambda s: s["red"] > 0.05)
        assert red["red"] > 0.05, red  # the splats are drawn...
        assert red["std"] > empty["std"] + 10, (red, empty)  # ... and the page is not uniform

        # the trainer's callback path: raw parameters (log scales, logits), every N steps
        params = gaussians_to_params(ball_of_splats([0.0, 1.0, 0.0], seed=1), "cpu")
        callback = viewer.callback(every=5)
        callback(7, params)  # not a multiple of 5: ignored
        assert viewer.num_updates == 1
        callback(10, params)
        assert viewer.num_updates == 2
        _, green = wait_for(browser, lambda s: s["green"] > 0.05 and s["red"] < 0.002)
        assert green["green"] > 0.05 and green["red"] < 0.002, green
    finally:
        if browser is not None:
            browser.close()
        viewer.close()


@pytest.mark.parametrize("render", ["splats", "server"])
def test_view_command_serves_a_ply_on_localhost(chromium, tmp_path, render):
    from edgs.app.viewer import free_port
    from edgs.io.ply import write_ply

    write_ply(tmp_path / "run" / "point_cloud.ply", ball_of_splats([1.0, 0.0, 0.0]))
    port = free_port()
    process = subprocess.Popen(
        [sys.executable, "-m", "edgs", "view", str(tmp_path / "run"), "--port", str(port), "--seconds", "120",
         "--render", render],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    browser = None
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2).read(100)
                break
            except OSError:
                assert process.poll() is None, process.stdout.read()
                assert time.monotonic() < deadline, "edgs view did not start listening"
                time.sleep(0.3)
        browser = Browser(chromium, f"http://127.0.0.1:{port}/")
        _, stats = wait_for(browser, lambda s: s["red"] > 0.03)
        assert stats["red"] > 0.03, stats
    finally:
        if browser is not None:
            browser.close()
        process.terminate()
        process.wait(20)


def test_live_viewer_draws_the_scene_cameras():
    from scipy.spatial.transform import Rotation

    from edgs.app.viewer import LiveViewer
    from edgs.scene.scene import Scene
    from edgs.scene.synthetic import make_cameras

    cameras = make_cameras(5, 32, 24, seed=0)
    scene = Scene(cameras, [1, 2, 3, 4], [0], image_loader=lambda cam: np.full((24, 32, 3), 0.5, np.float32))
    viewer = LiveViewer(port=0, scene=scene, verbose=False)
    try:
        for index, camera in enumerate(cameras):
            handle = viewer.server.scene.get_handle_by_name(f"/cameras/{index:05d}")
            assert handle is not None
            np.testing.assert_allclose(handle.position, camera.center, atol=1e-6)
            w, x, y, z = handle.wxyz
            frustum = Rotation.from_quat([x, y, z, w])  # viser: OpenCV axes, z forward, y down
            np.testing.assert_allclose(frustum.apply([0, 0, 1.0]), camera.world_to_camera[2, :3], atol=1e-6)
            np.testing.assert_allclose(frustum.apply([0, 1.0, 0]), camera.world_to_camera[1, :3], atol=1e-6)
        # the initial view looks at the point the cameras look at (near the origin here)
        assert np.linalg.norm(viewer.server.initial_camera.look_at) < 0.5
    finally:
        viewer.close()


@pytest.mark.parametrize("render", ["splats", "server"])
def test_train_viewer_flag_updates_the_live_viewer(tmp_path, monkeypatch, render):
    """`edgs train --viewer` serves a LiveViewer and pushes the splats every --viewer-every steps."""
    import edgs.app.viewer as viewer_module
    from edgs.cli import main
    from edgs.scene.synthetic import write_scene

    made = []

    class RecordingViewer(viewer_module.LiveViewer):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(viewer_module, "LiveViewer", RecordingViewer)
    write_scene(tmp_path / "scene", n_views=9, width=48, height=32, seed=0, formats=("colmap",))
    rc = main(["train", str(tmp_path / "scene" / "colmap"), "--out", str(tmp_path / "run"), "--init", "sfm",
               "--steps", "12", "--viewer", "--viewer-port", "0", "--viewer-every", "4", "--quiet",
               "--viewer-render", render])
    assert rc == 0
    assert len(made) == 1
    assert (made[0].renderer is not None) == (render == "server")
    assert made[0].num_updates == 4  # steps 1, 4, 8, 12
    assert made[0].host == "127.0.0.1"
    assert (tmp_path / "run" / "point_cloud.ply").is_file()
