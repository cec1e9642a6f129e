"""`edgs run`: photos, a video or a posed scene in; a trained splat, metrics and a video out.

The settings come from edgs.app.plan (on a CPU: a 10-minute budget, ~512 px training images, an init
sized to them; on CUDA the paper's), printed at the start and recorded in RUN/run_summary.json.
Stages (each printed as it starts with the time used and left, with a summary at the end):

1. poses: a scene folder that load_scene reads is used as it is; a folder of photos or a
   video goes through SfM (edgs.scene.sfm / edgs.app.video) into RUN/scene, and the camera path is
   checked for rotation-only stretches (edgs.app.capture_check);
2. init + train + evaluate: edgs.train.trainer.train (EDGS init by default) under what is left of the
   budget, writing RUN/point_cloud.ply, RUN/metrics.json (every 8th view held out), RUN/config.yaml, ...;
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


def sfm_from_input(source: str | Path, out_dir: str | Path, config=None, num_frames: int = 60,
                   frame_side: int | None = None):
    """SfM on a folder of photos or a video file (frames picked by sharpness along the image motion,
    saved at long side `frame_side` when given)."""
    from edgs.app.video import VIDEO_EXTENSIONS, is_video, sfm_from_video
    from edgs.scene.sfm import run_sfm

    source = Path(source)
    if not source.exists():
        raise SceneError(f"{source}: no such file or folder")
    if source.is_dir():
        return run_sfm(source, out_dir, config, source=source)
    if not is_video(source):
        raise SceneError(f"{source}: not a folder of photos or a video file ({', '.join(VIDEO_EXTENSIONS)})")
    return sfm_from_video(source, out_dir, config, num_frames, max_side=frame_side)


class RunClock:
    """The whole run's clock: stage headers with the time used and, under a budget, the time left."""

    def __init__(self, budget_seconds: float | None, total_stages: int, started: float | None = None):
        self.budget = budget_seconds
        self.total = total_stages
        self.start = time.perf_counter() if started is None else started  # time.perf_counter() units
        self.seconds: dict[str, float] = {}

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def left(self) -> float | None:
        return None if self.budget is None else self.budget - self.elapsed()

    def stage(self, number: int, text: str) -> None:
        from edgs.train.budget import format_duration

        clock = f"{format_duration(self.elapsed())} used"
        if self.budget is not None:
            clock += f", {format_duration(max(0.0, self.left()))} of {format_duration(self.budget)} left"
        print(f"\n== [{number}/{self.total}] {text}  ({clock})", flush=True)


def run_pipeline(source: str | Path, out: str | Path, train_config, sfm_config=None, plan=None,
                 scene_format: str | None = None, video_path: str | None = "orbit", fps: float = 30.0,
                 progress: bool = True, started: float | None = None) -> dict:
    """The whole pipeline; returns a summary dict (also printed by the CLI and written to
    RUN/run_summary.json). train_config: a TrainConfig (its scene and out are set here); plan: an
    edgs.app.plan.RunPlan (default: the plan for the machine's device); started: time.perf_counter() at
    which the budget's clock began (default: now; the CLI passes its process start)."""
    from edgs.app.plan import plan_run
    from edgs.device import pick_device
    from edgs.io.files import write_json

    source, out = Path(source).absolute(), Path(out).absolute()
    if not source.exists():
        raise SceneError(f"{source}: no such file or folder")
    device = pick_device(train_config.device)
    plan = plan or plan_run(device.type)
    out.mkdir(parents=True, exist_ok=True)
    clock = RunClock(plan.budget_seconds, 3 if video_path else 2, started)
    print("run plan:\n  " + "\n  ".join(plan.lines()), flush=True)
    summary: dict = {"input": str(source), "run": str(out), "plan": plan.as_dict()}

    scene_dir, scene_format = _poses(source, out, sfm_config, plan, scene_format, clock, summary)
    config = _train_config(train_config, scene_dir, scene_format, out, plan, clock, video_path)
    summary["plan"] = plan.as_dict()  # with the init size chosen for the images
    clock.stage(2, "init + train + evaluate")
    metrics = _train(config, progress, clock)
    summary["metrics"] = {"test": metrics.get("test"), "num_gaussians": metrics.get("num_gaussians"),
                          "steps": metrics.get("steps"), "num_test_views": metrics.get("num_test_views"),
                          "time_budget": metrics.get("time_budget")}
    summary["ply"] = str(out / "point_cloud.ply")
    if video_path:
        from edgs.app.render_video import render_run

        clock.stage(3, f"video: {video_path} path, {plan.video_frames} frames")
        t0 = time.perf_counter()
        result = render_run(out, path=video_path, out=out / "video.mp4", frames=plan.video_frames, fps=fps,
                            device=str(device), progress=progress)
        clock.seconds["video"] = time.perf_counter() - t0
        summary["video"] = result["video"]
    clock.seconds["total"] = clock.elapsed()
    summary["seconds"] = clock.seconds
    write_json(out / "run_summary.json", summary)
    return summary


def _poses(source: Path, out: Path, sfm_config, plan, scene_format, clock: RunClock, summary: dict):
    """Stage 1: the scene folder (the input when it is posed, else RUN/scene from SfM) and its format."""
    import dataclasses

    from edgs.scene.sfm import SfmConfig

    if has_poses(source, scene_format):
        clock.stage(1, f"poses: {source} is a posed scene; no SfM needed")
        return source, scene_format
    clock.stage(1, f"poses: frames + structure from motion on {source.name}")
    t0 = time.perf_counter()
    sfm_config = dataclasses.replace(sfm_config or SfmConfig(), max_image_size=plan.sift_max_image_size)
    if sfm_config.matcher == "auto" and not source.is_dir():
        sfm_config = dataclasses.replace(sfm_config, matcher=plan.video_matcher)
    frame_side = plan.sift_max_image_size if plan.device == "cpu" else None
    report = sfm_from_input(source, out / "scene", sfm_config, plan.num_frames, frame_side)
    print(report.summary(), flush=True)
    clock.seconds["frames"] = max(0.0, time.perf_counter() - t0 - report.seconds)
    clock.seconds["sfm"] = report.seconds
    summary["sfm"] = {"registered": report.num_registered, "images": report.num_images,
                      "reprojection_error_px": report.mean_reprojection_error_px}
    summary["capture"] = _capture_check(out / "scene")
    return out / "scene", "colmap"


def _capture_check(scene_dir: Path) -> dict:
    """Rotation-only / low-parallax stretches of the registered cameras (printed as warnings)."""
    from edgs.app.capture_check import capture_report
    from edgs.scene import load_scene

    scene = load_scene(scene_dir, format="colmap")
    order = sorted(range(len(scene.cameras)), key=lambda i: scene.cameras[i].name)
    points = scene.points if scene.points is not None else []
    report = capture_report([scene.cameras[i] for i in order], points)
    for line in report["warnings"]:
        print(f"warning: {line}", flush=True)
    return report


def _train_config(train_config, scene_dir: Path, scene_format, out: Path, plan, clock: RunClock, video_path):
    """The TrainConfig of the run: resolution, init size and time budget from the plan (the user's wins)."""
    import dataclasses

    from edgs.app.plan import data_factor_for, init_size_for
    from edgs.scene import load_scene

    config = dataclasses.replace(train_config, scene=str(scene_dir), out=str(out),
                                 scene_format=scene_format or train_config.scene_format)
    scene = load_scene(scene_dir, format=config.scene_format or None, data_factor=config.data_factor)
    width, height = scene.cameras[0].width, scene.cameras[0].height
    if config.data_factor is None and plan.long_side:
        factor = data_factor_for(width, height, plan.long_side)
        config = dataclasses.replace(config, data_factor=factor)
        width, height = round(width / factor), round(height / factor)
        plan.reasons["data_factor"] = f"{factor} (training at {width}x{height})"
    refs, samples = init_size_for(plan, width, height, len(scene.train_ids))
    edgs = dict(config.init.edgs)
    edgs.update({k: v for k, v in (("num_references", refs), ("samples_per_reference", samples)) if v is not None})
    config = dataclasses.replace(config, init=dataclasses.replace(config.init, edgs=edgs))
    if plan.budget_seconds is not None:  # the trainer measures a render and keeps time for the video too
        config = dataclasses.replace(config, time_budget=f"{max(30.0, clock.left()):.0f}s",
                                     time_budget_renders=plan.video_frames if video_path else 0)
    return config


def _train(config, progress: bool, clock: RunClock) -> dict:
    from edgs.train.trainer import train

    metrics = train(config, progress=progress)
    seconds = metrics.get("seconds", {})
    stages = seconds.get("stages", {})
    clock.seconds["init"] = seconds.get("init", 0.0)
    clock.seconds["training"] = seconds.get("train", 0.0)
    clock.seconds["evaluation"] = stages.get("eval", 0.0) + stages.get("export", 0.0)
    return metrics


def print_summary(summary: dict) -> None:
    """Where the result is, how good it is on the held-out frames and where the time went."""
    print("\n== summary")
    if "sfm" in summary:
        s = summary["sfm"]
        print(f"  SfM      : {s['registered']}/{s['images']} images registered, "
              f"reprojection error {s['reprojection_error_px']:.3f} px")
    for line in (summary.get("capture") or {}).get("warnings", []):
        print(f"  capture  : {line}")
    metrics = summary.get("metrics", {})
    test = metrics.get("test") or {}
    fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
    held = metrics.get("num_test_views")
    print(f"  held out : PSNR {fmt(test.get('psnr'), '.2f')} dB, SSIM {fmt(test.get('ssim'), '.4f')}, "
          f"LPIPS {fmt(test.get('lpips'), '.4f')} on {held if held is not None else '?'} views never trained on "
          "(every 8th)")
    print(f"  splats   : {metrics.get('num_gaussians')} Gaussians after {metrics.get('steps')} steps -> {summary['ply']}")
    if summary.get("video"):
        print(f"  video    : {summary['video']}")
    secs = dict(summary.get("seconds", {}))
    total = secs.pop("total", None)
    print("  time     : " + ", ".join(f"{k} {v:.1f} s" for k, v in secs.items())
          + (f" (total {total:.1f} s)" if total is not None else ""))
    print(f"  look at it: edgs view {summary['run']}")
