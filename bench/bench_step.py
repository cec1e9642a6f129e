"""The trainer's real step, current tree against an earlier git revision, timed side by side.

Two worker processes, one importing edgs from this tree and one from a checkout of REV (git archive
into a temporary folder; its kernels are built from its own sources), each build the trainer on the same
scene from the same saved state (--ply: a run's point_cloud.ply, or a checkpoint .pt) with the same seed, run --warmup steps,
then take turns: the parent asks one worker for one step, then the other, --repeats times, so both see
the machine's load alike and step k of both is the same view at the same schedule step. Printed: the
medians of the step's wall time and process CPU time (all threads) of each, their ratio, the median of
the per-step ratios, the final loss of each (equal when the two compute the same) and each worker's
peak RSS.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_step.py --scene ../shared/scenes/fern \
        --data-factor 8 --ply runs/.../point_cloud.ply --strategy edgs --at 1999 --baseline 90432a3

--threads N (with or without --baseline): the second worker runs this tree with N torch and kernel
threads (torch.set_num_threads, EDGS_NUM_THREADS), for thread scaling in the same alternating way.

--at STEP: the schedule step the timed steps pretend to be at (of a --schedule-steps schedule, default the
30k one: SH degree, learning rate, the EDGS per-step prune before half of it); 3DGS / MCMC refinement is off,
as in bench/profile_step.py. --schedule-steps 2000 --at 500: inside a 2000-step run's pruning window.

--compact-every K: this tree's EDGS lazy pruning compacts every K steps (0: the config's default);
--versus-compact-every K2 (instead of --baseline): the second worker is this tree with K2, for choosing K.
After the timed steps each worker prints a CRC32 of its Gaussians and Adam moments (compacted first): equal
CRCs mean both sides computed the same state bit for bit.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
REPO = Path(__file__).resolve().parents[1]


def checkout(revision: str) -> Path:
    """A temporary folder holding the files of `revision` (git archive)."""
    folder = Path(tempfile.mkdtemp(prefix=f"edgs-step-{revision}-"))
    archive = subprocess.run(["git", "-C", str(REPO), "archive", revision], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder


def start_worker(tree: Path, args, threads: int = 0, compact_every: int = 0) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(tree), "--scene", args.scene,
           "--ply", args.ply, "--strategy", args.strategy, "--at", str(args.at), "--warmup", str(args.warmup),
           "--schedule-steps", str(args.schedule_steps), "--compact-every", str(compact_every)]
    if threads:
        env["EDGS_NUM_THREADS"] = str(threads)
        cmd += ["--threads", str(threads)]
    if args.data_factor:
        cmd += ["--data-factor", str(args.data_factor)]
    return subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)


def ask(worker: subprocess.Popen, command: str) -> dict:
    worker.stdin.write(command + "\n")
    worker.stdin.flush()
    while True:
        line = worker.stdout.readline()
        if not line:
            raise SystemExit(f"worker ended early (exit {worker.wait()})")
        if line.startswith("{"):
            return json.loads(line)


def worker_main(args) -> None:
    """Build the trainer from the tree on sys.path, warm up, then answer 'step' / 'quit' on stdin."""
    import resource
    import time

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from edgs.train import config as config_module
    from edgs.train.config import TrainConfig
    from edgs.train.trainer import Trainer

    factor = {"data_factor": args.data_factor} if args.data_factor else {}  # older revisions: no None
    config = TrainConfig(scene=args.scene, steps=args.schedule_steps, out=tempfile.mkdtemp(prefix="edgs-bench-step-"),
                         **factor)
    config.init.method, config.init.ply_path = "ply", args.ply
    if hasattr(config, "scale_schedule"):
        config.scale_schedule = True  # the same schedule on both sides (earlier revisions defaulted to False)
    config.strategy.name = args.strategy
    if args.strategy == "edgs" and not hasattr(config_module, "STRATEGY_ALIASES"):
        config.strategy.name = "none"  # EDGS's strategy before it was renamed
    config.strategy.default.refine_start_iter = 10**9  # no refinement while timing
    config.strategy.mcmc.refine_start_iter = 10**9
    if args.compact_every and hasattr(config.strategy.edgs, "compact_every"):
        config.strategy.edgs.compact_every = args.compact_every
    trainer = Trainer(config, progress=False, log=lambda *a, **k: None)
    trainer.setup()
    import inspect

    # as the trainer's loop runs a step: the PSNR readout only where the progress bar shows it (1 step in 10)
    quiet = {"readout": False} if "readout" in inspect.signature(trainer.train_step).parameters else {}
    step = args.at
    for _ in range(args.warmup):
        trainer.train_step(step, **quiet)
        step += 1
    print(json.dumps({"ready": True, "threads": torch.get_num_threads()}), flush=True)
    for line in sys.stdin:
        if line.strip() == "crc":
            print(json.dumps({"crc": state_crc(trainer)}), flush=True)
            continue
        if line.strip() != "step":
            break
        c0, t0 = time.process_time(), time.perf_counter()
        out = trainer.train_step(step, **quiet)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        step += 1
        n = trainer.num_gaussians() if hasattr(trainer, "num_gaussians") else len(trainer.params["means"])
        print(json.dumps({"wall_ms": 1e3 * wall, "cpu_ms": 1e3 * cpu, "loss": out["loss"], "gaussians": n,
                          "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}), flush=True)


def state_crc(trainer) -> str:
    """CRC32 of the Gaussians and Adam moments (compacted: trainer.params compacts where it can)."""
    import zlib

    crc = 0
    for name, param in trainer.params.items():
        optimizers = trainer.state.optimizers if hasattr(trainer, "state") else trainer.optimizers  # older trainers
        state = optimizers[name].state.get(param, {})
        for tensor in [param.detach()] + [state[k] for k in ("exp_avg", "exp_avg_sq") if k in state]:
            crc = zlib.crc32(tensor.contiguous().numpy().tobytes(), crc)
    return f"{crc:08x}"


def checkpoint_ply(scene_path: str, data_factor: int | None, checkpoint: str) -> str:
    """A temporary world-frame .ply of the Gaussians in a run's checkpoint (kept in the normalised frame of
    the scene at `data_factor`), which both workers can start from."""
    from edgs.io.checkpoint import load_checkpoint
    from edgs.io.ply import write_ply
    from edgs.scene.loaders import load_scene
    from edgs.train.rendering import params_to_gaussians

    scene = load_scene(scene_path, data_factor=data_factor)
    gaussians = params_to_gaussians(load_checkpoint(checkpoint)["params"])
    path = Path(tempfile.mkdtemp(prefix="edgs-step-state-")) / "point_cloud.ply"
    write_ply(path, scene.normalization.invert_gaussians(gaussians))
    return str(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", required=True)
    ap.add_argument("--data-factor", type=int, default=None)
    ap.add_argument("--ply", required=True, help="the saved state: a run's point_cloud.ply, or a checkpoint (.pt)")
    ap.add_argument("--strategy", default="edgs", help="edgs, 3dgs or mcmc")
    ap.add_argument("--at", type=int, default=0, help="schedule step of the first timed step")
    ap.add_argument("--schedule-steps", type=int, default=30_000, help="length of the run the schedule is for")
    ap.add_argument("--compact-every", type=int, default=0, help="this tree's EDGS compaction period (0: default)")
    ap.add_argument("--versus-compact-every", type=int, default=0, help="instead: this tree with this period")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=15, help="timed steps per side")
    ap.add_argument("--baseline", metavar="REV", help="git revision to time beside this tree")
    ap.add_argument("--threads", type=int, default=0, help="instead: this tree with N threads beside this tree")
    ap.add_argument("--worker", metavar="TREE", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker_main(args)
    if args.ply.endswith(".pt"):
        args.ply = checkpoint_ply(args.scene, args.data_factor, args.ply)
    workers = {"current": start_worker(REPO, args, compact_every=args.compact_every)}
    if args.threads:
        workers[f"{args.threads} thread(s)"] = start_worker(REPO, args, args.threads, args.compact_every)
    elif args.versus_compact_every:
        workers[f"compact every {args.versus_compact_every}"] = start_worker(REPO, args,
                                                                             compact_every=args.versus_compact_every)
    elif args.baseline:
        workers[args.baseline] = start_worker(checkout(args.baseline), args)
    for worker in workers.values():
        ask_ready(worker)
    results: dict = {name: [] for name in workers}
    for _ in range(args.repeats):
        for name, worker in workers.items():
            results[name].append(ask(worker, "step"))
    crcs = {name: ask(worker, "crc")["crc"] for name, worker in workers.items()}
    for worker in workers.values():
        worker.stdin.write("quit\n")
        worker.stdin.close()
        worker.wait()
    report(args, results, crcs)


def ask_ready(worker) -> None:
    while True:
        line = worker.stdout.readline()
        if not line:
            raise SystemExit(f"worker failed to start (exit {worker.wait()})")
        if line.startswith("{"):
            return


def report(args, results: dict, crcs: dict) -> None:
    print(f"{args.scene} (data factor {args.data_factor}), {args.ply}, strategy {args.strategy}, schedule step "
          f"{args.at}+{args.warmup} of {args.schedule_steps}, {args.repeats} alternating steps per side, "
          f"load avg {os.getloadavg()}")
    print("| code | step wall ms (median) | step CPU ms (median) | final loss | Gaussians | peak RSS MB | state CRC |")
    print("|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        print(f"| {name} | {statistics.median(r['wall_ms'] for r in rows):.1f} "
              f"(mean {statistics.mean(r['wall_ms'] for r in rows):.1f}) | "
              f"{statistics.median(r['cpu_ms'] for r in rows):.1f} (mean {statistics.mean(r['cpu_ms'] for r in rows):.1f}) | "
              f"{rows[-1]['loss']:.7f} | "
              f"{rows[-1]['gaussians']} | {rows[-1]['rss_mb']:.0f} | {crcs[name]} |")
    names = list(results)
    if len(names) == 2:
        now, base = results[names[0]], results[names[1]]
        wall = statistics.median(r["wall_ms"] for r in now) / statistics.median(r["wall_ms"] for r in base)
        cpu = statistics.median(r["cpu_ms"] for r in now) / statistics.median(r["cpu_ms"] for r in base)
        paired = statistics.median(a["wall_ms"] / b["wall_ms"] for a, b in zip(now, base))
        mean_cpu = statistics.mean(r["cpu_ms"] for r in now) / statistics.mean(r["cpu_ms"] for r in base)
        print(f"current / {names[1]}: wall {wall:.3f}x, CPU {cpu:.3f}x, median of per-step wall ratios {paired:.3f}x, "
              f"mean CPU {mean_cpu:.3f}x")


if __name__ == "__main__":
    main()
