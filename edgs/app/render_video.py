"""Render a trained run along a camera path to an mp4 (and optionally PNG frames).

A run folder holds the splats (point_cloud.ply, in the scene's world frame) and says which
scene it was trained on (config.yaml / config.json: `scene`, `scene_format`, `data_factor`),
or lists its cameras itself (cameras.json). Frames are rendered with edgs.render.rasterize
and encoded with imageio-ffmpeg (H.264, yuv420p); outputs appear atomically.
"""
from __future__ import annotations

import json
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edgs.errors import EdgsError
from edgs.io.files import atomic_folder, atomic_path
from edgs.scene.cameras import Camera


@dataclass
class RunData:
    """What a viewer or renderer needs from a run: splats, cameras, background, scene."""

    ply: Path
    gaussians: object  # edgs.gaussians.Gaussians
    cameras: list[Camera]  # training cameras (all cameras when the split is unknown)
    background: np.ndarray
    scene: object | None = None  # edgs Scene when the scene folder could be loaded


def read_run_config(run_dir: Path) -> dict:
    """RUN_DIR/config.yaml or config.json as a dict ({} when there is none)."""
    for name in ("config.yaml", "config.yml", "config.json"):
        path = run_dir / name
        if path.is_file():
            try:
                if path.suffix == ".json":
                    return json.loads(path.read_text())
                import yaml

                return yaml.safe_load(path.read_text()) or {}
            except Exception as exc:
                raise EdgsError(f"{path}: unreadable run configuration ({exc})") from exc
    return {}


def load_run(path: str | Path, load_scene: bool = True) -> RunData:
    """The splats and cameras of a run folder (or of a bare .ply, then without cameras)."""
    from edgs.app.viewer import find_ply
    from edgs.io.ply import read_ply

    path = Path(path)
    ply = find_ply(path)
    try:
        gaussians = read_ply(ply)
    except ValueError as exc:
        raise EdgsError(str(exc)) from exc
    run_dir = path if path.is_dir() else ply.parent
    config = read_run_config(run_dir)
    background = np.zeros(3)
    scene = None
    cameras: list[Camera] = []
    scene_path = config.get("scene") if isinstance(config, dict) else None
    if load_scene and scene_path:
        scene_path = Path(scene_path)
        if not scene_path.is_absolute() and not scene_path.exists():
            scene_path = run_dir / scene_path
        if scene_path.exists():
            from edgs.scene import load_scene as load_scene_folder  # (load_scene is this function's flag)

            scene = load_scene_folder(scene_path, format=config.get("scene_format") or None,
                                      data_factor=config.get("data_factor"))
            cameras = scene.train_cameras or scene.cameras
            background = np.asarray(scene.background, dtype=np.float64)
    if not cameras:
        cameras = _cameras_json(run_dir)
    background = run_background(config.get("background"), scene, background)
    return RunData(ply=ply, gaussians=gaussians, cameras=cameras, background=background, scene=scene)


def run_background(spec, scene, default: np.ndarray) -> np.ndarray:
    """The background the run was trained with: the trainer's `background` setting
    ("auto" | "scene" | "black" | "white" | "r,g,b" or a list), resolved as the trainer does."""
    if spec is None:
        return default
    if isinstance(spec, (list, tuple)):
        return np.asarray(spec, dtype=np.float64).reshape(3)
    text = str(spec).strip().lower()
    if scene is not None:
        from edgs.scene.scene import resolve_background

        return np.asarray(resolve_background(text, scene), dtype=np.float64)
    named = {"black": np.zeros(3), "white": np.ones(3)}
    if text in named:
        return named[text]
    try:
        rgb = np.asarray([float(v) for v in text.split(",")], dtype=np.float64)
        if rgb.shape == (3,):
            return rgb
    except ValueError:
        pass
    return default  # "auto"/"scene" without a loadable scene


def _cameras_json(run_dir: Path) -> list[Camera]:
    path = run_dir / "cameras.json"
    if not path.is_file():
        return []
    from edgs.scene.writers import camera_from_dict

    try:
        data = json.loads(path.read_text())
        items = data["cameras"] if isinstance(data, dict) else data
        return [camera_from_dict(d) for d in items]
    except (ValueError, KeyError, TypeError) as exc:
        raise EdgsError(f"{path}: unreadable cameras ({exc})") from exc


def render_frame(gaussians, camera: Camera, background=(0.0, 0.0, 0.0), device: str = "cpu") -> np.ndarray:
    """(H, W, 3) uint8 image of the Gaussians (world frame) seen by `camera`."""
    import torch

    from edgs.render import rasterize

    g = gaussians
    with torch.no_grad():
        colors, _, _ = rasterize(
            g.means.to(device).float(),
            g.quats.to(device).float(),
            torch.exp(g.log_scales.to(device).float()),
            torch.sigmoid(g.opacity_logits.to(device).float()),
            g.colors.to(device).float(),
            torch.from_numpy(camera.world_to_camera[None]).float().to(device),
            torch.from_numpy(camera.K[None]).float().to(device),
            camera.width,
            camera.height,
            sh_degree=g.sh_degree,
            backgrounds=torch.as_tensor(np.asarray(background, np.float32)).reshape(1, 3).to(device),
        )
    rgb = colors[0, ..., :3].clamp(0.0, 1.0).cpu().numpy()
    return (rgb * 255.0 + 0.5).astype(np.uint8)


def even_size(camera: Camera) -> Camera:
    """H.264 in yuv420p needs even sizes: crop the last row/column (intrinsics unchanged)."""
    import dataclasses

    w, h = camera.width - camera.width % 2, camera.height - camera.height % 2
    if (w, h) == (camera.width, camera.height):
        return camera
    if w < 2 or h < 2:
        raise EdgsError(f"video size {camera.width}x{camera.height} is too small")
    return dataclasses.replace(camera, width=w, height=h)


def write_video(
    gaussians, cameras: list[Camera], out: str | Path, fps: float = 30.0, png_dir: str | Path | None = None,
    background=(0.0, 0.0, 0.0), device: str = "cpu", progress: bool = True,
) -> dict:
    """Render every camera and write an mp4 (and PNGs); both appear atomically.

    Returns {"video", "frames", "width", "height", "fps", "png_dir"}.
    """
    out = Path(out)
    if out.suffix.lower() not in (".mp4", ".mov", ".mkv", ".m4v"):
        raise EdgsError(f"{out}: the video must be an .mp4 (or .mov/.mkv) file")
    cameras = [even_size(c) for c in cameras]
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise EdgsError(f"camera path has frames of different sizes {sorted(sizes)}")
    width, height = sizes.pop()
    png_dir = None if png_dir is None else Path(png_dir)
    with ExitStack() as outputs:  # both are renamed into place when every frame is written
        video_tmp = outputs.enter_context(atomic_path(out))
        frames_tmp = None if png_dir is None else _enter_frame_folder(outputs, png_dir)
        _encode(gaussians.to(device), cameras, video_tmp, frames_tmp, fps, background, device, progress)
    return {"video": str(out), "frames": len(cameras), "width": width, "height": height, "fps": float(fps),
            "png_dir": None if png_dir is None else str(png_dir)}


def _encode(gaussians, cameras: list[Camera], video: Path, frames_dir: Path | None, fps: float, background,
            device: str, progress: bool) -> None:
    """Render each camera into the H.264 file `video` (and frame_XXXXX.png files in `frames_dir`)."""
    import imageio.v2 as imageio
    from tqdm import tqdm

    writer = imageio.get_writer(
        str(video), format="FFMPEG", fps=float(fps), codec="libx264", pixelformat="yuv420p",
        quality=8, macro_block_size=1, ffmpeg_log_level="error",
    )
    try:
        for index, camera in enumerate(tqdm(cameras, desc="rendering", unit="frame", disable=not progress)):
            frame = render_frame(gaussians, camera, background, device)
            writer.append_data(frame)
            if frames_dir is not None:
                imageio.imwrite(frames_dir / f"frame_{index:05d}.png", frame)
    finally:
        writer.close()


def _enter_frame_folder(outputs: ExitStack, png_dir: Path) -> Path:
    """The staging folder of the PNG frames; an existing `png_dir` is replaced only when it holds
    nothing but earlier frames (never user files)."""
    try:
        return outputs.enter_context(atomic_folder(png_dir, may_replace=_only_frames))
    except FileExistsError:
        raise EdgsError(f"{png_dir}: exists and holds other files; PNG frames not written") from None


def _only_frames(folder: Path) -> bool:
    """True when `folder` holds nothing but frame_XXXXX.png files (a previous output)."""
    return all(p.is_file() and p.name.startswith("frame_") and p.suffix == ".png" for p in folder.iterdir())


def render_run(
    run: str | Path, path: str = "orbit", out: str | Path = "video.mp4", frames: int = 120, fps: float = 30.0,
    png_dir: str | Path | None = None, width: int | None = None, height: int | None = None,
    device: str = "cpu", background=None, progress: bool = True,
) -> dict:
    """`edgs render`: the run's splats along an orbit/spiral/train path to a video."""
    from edgs.app.camera_paths import make_path

    data = load_run(run)
    if not data.cameras:
        raise EdgsError(
            f"{run}: the run does not say which cameras it was trained with (no loadable scene in its config, "
            "no cameras.json); cannot build a camera path"
        )
    cameras = sorted(data.cameras, key=lambda c: c.name)
    path_cameras = make_path(path, cameras, frames, width, height)
    bg = data.background if background is None else np.asarray(background, float)
    result = write_video(data.gaussians, path_cameras, out, fps=fps, png_dir=png_dir, background=bg, device=device,
                         progress=progress)
    result["path"] = path
    result["ply"] = str(data.ply)
    return result
