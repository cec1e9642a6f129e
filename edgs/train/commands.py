"""`edgs train`, `edgs eval` and `edgs demo`."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from edgs.errors import EdgsError

# The demo: small enough for <= 5 minutes on 2 slow CPU cores (measured in docs/results.md).
DEMO = {"n_views": 32, "width": 256, "height": 192, "seed": 0, "steps": 2000}
# EDGS init budget of the demo: every training view a reference (the paper: up to 180), 4k samples
# each (the paper: 20k at ~1 MP; at 256x192 the generated texture is resolved, at 128x96 it aliases).
DEMO_INIT = {"num_references": 180, "samples_per_reference": 4000}


def _steps_list(text: str) -> list[int]:
    try:
        return [int(s) for s in text.replace(",", " ").split() if s]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected step numbers like 1000,7000: {text}") from exc


# flags of `edgs train` / `edgs run` that set a field of the EDGS init's InitConfig (config init.edgs)
INIT_FLAGS = (("init_refs", "num_references"), ("init_samples", "samples_per_reference"),
              ("init_workers", "workers"), ("init_cluster", "cluster"))
NO_BUDGET = ("0", "none", "off")  # --time-budget values that switch a budget off (edgs run's CPU default)


def _add_common(p: argparse.ArgumentParser) -> None:
    """The training flags of `edgs train` and `edgs run`. Their defaults are None ("not given": the --config
    file's or TrainConfig's value applies), so each help states TrainConfig's default itself."""
    from edgs.init.config import InitConfig
    from edgs.train.config import STRATEGY_ALIASES, TrainConfig
    from edgs.train.strategies import STRATEGIES

    d, e = TrainConfig(), InitConfig()
    steps = ",".join(str(s) for s in d.eval.steps)
    p.add_argument("--init", default=None, help=f"edgs | sfm | random | ply:PATH (default: {d.init.method})")
    p.add_argument("--init-refs", type=int, default=None,
                   help=f"EDGS init: reference-view budget (default: {e.num_references}; Gaussians = refs x samples)")
    p.add_argument("--init-samples", type=int, default=None,
                   help=f"EDGS init: points sampled per reference (default: {e.samples_per_reference})")
    p.add_argument("--init-workers", type=int, default=None, metavar="N",
                   help="EDGS init: match and triangulate the references on a local Dask cluster of N worker "
                        f"processes, as `edgs init --workers`: the same init (default: {e.workers}, in this "
                        "process; needs pip install 'edgs[cluster]')")
    p.add_argument("--init-cluster", default=None, metavar="ADDRESS",
                   help="EDGS init: on an existing Dask scheduler instead, e.g. tcp://host:8786, as `edgs init "
                        "--cluster` (the scene at the same path on every worker; default: none)")
    p.add_argument("--strategy", default=None, choices=[*STRATEGIES, *STRATEGY_ALIASES],
                   help="density control: edgs (no densification, the EDGS schedule; 'none' is its old name), "
                        f"3dgs (gsplat DefaultStrategy), mcmc (default: {d.strategy.name})")
    p.add_argument("--steps", type=int, default=None, help=f"optimisation steps (default: {d.steps})")
    p.add_argument("--batch-size", type=int, default=None,
                   help="training views per optimisation step, the loss averaged over them; under torchrun the "
                        f"global batch, shared out evenly between the processes (default: {d.batch_size})")
    p.add_argument("--time-budget", default=None,
                   help="e.g. 10m, 90s, 1h30m: init + training + evaluation end within it; the run measures its "
                        "step time and chooses --steps (at most the given or default steps) and the scaled "
                        "schedule (default: none for `edgs train`; `edgs run` on a CPU: 10m; 0 or none: off)")
    p.add_argument("--coarse-to-fine", type=float, default=None, metavar="FRACTION",
                   help="render the first FRACTION of the steps at 1/4 then 1/2 resolution (default: "
                        f"{d.coarse_fraction}, off)")
    p.add_argument("--data-factor", type=int, default=None,
                   help="image downscale factor (default: 1, or the largest images_N/ of a COLMAP / LLFF scene "
                        "without images/)")
    p.add_argument("--eval-steps", type=_steps_list, default=None,
                   help=f"steps to evaluate at, e.g. 1000,7000 (default: {steps})")
    p.add_argument("--eval-every", type=int, default=None,
                   help=f"also evaluate every N steps (default: {d.eval.every}, i.e. steps // 20; 0: off)")
    p.add_argument("--seed", type=int, default=None, help=f"random seed (default: {d.seed})")
    p.add_argument("--device", default=None, help=f"auto | cpu | cuda[:i] (default: {d.device})")
    p.add_argument("--scale-schedule", action=argparse.BooleanOptionalAction, default=None,
                   help="scale every step threshold of the authors' 30k-step schedule (position-LR decay and 8k cap, "
                        "15k prune/opacity decay, ADC/MCMC refine windows and opacity reset, SH degree every 1k) "
                        "by --steps/30000 (default: on, for EDGS, 3DGS and MCMC alike); --no-scale-schedule keeps "
                        "the authors' exact 30k thresholds")
    p.add_argument("--background", default=None,
                   help="auto (scene's for blender data, else black) | scene | black | white | r,g,b "
                        f"(default: {d.background})")
    p.add_argument("--random-background", action="store_true", default=None,
                   help="a random background colour every step")
    p.add_argument("--checkpoint-every", type=int, default=None,
                   help=f"write a checkpoint every N steps (default: {d.checkpoint_every}; 0: none)")
    p.add_argument("--lpips-weights", default=None,
                   help="folder with vgg16-397923af.pth and the lpips v0.1 vgg.pth (or 'BACKBONE,HEADS'; default: "
                        "none, LPIPS is then reported as null)")
    p.add_argument("--config", default=None,
                   help="YAML/JSON file with TrainConfig values; CLI flags win (default: none)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="optimise Gaussians on a scene (EDGS init by default)")
    p.add_argument("scene", nargs="?", default=None,
                   help="scene folder (colmap, blender, ...; default: the scene of --config)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--format", default=None, help="scene format (default: detect it)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    p.add_argument("--viewer", action="store_true", help="show training live in a browser viewer (viser)")
    p.add_argument("--viewer-host", default="127.0.0.1", help="viewer address (default: 127.0.0.1, this machine only)")
    p.add_argument("--viewer-port", type=int, default=8080, help="viewer port (0: any free port)")
    p.add_argument("--viewer-every", type=int, default=100, help="update the viewer every N steps")
    p.add_argument("--viewer-render", default="splats", choices=["splats", "server"],
                   help="viewer drawing: browser splats (DC colour) or server frames (full SH, shares the CPU)")
    _add_common(p)
    p.set_defaults(func=cmd_train)

    e = subparsers.add_parser("eval", help="re-evaluate a finished run (3DGS protocol)")
    e.add_argument("run_dir", help="a finished run folder (edgs train --out)")
    e.add_argument("--lpips-weights", default=None,
                   help="folder with the LPIPS-VGG weights (default: none, LPIPS is then reported as null)")
    e.add_argument("--device", default="auto", help="auto | cpu | cuda")
    e.set_defaults(func=cmd_eval)

    d = subparsers.add_parser("demo", help="generate a small scene, initialise, train, evaluate (3-7 min on 2 CPU cores)")
    d.add_argument("--out", required=True, help="output folder (the scene in OUT/scene, the run in OUT/run)")
    d.add_argument("--init", default="edgs", help="edgs | sfm | random (default: edgs)")
    d.add_argument("--steps", type=int, default=DEMO["steps"], help="optimisation steps")
    d.add_argument("--views", type=int, default=DEMO["n_views"], help="cameras of the generated scene")
    d.add_argument("--width", type=int, default=DEMO["width"], help="image width (px)")
    d.add_argument("--height", type=int, default=DEMO["height"], help="image height (px)")
    d.add_argument("--seed", type=int, default=DEMO["seed"], help="random seed of the scene and training")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=cmd_demo)


def config_from_args(args, base=None):
    """TrainConfig from defaults <- --config file <- explicit CLI flags."""
    from edgs.train.config import TrainConfig, load_config, merge

    config = base or TrainConfig()
    if getattr(args, "config", None):
        config = load_config(args.config, config)
    top, init, evals = {}, {}, {}
    if getattr(args, "scene", None):
        top["scene"] = str(args.scene)
    if getattr(args, "out", None):
        top["out"] = str(args.out)
    if getattr(args, "format", None):
        top["scene_format"] = args.format
    for flag, key in (("steps", "steps"), ("batch_size", "batch_size"), ("data_factor", "data_factor"),
                      ("seed", "seed"), ("device", "device"), ("scale_schedule", "scale_schedule"),
                      ("random_background", "random_background"), ("checkpoint_every", "checkpoint_every"),
                      ("background", "background"),
                      ("time_budget", "time_budget"), ("coarse_to_fine", "coarse_fraction")):
        if getattr(args, flag, None) is not None:
            top[key] = getattr(args, flag)
    if str(top.get("time_budget", "")).strip().lower() in NO_BUDGET:
        top["time_budget"] = ""
    if getattr(args, "init", None):
        spec = args.init
        if spec.startswith("ply:"):
            init = {"method": "ply", "ply_path": spec[4:]}
            if not Path(spec[4:]).is_file():
                raise EdgsError(f"{spec[4:]}: --init ply file not found")
        elif spec in ("edgs", "sfm", "random"):
            init = {"method": spec}
        else:
            raise EdgsError(f"--init {spec}: expected edgs, sfm, random or ply:PATH")
    budget = {key: getattr(args, flag) for flag, key in INIT_FLAGS if getattr(args, flag, None) is not None}
    if budget:
        init = {**init, "edgs": {**config.init.edgs, **budget}}
    if getattr(args, "eval_steps", None) is not None:
        evals["steps"] = args.eval_steps
    if getattr(args, "eval_every", None) is not None:
        evals["every"] = args.eval_every
    if getattr(args, "lpips_weights", None):
        evals["lpips_weights"] = args.lpips_weights
    overrides = dict(top)
    if init:
        overrides["init"] = init
    if evals:
        overrides["eval"] = evals
    if getattr(args, "strategy", None):
        overrides["strategy"] = {"name": args.strategy}
    config = merge(config, overrides, "command line")
    _check_run_options(config)
    return config


def _check_run_options(config) -> None:
    """Refuse a time budget or coarse-to-fine setting that cannot work, naming the flag."""
    from edgs.train.budget import parse_duration
    from edgs.train.resolution import ResolutionSchedule

    if config.batch_size < 1:
        raise EdgsError(f"--batch-size must be at least 1, got {config.batch_size}")
    if config.time_budget:
        try:
            parse_duration(config.time_budget)
        except ValueError as exc:
            raise EdgsError(f"--time-budget: {exc}") from exc
    try:
        ResolutionSchedule(tuple(config.coarse_levels), config.coarse_fraction)
    except ValueError as exc:
        raise EdgsError(f"--coarse-to-fine: {exc}") from exc


def cmd_train(args) -> int:
    """`edgs train`; under torchrun (`torchrun --nproc_per_node N -m edgs train ...`) every process joins the
    process group and trains its share of each batch, rank 0 writes the run folder and prints the summary."""
    from edgs.device import pick_device
    from edgs.train.config import load_config
    from edgs.train.distributed import process_group
    from edgs.train.trainer import train

    base = None
    run_config = Path(args.out) / "config.yaml"
    if args.resume and run_config.is_file():
        base = load_config(run_config)  # the run's own values; flags given now override them
    config = config_from_args(args, base)
    if not config.scene:
        raise EdgsError("edgs train: no scene given")
    with process_group(pick_device(config.device)):
        if args.viewer and _is_rank_zero():
            metrics = _train_with_viewer(config, args)
        else:
            metrics = train(config, resume=args.resume, progress=not args.quiet)
    if metrics is not None:  # None: a rank other than 0
        _print_summary(metrics, Path(config.out))
    return 0


def _is_rank_zero() -> bool:
    """True in one process and on rank 0 of a torchrun launch (the live viewer runs there only)."""
    from edgs.train.distributed import DataParallel

    return DataParallel.current().is_main


def _train_with_viewer(config, args) -> dict:
    """`edgs train --viewer`: the splats in a live viser viewer, updated every `--viewer-every` steps."""
    from edgs.app.viewer import LiveViewer
    from edgs.train.trainer import Trainer

    viewer = LiveViewer(host=args.viewer_host, port=args.viewer_port, render=args.viewer_render)
    try:
        trainer = Trainer(config, progress=not args.quiet, callbacks=[viewer.callback(every=args.viewer_every)])
        trainer.setup(resume=args.resume)
        viewer.set_background(trainer.background_rgb)
        viewer.add_cameras(trainer.scene)  # the normalised scene: the frame of the live parameters
        return trainer.train()
    finally:
        viewer.close()


def _print_summary(metrics: dict, out: Path) -> None:
    test = metrics["test"]
    fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
    print(f"test PSNR {fmt(test['psnr'], '.2f')} dB  SSIM {fmt(test['ssim'], '.4f')}  "
          f"LPIPS {fmt(test['lpips'], '.4f')}  ({metrics['num_gaussians']} Gaussians, {metrics['steps']} steps, "
          f"{metrics['seconds']['total']:.1f} s incl. init)")
    if test["lpips"] is None and metrics.get("lpips_reason"):
        print(f"LPIPS: {metrics['lpips_reason']}")
    print(f"run folder: {out}")


def cmd_eval(args) -> int:
    from edgs.eval.protocol import evaluate_run_dir

    metrics = evaluate_run_dir(args.run_dir, args.lpips_weights or "", args.device)
    test = metrics["test"]
    print(f"test PSNR {test['psnr']:.2f} dB  SSIM {test['ssim']:.4f}  "
          f"LPIPS {'n/a' if test['lpips'] is None else format(test['lpips'], '.4f')}  "
          f"({metrics['num_test_views']} views)")
    if test["lpips"] is None:
        print(f"LPIPS: {metrics.get('lpips_reason', '')}")
    return 0


def demo_config(out: Path, scene_dir: Path, init: str, steps: int, seed: int):
    from edgs.train.config import TrainConfig, merge

    return merge(TrainConfig(), {
        "scene": str(scene_dir), "out": str(out / "run"), "steps": steps, "seed": seed,
        "scale_schedule": True, "checkpoint_every": 0,
        "init": {"method": init, "edgs": dict(DEMO_INIT) if init == "edgs" else {}},
        "eval": {"steps": [], "every": max(1, steps // 6), "convergence_views": 2},
    }, "demo")


def cmd_demo(args) -> int:
    from edgs.scene.synthetic import write_scene
    from edgs.train.trainer import train

    t0 = time.perf_counter()
    out = Path(args.out)
    scene_dir = out / "scene"
    init = args.init
    print(f"[demo] generating a scene: {args.views} views at {args.width}x{args.height} -> {scene_dir}")
    write_scene(scene_dir, n_views=args.views, width=args.width, height=args.height, seed=args.seed,
                formats=("colmap",))
    config = demo_config(out, scene_dir / "colmap", init, args.steps, args.seed)
    print(f"[demo] init '{init}', {args.steps} steps, strategy {config.strategy.name} (no densification)")
    metrics = train(config, progress=not args.quiet)
    _print_summary(metrics, Path(config.out))
    print(f"[demo] done in {time.perf_counter() - t0:.1f} s")
    return 0
