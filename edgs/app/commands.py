"""`edgs sfm`, `edgs run`, `edgs view` and `edgs render`."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from edgs.errors import EdgsError


def _add_sfm_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("structure from motion")
    g.add_argument("--frames", type=int, default=None,
                   help="video input: number of frames to pick (default: 60; `edgs run` on a CPU: 40)")
    g.add_argument("--matcher", default="auto", choices=["auto", "exhaustive", "sequential"],
                   help="feature matching (auto: exhaustive for small photo sets, sequential for videos)")
    g.add_argument("--mapper", default="incremental", choices=["incremental", "global"],
                   help="incremental (COLMAP) or global (GLOMAP: global positioning, often faster on many frames)")
    g.add_argument("--max-image-size", type=int, default=None,
                   help="longest side SIFT sees (default: 1600; `edgs run` on a CPU: 1024, and video frames are "
                        "saved at that size)")
    g.add_argument("--max-features", type=int, default=8192, help="SIFT features per image (default 8192)")
    g.add_argument("--dsp", action="store_true", help="domain-size-pooled SIFT (weak texture; slower)")
    g.add_argument("--peak-threshold", type=float, default=0.0066667,
                   help="SIFT contrast threshold; lower finds more features on weak texture")
    g.add_argument("--camera-model", default="SIMPLE_RADIAL",
                   help="COLMAP camera model (SIMPLE_RADIAL, OPENCV, PINHOLE, ...)")
    g.add_argument("--camera-params", default="", help="known intrinsics in the model's COLMAP order, comma separated")
    g.add_argument("--refine-principal-point", action="store_true",
                   help="let bundle adjustment move the principal point (off in COLMAP by default)")
    g.add_argument("--per-image-camera", action="store_true", help="one camera per image instead of a shared one")
    g.add_argument("--min-registered", type=int, default=3, help="fail when fewer images register (default 3)")
    g.add_argument("--threads", type=int, default=-1, help="pycolmap threads (default: all cores)")
    g.add_argument("--sfm-seed", type=int, default=0, help="random seed of RANSAC and mapping")


def _sfm_config(args):
    from edgs.scene.sfm import SfmConfig

    for name in ("frames", "max_image_size", "max_features", "min_registered"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise EdgsError(f"--{name.replace('_', '-')} must be at least 1")
    return SfmConfig(
        max_image_size=args.max_image_size or SfmConfig.max_image_size, max_num_features=args.max_features, domain_size_pooling=args.dsp,
        peak_threshold=args.peak_threshold, matcher=args.matcher, mapper=args.mapper, camera_model=args.camera_model,
        camera_params=args.camera_params, refine_principal_point=args.refine_principal_point,
        single_camera=not args.per_image_camera, min_registered=args.min_registered, num_threads=args.threads,
        seed=args.sfm_seed,
    )


def add_parser(subparsers) -> None:
    from edgs.train.commands import _add_common as add_train_options

    sfm = subparsers.add_parser("sfm", help="poses from photos or a video (pycolmap SfM) -> COLMAP scene")
    sfm.add_argument("input", help="folder of photos, a video file, or (with --known-poses) a posed scene")
    sfm.add_argument("--out", required=True, help="output scene folder (images/, sparse/0/, sfm_report.json)")
    sfm.add_argument("--known-poses", action="store_true",
                     help="INPUT already has poses: only triangulate sparse points with the poses fixed")
    sfm.add_argument("--format", default=None, help="--known-poses: scene format of INPUT (default: detect it)")
    sfm.add_argument("--data-factor", type=int, default=None,
                     help="--known-poses: image downscale factor (default: 1, or the largest images_N/ of a "
                          "COLMAP / LLFF scene without images/)")
    sfm.add_argument("--json", action="store_true", help="print the report as JSON")
    _add_sfm_options(sfm)
    sfm.set_defaults(func=cmd_sfm)

    run = subparsers.add_parser("run", help="photos/video/scene -> SfM -> init -> train -> evaluate -> .ply + video")
    run.add_argument("input", help="folder of photos, a video file, or a posed scene folder")
    run.add_argument("--out", required=True, help="run folder")
    run.add_argument("--format", default=None, help="scene format when INPUT is a posed scene (default: detect it)")
    run.add_argument("--video-path", default="orbit", choices=["orbit", "spiral", "train", "none"],
                     help="camera path of the result video (none: no video)")
    run.add_argument("--video-frames", type=int, default=None,
                     help="frames of the result video (default: 120; on a CPU 90)")
    run.add_argument("--fps", type=float, default=30.0, help="frame rate of the result video")
    _add_sfm_options(run)
    add_train_options(run.add_argument_group("training"))
    run.set_defaults(func=cmd_run)

    view = subparsers.add_parser("view", help="browser viewer (viser) of a run's splats and cameras")
    view.add_argument("path", help="run folder or .ply file")
    view.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1, this machine only)")
    view.add_argument("--port", type=int, default=8080, help="port (0: any free port)")
    view.add_argument("--render", default="splats", choices=["splats", "server"],
                      help="splats: the browser draws the Gaussians (fast, DC colour only); server: rendered here "
                           "with full SH by the training renderer, streamed (reduced while moving, sharp when still)")
    view.add_argument("--max-splats", type=int, default=1_000_000, help="--render splats: show at most this many")
    view.add_argument("--no-cameras", action="store_true", help="do not draw the training cameras")
    view.add_argument("--seconds", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    view.set_defaults(func=cmd_view)

    render = subparsers.add_parser("render", help="render a run along a camera path to an mp4 (+ PNG frames)")
    render.add_argument("run_dir", help="run folder (point_cloud.ply + config.yaml or cameras.json)")
    render.add_argument("--path", default="orbit", choices=["orbit", "spiral", "train"], help="camera path")
    render.add_argument("--out", default=None, help="video file (default RUN_DIR/<path>.mp4)")
    render.add_argument("--frames", type=int, default=120, help="frames of the video")
    render.add_argument("--fps", type=float, default=30.0, help="frame rate")
    render.add_argument("--png-dir", default=None, help="also write the frames as PNG files here (default: no PNGs)")
    render.add_argument("--width", type=int, default=None, help="frame width (default: the training cameras')")
    render.add_argument("--height", type=int, default=None, help="frame height (default: the training cameras')")
    render.add_argument("--device", default="auto", help="auto | cpu | cuda")
    render.add_argument("--background", default=None, help="r,g,b in [0, 1] (default: the scene's)")
    render.set_defaults(func=cmd_render)


def cmd_sfm(args) -> int:
    from edgs.app.run import sfm_from_input
    from edgs.scene import load_scene
    from edgs.scene.sfm import triangulate_known_poses

    config = _sfm_config(args)
    if args.known_poses:
        scene = load_scene(args.input, format=args.format, data_factor=args.data_factor)
        report = triangulate_known_poses(scene, args.out, config, source=args.input)
    else:
        report = sfm_from_input(args.input, args.out, config, num_frames=args.frames or 60)
    if args.json:
        from dataclasses import asdict

        print(json.dumps(asdict(report)))
    else:
        print(report.summary())
        print(f"scene written to {args.out} (train with: edgs train {args.out} --out RUN)")
    return 0


def cmd_run(args) -> int:
    from edgs.app.plan import plan_run
    from edgs.app.run import print_summary, run_pipeline
    from edgs.device import pick_device
    from edgs.timing import process_seconds
    from edgs.train.budget import parse_duration
    from edgs.train.commands import config_from_args

    if args.video_frames is not None and args.video_frames < 1:
        raise EdgsError("--video-frames must be at least 1")
    args_for_train = argparse.Namespace(**{k: v for k, v in vars(args).items() if k not in ("input", "out", "format")})
    train_config = config_from_args(args_for_train)
    budget = None  # not given: the plan's
    if args.time_budget is not None:
        budget = parse_duration(train_config.time_budget) if train_config.time_budget else 0  # 0: no budget
    user = {"budget_seconds": budget, "num_frames": args.frames, "sift_max_image_size": args.max_image_size,
            "video_frames": args.video_frames, "num_references": args.init_refs,
            "samples_per_reference": args.init_samples}
    plan = plan_run(pick_device(train_config.device).type, user)
    summary = run_pipeline(
        args.input, args.out, train_config, sfm_config=_sfm_config(args), plan=plan, scene_format=args.format,
        video_path=None if args.video_path == "none" else args.video_path, fps=args.fps,
        progress=not getattr(args, "quiet", False), started=time.perf_counter() - process_seconds(),
    )
    print_summary(summary)
    return 0


def cmd_view(args) -> int:
    from edgs.app.render_video import load_run
    from edgs.app.viewer import serve

    data = load_run(args.path, load_scene=not args.no_cameras)
    scene = None if args.no_cameras else data.scene
    print(f"viewer: {len(data.gaussians)} Gaussians from {data.ply}")
    serve(data.gaussians, scene=scene, host=args.host, port=args.port, max_splats=args.max_splats,
          seconds=args.seconds, cameras=None if args.no_cameras or scene is not None else data.cameras,
          render=args.render, background=data.background)
    return 0


def cmd_render(args) -> int:
    from edgs.app.render_video import render_run
    from edgs.device import pick_device

    background = None
    if args.background:
        try:
            background = [float(x) for x in args.background.split(",")]
        except ValueError as exc:
            raise EdgsError(f"--background: expected r,g,b numbers, got '{args.background}'") from exc
        if len(background) != 3:
            raise EdgsError(f"--background: expected 3 numbers, got '{args.background}'")
    if args.frames < 1 or args.fps <= 0:
        raise EdgsError("--frames must be at least 1 and --fps positive")
    for name in ("width", "height"):
        if getattr(args, name) is not None and getattr(args, name) < 2:
            raise EdgsError(f"--{name} must be at least 2")
    out = Path(args.out) if args.out else Path(args.run_dir) / f"{args.path}.mp4"
    result = render_run(args.run_dir, path=args.path, out=out, frames=args.frames, fps=args.fps,
                        png_dir=args.png_dir, width=args.width, height=args.height, device=str(pick_device(args.device)),
                        background=background)
    print(f"wrote {result['frames']} frames ({result['width']}x{result['height']}, {result['fps']:g} fps, "
          f"{result['path']} path) to {result['video']}" + (f" and {result['png_dir']}" if result["png_dir"] else ""))
    return 0
