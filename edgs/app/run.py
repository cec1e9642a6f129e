"""`edgs run`: photos, a video or a posed scene in; a trained splat, metrics and a video out.

Stages (each printed as it starts, with a summary at the end):

1. poses: a scene folder that load_scene reads is used as it is; a folder of photos or a
   video goes through SfM (edgs.scene.sfm / edgs.app.video) into RUN/scene;
2. init + train + evaluate: edgs.train.trainer.train (EDGS init by default), writing
   RUN/point_cloud.ply, RUN/metrics.json, RUN/config.yaml, ...;
3. video: an orbit of the result rendered to RUN/video.mp4 (edgs.app.render_video).
"""
from __future__ import annotations

import time
from pathlib import Path

from edgs.errors import SceneError


def has_poses(path: str | Path, format: str | None = None) -> bool:
    """True when `path` is a scene folder that load_scene reads (it has cameras)."""
    from edgs.scene import detect_format, load_scene

    path = Path(path)
    if not path.is_dir():
        return False
    try:
        if format is None:
            return detect_format(path) is not None
        load_scene(path, format=format)
        return True
    except SceneError:
        return False


def sfm_from_input(source: str | Path, out_dir: str | Path, config=None, num_frames: int = 60):
    """SfM on a folder of photos or a video file (frames picked by sharpness)."""
    from edgs.app.video import VIDEO_EXTENSIONS, is_video, sfm_from_video
    from edgs.scene.sfm import run_sfm

    source = Path(source)
    if not source.exists():
        raise SceneError(f"{source}: no such file or folder")
    if source.is_dir():
        return run_sfm(source, out_dir, config, source=source)
    if not is_video(source):
        raise SceneError(f"{source}: not a folder of photos or a video file ({', '.join(VIDEO_EXTENSIONS)})")
    return sfm_from_video(source, out_dir, config, num_frames)


def _stage(number: int, total: int, text: str) -> None:
    print(f"\n== [{number}/{total}] {text}", flush=True)


def run_pipeline(
    source: str | Path,
    out: str | Path,
    train_config,
    sfm_config=None,
    num_frames: int = 60,
    scene_format: str | None = None,
    video_path: str | None = "orbit",
    video_frames: int = 120,
    fps: float = 30.0,
    progress: bool = True,
) -> dict:
    """The whole pipeline; returns a summary dict (also printed by the CLI).

    train_config: a TrainConfig; its `scene` and `out` are set here.
    """
    import dataclasses

    from edgs.device import pick_device
    from edgs.train.trainer import train

    source, out = Path(source).absolute(), Path(out).absolute()
    if not source.exists():
        raise SceneError(f"{source}: no such file or folder")
    out.mkdir(parents=True, exist_ok=True)
    total = 3 if video_path else 2
    timings = {}
    summary: dict = {"input": str(source), "run": str(out)}

    start = time.perf_counter()
    if has_poses(source, scene_format):
        _stage(1, total, f"poses: {source} is a posed scene; no SfM needed")
        scene_dir = source
    else:
        _stage(1, total, f"poses: structure from motion on {source.name}")
        scene_dir = out / "scene"
        report = sfm_from_input(source, scene_dir, sfm_config, num_frames)
        print(report.summary(), flush=True)
        summary["sfm"] = {"registered": report.num_registered, "images": report.num_images,
                          "reprojection_error_px": report.mean_reprojection_error_px}
        scene_format = "colmap"
    timings["poses"] = time.perf_counter() - start

    _stage(2, total, "init + train + evaluate")
    start = time.perf_counter()
    config = dataclasses.replace(train_config, scene=str(scene_dir), out=str(out),
                                 scene_format=scene_format or train_config.scene_format)
    metrics = train(config, progress=progress)
    timings["train"] = time.perf_counter() - start
    summary["metrics"] = {"test": metrics.get("test"), "num_gaussians": metrics.get("num_gaussians"),
                          "steps": metrics.get("steps")}
    summary["ply"] = str(out / "point_cloud.ply")

    if video_path:
        from edgs.app.render_video import render_run

        _stage(3, total, f"video: {video_path} path, {video_frames} frames")
        start = time.perf_counter()
        result = render_run(out, path=video_path, out=out / "video.mp4", frames=video_frames, fps=fps,
                            device=str(pick_device(config.device)),
                            progress=progress)
        timings["video"] = time.perf_counter() - start
        summary["video"] = result["video"]
    summary["seconds"] = timings
    return summary


def print_summary(summary: dict) -> None:
    print("\n== summary")
    if "sfm" in summary:
        s = summary["sfm"]
        print(f"  SfM      : {s['registered']}/{s['images']} images registered, "
              f"reprojection error {s['reprojection_error_px']:.3f} px")
    metrics = summary.get("metrics", {})
    test = metrics.get("test") or {}
    fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
    print(f"  test     : PSNR {fmt(test.get('psnr'), '.2f')} dB, SSIM {fmt(test.get('ssim'), '.4f')}, "
          f"LPIPS {fmt(test.get('lpips'), '.4f')}")
    print(f"  splats   : {metrics.get('num_gaussians')} Gaussians after {metrics.get('steps')} steps -> {summary['ply']}")
    if summary.get("video"):
        print(f"  video    : {summary['video']}")
    secs = summary.get("seconds", {})
    print("  time     : " + ", ".join(f"{k} {v:.1f} s" for k, v in secs.items()))
    print(f"  look at it: edgs view {summary['run']}")

