"""A browser viewer of Gaussian splats (viser), live during training or of a finished run.

Two ways to draw the Gaussians (`render=`):

- "splats" (default): viser renders them itself (WebGL, sorted Gaussian splatting in the
  browser) from arrays this module converts (centres, 3x3 covariances, RGB, opacity). Fast
  and fluid at any size, but DC colour only: no view-dependent colour.
- "server": the server renders every browser's camera with the training renderer (full
  SH; edgs.app.server_render) and streams the frames, at reduced resolution while the
  camera moves and sharp when it stops. Exact colours; speed is that of the CPU rasteriser
  (docs/performance.md, "Viewer").

Training cameras are drawn as frustums with thumbnails; it serves on a local address.

For the trainer (`edgs train --viewer`)::

    viewer = LiveViewer(port=8080, scene=scene)      # prints the URL
    ...
    if step % 100 == 0:
        viewer.update(gaussians, step)               # gaussians in the scene's world frame
    ...
    viewer.close()

`update` may be called from the training loop's thread; it copies the tensors (detached,
to CPU) and returns after queueing the message, so its cost is the conversion only.
"""
from __future__ import annotations

import math
import socket
import time
from pathlib import Path

import numpy as np

from edgs.errors import EdgsError
from edgs.gaussians import SH_C0
from edgs.rotations import quat_to_rotmat

RENDER_MODES = ("splats", "server")


def splat_arrays(gaussians, max_splats: int | None = None, seed: int = 0) -> dict[str, np.ndarray]:
    """viser's Gaussian arrays from edgs Gaussians (world frame).

    Returns centers (N, 3), covariances (N, 3, 3) = R diag(s^2) R^T with R from the
    normalised wxyz quaternion and s = exp(log_scales), rgbs (N, 3) in [0, 1] from the DC
    SH term (browsers show view-independent colour), opacities (N, 1) = sigmoid(logit).
    All float32. With `max_splats`, a random subset of that many is returned.
    """
    import torch

    with torch.no_grad():
        g = gaussians.detach().to("cpu") if hasattr(gaussians, "detach") else gaussians
        n = int(g.means.shape[0])
        index = None
        if max_splats is not None and n > max_splats:
            gen = torch.Generator().manual_seed(seed)
            index = torch.randperm(n, generator=gen)[:max_splats].sort().values
        pick = (lambda t: t) if index is None else (lambda t: t[index])
        rotations = quat_to_rotmat(pick(g.quats).double())
        variances = torch.exp(2.0 * pick(g.log_scales).double())
        covariances = rotations @ torch.diag_embed(variances) @ rotations.transpose(1, 2)
        rgbs = (pick(g.sh0)[:, 0, :].double() * SH_C0 + 0.5).clamp(0.0, 1.0)
        opacities = torch.sigmoid(pick(g.opacity_logits).double())[:, None]
        return {
            "centers": pick(g.means).double().numpy().astype(np.float32),
            "covariances": covariances.numpy().astype(np.float32),
            "rgbs": rgbs.numpy().astype(np.float32),
            "opacities": opacities.numpy().astype(np.float32),
        }


def as_gaussians(value):
    """edgs Gaussians from Gaussians or a trainer ParameterDict / dict of raw tensors."""
    from edgs.gaussians import Gaussians

    if isinstance(value, Gaussians):
        return value
    try:
        return Gaussians(
            means=value["means"].detach(), quats=value["quats"].detach(), log_scales=value["scales"].detach(),
            opacity_logits=value["opacities"].detach(), sh0=value["sh0"].detach(), shN=value["shN"].detach(),
        )
    except (KeyError, TypeError) as exc:
        raise EdgsError(f"viewer: cannot show {type(value).__name__} (expected Gaussians or trainer params)") from exc


def matrix_to_wxyz(rotation: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) wxyz quaternion (scipy does the numerics)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(rotation, np.float64)).as_quat()
    return np.array([w, x, y, z])


def _thumbnail(scene, index: int, side: int) -> np.ndarray | None:
    """A small uint8 RGB copy of camera `index`'s image, or None.

    Read from the file at reduced resolution when there is one (so that showing a
    large scene does not decode and cache every full image), else from the scene.
    """
    import cv2

    camera = scene.cameras[index]
    try:
        rgb = None
        path = getattr(camera, "image_path", None)
        if path is not None and Path(path).is_file():
            bgr = cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_4)
            if bgr is not None:
                rgb = bgr[..., ::-1].astype(np.float32) / 255.0
        if rgb is None and scene.image_loader is not None:
            rgb = scene.image(index)
        if rgb is None:
            return None
        s = side / max(rgb.shape[:2])
        small = cv2.resize(np.ascontiguousarray(rgb), None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        return (np.clip(small, 0, 1) * 255 + 0.5).astype(np.uint8)
    except Exception:  # a thumbnail is decoration; never fail the viewer for it
        return None


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on `host` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


class LiveViewer:
    """A viser server showing one set of splats (replaced by `update`) and the cameras.

    Args:
        host: address to listen on; 127.0.0.1 (this machine only) by default.
        port: TCP port; 0 picks a free one.
        scene: optional edgs Scene whose cameras are drawn as frustums (thumbnails when
            `thumbnails` and the scene has images).
        max_splats: show at most this many (random subset) to keep the browser fluid
            ("splats" mode; "server" renders all of them).
        render: "splats" (the browser draws DC-colour splats) or "server" (full-SH frames
            rendered here, see the module docstring).
        background: RGB in [0, 1] behind the Gaussians in "server" mode (the run's).
        verbose: print the URL.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        scene=None,
        max_splats: int | None = 1_000_000,
        thumbnails: bool = True,
        verbose: bool = True,
        render: str = "splats",
        background=(0.0, 0.0, 0.0),
    ):
        import viser

        if render not in RENDER_MODES:
            raise EdgsError(f"viewer: render must be one of {', '.join(RENDER_MODES)}, got '{render}'")

        if port == 0:
            port = free_port(host)
        try:
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        except OSError as exc:
            raise EdgsError(f"viewer: cannot listen on {host}:{port} ({exc})") from exc
        self.host = host
        self.port = int(self.server.get_port())
        self.max_splats = max_splats
        self._splats = None
        self._step_text = self.server.gui.add_text("step", initial_value="-", disabled=True)
        self._count_text = self.server.gui.add_text("gaussians", initial_value="0", disabled=True)
        self.num_updates = 0
        self.render_mode = render
        self.renderer = None
        if render == "server":
            from edgs.app.server_render import ServerRenderer

            self._frame_text = self.server.gui.add_text("frame", initial_value="-", disabled=True)
            self.renderer = ServerRenderer(self.server, background=background, on_frame=self._show_frame)
        if scene is not None:
            self.add_cameras(scene, thumbnails=thumbnails)
        if verbose:
            print(f"viewer: open {self.url} in a browser", flush=True)
            if host not in ("127.0.0.1", "localhost", "::1"):
                print(f"viewer: listening on {host}, so other machines on the network can connect", flush=True)

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.port}"

    def update(self, gaussians, step: int | None = None) -> None:
        """Show these Gaussians instead of the previous ones.

        `gaussians`: edgs Gaussians, or the trainer's ParameterDict (means, quats, scales =
        log scales, opacities = logits, sh0, shN), in the same frame as the cameras shown.
        """
        if self.renderer is not None:
            self.renderer.set_gaussians(gaussians)
            self._count_text.value = str(len(gaussians) if hasattr(gaussians, "means") else len(gaussians["means"]))
        else:
            gaussians = as_gaussians(gaussians)
            arrays = splat_arrays(gaussians, self.max_splats)
            self._splats = self.server.scene.add_gaussian_splats("/splats", **arrays)
            self._count_text.value = f"{len(arrays['centers'])}" + (
                f" of {len(gaussians)}" if len(arrays["centers"]) < len(gaussians) else ""
            )
        self._step_text.value = "-" if step is None else str(int(step))
        self.num_updates += 1

    def _show_frame(self, client_id: int, frame) -> None:
        state = "moving" if frame.moving else "still"
        self._frame_text.value = f"{frame.camera.width}x{frame.camera.height} in {1000 * frame.seconds:.0f} ms ({state})"

    def set_background(self, rgb) -> None:
        """Colour behind the Gaussians in "server" mode (RGB in [0, 1])."""
        if self.renderer is not None:
            self.renderer.background = np.asarray(rgb, dtype=np.float32).reshape(3)

    def callback(self, every: int = 100):
        """fn(step, params) for edgs.train.trainer.Trainer(callbacks=[...]): update every N steps."""
        every = max(1, int(every))

        def on_step(step: int, params) -> None:
            if step % every == 0 or step == 1:
                self.update(params, step)

        return on_step

    def add_cameras(self, scene, thumbnails: bool = True, thumbnail_side: int = 96, max_thumbnails: int = 300) -> None:
        """Frustums of the cameras of `scene` (a Scene, or a list of Cameras) with image
        thumbnails when the scene has images; train cameras blue, test cameras orange."""
        if isinstance(scene, (list, tuple)):
            cameras, scene, thumbnails = list(scene), None, False
        else:
            cameras = scene.cameras
        if not cameras:
            return
        centers = np.stack([c.center for c in cameras])
        spread = float(np.linalg.norm(centers - centers.mean(0), axis=1).max()) or 1.0
        frustum_scale = 0.08 * spread
        test = set(getattr(scene, "test_ids", []) or [])
        from edgs.app.camera_paths import focus_point, up_vector

        up = up_vector(cameras)
        target = focus_point(cameras)
        self.server.scene.set_up_direction(tuple(float(v) for v in up))
        self.look_at(target, target + 1.3 * (centers[0] - target), up)
        for index, camera in enumerate(cameras):
            image = None
            if thumbnails and index < max_thumbnails:
                image = _thumbnail(scene, index, thumbnail_side)
            c2w = camera.camera_to_world
            self.server.scene.add_camera_frustum(
                f"/cameras/{index:05d}",
                fov=2.0 * math.atan(camera.height / (2.0 * camera.fy)),
                aspect=camera.width / camera.height,
                scale=frustum_scale,
                thickness=0.01 * frustum_scale,
                color=(230, 120, 20) if index in test else (30, 60, 160),
                image=image,
                wxyz=matrix_to_wxyz(c2w[:3, :3]),
                position=c2w[:3, 3],
            )

    def look_at(self, target: np.ndarray, position: np.ndarray, up: np.ndarray | None = None) -> None:
        """Initial (and reset) view of newly connected browsers."""
        camera = self.server.initial_camera
        camera.position = tuple(float(v) for v in position)
        camera.look_at = tuple(float(v) for v in target)
        if up is not None:
            camera.up = tuple(float(v) for v in up)

    def wait_for_client(self, timeout: float = 30.0) -> bool:
        """Block until a browser is connected (True) or `timeout` seconds pass (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.server.get_clients():
                return True
            time.sleep(0.1)
        return False

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
        self.server.stop()

    def __enter__(self) -> "LiveViewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def serve(
    gaussians,
    scene=None,
    host: str = "127.0.0.1",
    port: int = 8080,
    max_splats: int | None = 1_000_000,
    seconds: float | None = None,
    cameras=None,
    render: str = "splats",
    background=(0.0, 0.0, 0.0),
) -> None:
    """Show `gaussians` (and `scene`'s cameras, or `cameras`) until Ctrl-C (or for `seconds`);
    render / background: see LiveViewer."""
    viewer = LiveViewer(host=host, port=port, scene=scene, max_splats=max_splats, render=render,
                        background=background)
    try:
        viewer.update(gaussians)
        if scene is None and cameras:
            viewer.add_cameras(list(cameras))
        elif scene is None and len(gaussians):
            means = gaussians.means.detach().cpu().double().numpy()
            centre = np.median(means, axis=0)
            radius = float(np.percentile(np.linalg.norm(means - centre, axis=1), 90)) or 1.0
            direction = np.array([1.0, 1.0, 0.7]) / np.linalg.norm([1.0, 1.0, 0.7])
            viewer.look_at(centre, centre + 3.0 * radius * direction, np.array([0.0, 0.0, 1.0]))
        print("viewer: press Ctrl-C to stop", flush=True)
        _stop_on_sigterm()
        deadline = None if seconds is None else time.monotonic() + seconds
        while deadline is None or time.monotonic() < deadline:
            time.sleep(0.5)
    finally:
        viewer.close()


def _stop_on_sigterm() -> None:
    """Treat SIGTERM like Ctrl-C (a clean shutdown instead of a native library's crash report)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        def handler(signum, frame):
            raise KeyboardInterrupt

        signal.signal(signal.SIGTERM, handler)


def find_ply(path: str | Path) -> Path:
    """The splat .ply of a run folder (DIR/point_cloud.ply, newest point_cloud/iteration_N) or a .ply itself."""
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() != ".ply":
            raise EdgsError(f"{path}: not a .ply file or a run folder")
        return path
    if not path.is_dir():
        raise EdgsError(f"{path}: no such run folder or .ply file")
    direct = path / "point_cloud.ply"
    if direct.is_file():
        return direct
    iterations = sorted(
        path.glob("point_cloud/iteration_*/point_cloud.ply"),
        key=lambda p: int(p.parent.name.split("_")[-1]) if p.parent.name.split("_")[-1].isdigit() else -1,
    )
    if iterations:
        return iterations[-1]
    others = sorted(path.glob("*.ply"))
    if others:
        return others[0]
    raise EdgsError(f"{path}: no point_cloud.ply in this run folder")
