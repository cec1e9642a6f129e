"""Server-side rendering for the browser viewer: the training renderer, full SH, streamed to each browser.

viser's splat primitive shows DC colour only. In this mode the server renders every browser's camera with
edgs.train.rendering.render_image (the exact renderer of training and evaluation, all SH bands) and sends the
frame as that browser's background image. While the camera moves, frames are rendered at a reduced
resolution chosen to take about `moving_seconds` each; once it has been still for `settle_seconds`, one
frame at full resolution (the browser's canvas, capped at `max_side`) replaces it.

    renderer = ServerRenderer(server, background=(0, 0, 0))
    renderer.set_gaussians(gaussians)            # edgs Gaussians or the trainer's ParameterDict
    ...
    renderer.close()
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from edgs.scene.cameras import Camera


def viser_camera(wxyz, position, fov_y: float, width: int, height: int, name: str = "viewer") -> Camera:
    """The edgs Camera of a viser client camera.

    wxyz, position: viser's T_world_camera (OpenCV axes: x right, y down, z forward), unit quaternion wxyz
    and world position; fov_y: vertical field of view in radians; width, height: image size in pixels.
    Square pixels, principal point at the image centre (viser's perspective camera).
    """
    from scipy.spatial.transform import Rotation

    w, x, y, z = (float(v) for v in wxyz)
    camera_to_world = Rotation.from_quat([x, y, z, w]).as_matrix()
    world_to_camera = np.eye(4)
    world_to_camera[:3, :3] = camera_to_world.T
    world_to_camera[:3, 3] = -camera_to_world.T @ np.asarray(position, dtype=np.float64)
    focal = 0.5 * height / math.tan(0.5 * float(fov_y))
    return Camera(name, int(width), int(height), focal, focal, width / 2.0, height / 2.0, world_to_camera)


@dataclass
class ResolutionPolicy:
    """The frame size to render: reduced while the camera moves, full once it is still.

    moving_seconds: target render time of a frame while moving; settle_seconds: stillness after which a
    full frame is rendered; max_side: longest side of a full frame (px); min_side: floor while moving.
    scale: the current moving scale (fraction of the full size per axis), adapted by `observe`.
    """

    moving_seconds: float = 0.1
    settle_seconds: float = 0.3
    max_side: int = 1920
    min_side: int = 96
    scale: float = 0.5

    def full_size(self, width: int, height: int) -> tuple[int, int]:
        """The browser's canvas size (px), capped at max_side."""
        cap = min(1.0, self.max_side / max(width, height, 1))
        return max(1, round(width * cap)), max(1, round(height * cap))

    def size(self, width: int, height: int, moving: bool) -> tuple[int, int]:
        """(w, h) to render for a canvas of width x height px."""
        full_w, full_h = self.full_size(width, height)
        if not moving:
            return full_w, full_h
        scale = max(self.scale, min(1.0, self.min_side / max(full_w, full_h)))
        return max(1, round(full_w * scale)), max(1, round(full_h * scale))

    def observe(self, seconds: float, moving: bool) -> None:
        """Adapt the moving scale after a moving frame took `seconds` (time ~ pixels ~ scale^2)."""
        if moving and seconds > 0:
            ratio = math.sqrt(self.moving_seconds / seconds)
            self.scale = float(np.clip(self.scale * np.clip(ratio, 0.5, 2.0), 0.05, 1.0))


@dataclass
class Frame:
    """What was last sent to a browser: the camera rendered (at the frame's size), whether the camera was
    moving, the render time (s) and when it was sent (time.monotonic())."""

    camera: Camera
    moving: bool
    seconds: float
    sent: float


class ServerRenderer:
    """Renders the Gaussians for every connected viser client on one background thread.

    server: a viser.ViserServer; background: RGB in [0, 1] behind the Gaussians; jpeg_quality: of the
    frames sent (moving frames use 75); policy: a ResolutionPolicy; on_frame: called with (client_id,
    Frame) after each frame is sent (the viewer's status line).
    """

    def __init__(self, server, background=(0.0, 0.0, 0.0), jpeg_quality: int = 92,
                 policy: ResolutionPolicy | None = None, on_frame=None):
        self.server = server
        self.background = np.asarray(background, dtype=np.float32).reshape(3)
        self.jpeg_quality = int(jpeg_quality)
        self.policy = policy or ResolutionPolicy()
        self.on_frame = on_frame
        self.frames: dict[int, Frame] = {}
        self._params = None
        self._sh_degree = 0
        self._version = 0                      # bumped by set_gaussians
        self._cameras: dict[int, tuple] = {}   # client id -> (camera state, time it changed)
        self._sent: dict[int, tuple] = {}      # client id -> (camera state, version, full) of its last frame
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = False
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)
        self._thread = threading.Thread(target=self._loop, name="edgs-server-render", daemon=True)
        self._thread.start()

    # -- inputs -------------------------------------------------------------------------------------
    def set_gaussians(self, gaussians) -> None:
        """Render these from now on (edgs Gaussians, or the trainer's ParameterDict, which is copied)."""
        params = render_params(gaussians)
        with self._lock:
            self._params, self._sh_degree = params, _sh_degree(params)
            self._version += 1
        self._wake.set()

    def _connect(self, client) -> None:
        client.camera.on_update(self._camera_moved)
        if _has_camera(client):
            self._camera_moved(client.camera)

    def _disconnect(self, client) -> None:
        with self._lock:
            self._cameras.pop(client.client_id, None)
            self._sent.pop(client.client_id, None)
            self.frames.pop(client.client_id, None)

    def _camera_moved(self, camera) -> None:
        state = _camera_state(camera)
        with self._lock:
            self._cameras[camera.client.client_id] = (state, time.monotonic())
        self._wake.set()

    # -- the render thread ----------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop:
            job = self._next_job()
            if job is None:
                self._wake.wait(timeout=self.policy.settle_seconds / 3)
                self._wake.clear()
                continue
            try:
                self._render(*job)
            except Exception as exc:  # a browser that went away mid-frame must not stop the viewer
                if not self._stop:
                    print(f"viewer: server render failed ({exc.__class__.__name__}: {exc})", flush=True)
                    time.sleep(0.5)

    def _next_job(self):
        """(client id, camera state, moving, params, sh degree, version) to render now, or None.

        A moving camera gets a reduced frame of each new state, a still one a single full frame; among
        the clients that need one, the one served longest ago goes first."""
        now = time.monotonic()
        with self._lock:
            if self._params is None:
                return None
            waiting = []
            for client_id, (state, changed) in self._cameras.items():
                moving = now - changed < self.policy.settle_seconds
                last = self._sent.get(client_id)
                if (last is not None and last[:2] == (state, self._version)) and (moving or last[2]):
                    continue
                frame = self.frames.get(client_id)
                waiting.append((frame.sent if frame else -1.0, client_id, state, moving))
            if not waiting:
                return None
            _, client_id, state, moving = min(waiting)
            return client_id, state, moving, self._params, self._sh_degree, self._version

    def _render(self, client_id, state, moving, params, sh_degree, version) -> None:
        from edgs.train.rendering import render_image

        client = self.server.get_clients().get(client_id)
        if client is None:
            return
        wxyz, position, fov, canvas_w, canvas_h = state
        width, height = self.policy.size(canvas_w, canvas_h, moving)
        camera = viser_camera(wxyz, position, fov, width, height)
        start = time.perf_counter()
        image = render_image(params, camera, sh_degree, self.background)
        seconds = time.perf_counter() - start
        pixels = (image.cpu().numpy() * 255.0 + 0.5).astype(np.uint8)
        client.scene.set_background_image(pixels, format="jpeg", jpeg_quality=75 if moving else self.jpeg_quality)
        self.policy.observe(seconds, moving)
        frame = Frame(camera, moving, seconds, time.monotonic())
        with self._lock:
            self.frames[client_id] = frame
            self._sent[client_id] = (state, version, not moving)
        if self.on_frame is not None:
            self.on_frame(client_id, frame)

    def close(self) -> None:
        self._stop = True
        self._wake.set()
        self._thread.join(timeout=30)


def _has_camera(client) -> bool:
    try:
        return client.camera.update_timestamp > 0 and client.camera.image_height > 0
    except AssertionError:  # viser asserts before the browser's first camera message
        return False


def _camera_state(camera) -> tuple:
    """A hashable snapshot of a viser camera: (wxyz, position, fov, canvas width, canvas height)."""
    return (tuple(float(v) for v in camera.wxyz), tuple(float(v) for v in camera.position), float(camera.fov),
            int(camera.image_width), int(camera.image_height))


def render_params(gaussians) -> dict:
    """The tensors render_image takes (means, quats, scales = log, opacities = logits, sh0, shN), float32 on
    the CPU; the trainer's live ParameterDict is copied so that its optimiser can go on in place."""
    import torch

    from edgs.gaussians import Gaussians

    with torch.no_grad():
        if isinstance(gaussians, Gaussians):
            g = gaussians
            tensors = {"means": g.means, "quats": g.quats, "scales": g.log_scales,
                       "opacities": g.opacity_logits, "sh0": g.sh0, "shN": g.shN}
            return {k: v.detach().to("cpu", torch.float32) for k, v in tensors.items()}
        return {k: gaussians[k].detach().to("cpu", torch.float32, copy=True)
                for k in ("means", "quats", "scales", "opacities", "sh0", "shN")}


def _sh_degree(params: dict) -> int:
    return int(round(math.sqrt(params["shN"].shape[1] + 1))) - 1
