"""Where a CPU training step spends its time, on a real scene and a real state of the Gaussians.

Runs the trainer's own step (render, loss, backward, Adam, strategy) under torch.profiler and prints
the step's wall time and the self CPU time per operation, grouped by stage: our kernels (projection + SH,
binning + compositing, their backwards, fused SSIM), the loss's torch ops, the optimiser, the
activations / concatenations around the rasteriser ("glue") and the strategy.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/profile_step.py --scene ../shared/scenes/fern \
        --data-factor 8 --ply runs/.../point_cloud.ply --strategy edgs --steps 10

--ply starts from a saved state (a run's point_cloud.ply, world frame); without it the run's own init
(--init edgs|sfm|random) is the state, as at step 0. --at STEP sets the schedule step the profiled
steps pretend to be at (SH degree, learning rate; strategy refinement is off while profiling).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections import defaultdict

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

STAGES = (  # (stage, substrings of profiler event names), first match wins
    ("projection + SH fwd", ("ProjectFunction", "_Project")),
    ("compositing fwd", ("CompositeFunction", "_Composite")),
    ("fused SSIM (with L1)", ("FusedSSIM", "_SSIM", "FusedL1DSSIM")),
    ("optimizer (Adam)", ("adam", "Optimizer.step", "_foreach")),
)


def stage_of(name: str, backward: bool) -> str:
    low = name.lower()
    for stage, keys in STAGES:
        if any(k.lower() in low for k in keys):
            return stage.replace(" fwd", " bwd") if backward and " fwd" in stage else stage
    if backward:
        return "other backward (autograd of torch ops)"
    return "other forward (loss, activations, cat, copies)"


def profile(trainer, first_step: int, steps: int) -> tuple[list[float], dict]:
    import inspect

    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    # as the trainer's loop runs a step: the PSNR readout only where the progress bar shows it (1 step in 10)
    quiet = {"readout": False} if "readout" in inspect.signature(trainer.train_step).parameters else {}

    walls = []
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        for k in range(steps):
            t0 = time.perf_counter()
            trainer.train_step(first_step + k, **quiet)
            walls.append(time.perf_counter() - t0)
    by_stage: dict = defaultdict(float)
    by_op: dict = defaultdict(dict)
    for event in prof.events():
        stage = enclosing_stage(event)
        ms = event.self_cpu_time_total / 1e3 / steps
        by_stage[stage] += ms
        by_op[stage][event.name] = by_op[stage].get(event.name, 0.0) + ms
    return walls, dict(by_stage), by_op


def enclosing_stage(event) -> str:
    """The stage of the nearest enclosing event that names one (ops called inside our autograd
    Functions' Python code count for that Function), else the event's own forward/backward group."""
    node, backward = event, False
    while node is not None:
        name = node.name
        backward = backward or "backward" in name.lower() or name.startswith("autograd::engine")
        stage = stage_of(name, "backward" in name.lower())
        if not stage.startswith("other"):
            return stage
        node = node.cpu_parent
    if event.name.startswith("ProfilerStep") or event.name.startswith("Optimizer"):
        return "optimizer (Adam)"
    return stage_of(event.name, backward)


def main(argv=None):
    from edgs.train.config import STRATEGY_ALIASES, TrainConfig
    from edgs.train.trainer import Trainer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", required=True)
    ap.add_argument("--data-factor", type=int, default=None)
    ap.add_argument("--ply", default="", help="start from this state (world-frame .ply)")
    ap.add_argument("--init", default="edgs", help="without --ply: edgs, sfm or random")
    ap.add_argument("--strategy", default="edgs", help="edgs, 3dgs or mcmc")
    ap.add_argument("--at", type=int, default=0, help="schedule step of the profiled steps")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--compact-every", type=int, default=0, help="EDGS lazy pruning's period (0: the default)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--top", type=int, default=8, help="operations listed per stage")
    args = ap.parse_args(argv)

    config = TrainConfig(scene=args.scene, data_factor=args.data_factor, steps=30_000,
                         out=tempfile.mkdtemp(prefix="edgs-profile-"))
    config.init.method = "ply" if args.ply else args.init
    config.init.ply_path = args.ply
    config.strategy.name = STRATEGY_ALIASES.get(args.strategy, args.strategy)
    config.strategy.default.refine_start_iter = 10**9  # no refinement while profiling
    config.strategy.mcmc.refine_start_iter = 10**9
    if args.compact_every:
        config.strategy.edgs.compact_every = args.compact_every
    trainer = Trainer(config, progress=False, log=lambda *a, **k: None)
    trainer.setup()
    camera = trainer.scene.cameras[trainer.scene.train_ids[0]]
    n = trainer.params["means"].shape[0]
    for k in range(args.warmup):
        trainer.train_step(args.at + k)
    walls, stages, ops = profile(trainer, args.at + args.warmup, args.steps)
    print(f"{args.scene} at {camera.width}x{camera.height}, {n} Gaussians, strategy {args.strategy}, "
          f"schedule step {args.at}, torch threads {torch.get_num_threads()}, load avg {os.getloadavg()}")
    print(f"step wall time: median {1e3 * statistics.median(walls):.0f} ms over {args.steps} steps")
    total = sum(stages.values())
    print("| stage | self CPU ms per step | share |")
    print("|---|---|---|")
    for stage, ms in sorted(stages.items(), key=lambda kv: -kv[1]):
        print(f"| {stage} | {ms:.1f} | {100 * ms / total:.0f} % |")
    for stage in sorted(ops, key=lambda s: -stages[s]):
        top = sorted(ops[stage].items(), key=lambda kv: -kv[1])[: args.top]
        print(f"{stage}: " + ", ".join(f"{name} {ms:.1f}" for name, ms in top if ms >= 0.1))


if __name__ == "__main__":
    main()
