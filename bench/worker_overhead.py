"""Why a training run inside a Dask worker process is slower than the same run in the launching process
(docs/scaling.md, "A run inside a worker"): one short training run (the bench's EDGS job on the generated
24-view 96x72 scene, fewer steps) here and in a 1-worker LocalCluster with one suspect removed at a time,
alternating, with wall time, process CPU time (user + system; system alone) and minor page faults of
the run itself. Every place (this process, each
variant's cluster) is made once and warmed up by a short untimed run, as a worker of `edgs bench --workers
1` is after its first run.

    OMP_WAIT_POLICY=PASSIVE nice -n 19 .venv/bin/python bench/worker_overhead.py [--steps 300] [--rounds 3]
        [--variants here,dask,no-trim,no-profiler,no-monitor,launch-threads,edgs] [--warm-steps 20]

Variants: here (a plain process with the launching process's environment, as a serial bench runs); dask (a LocalCluster as Dask makes it: the nanny's pre-spawn
environment MALLOC_TRIM_THRESHOLD_=65536, OMP/MKL/OPENBLAS_NUM_THREADS=1, the statistical profiler, the
memory monitor); edgs (edgs.cluster.local_cluster, what our commands start); no-trim (dask without
MALLOC_TRIM_THRESHOLD_); no-profiler (dask with distributed.worker.profile.enabled off); no-monitor (dask
with memory_limit=0: no memory monitor); launch-threads (dask without the three *_NUM_THREADS=1: the
libraries' own defaults, as in this process). Every run
sets torch's thread count to this process's, as `edgs bench` does on a worker.
"""
from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import resource
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
WATCHED = ("MALLOC_TRIM_THRESHOLD_", *THREAD_VARIABLES, "OMP_WAIT_POLICY")


def timed_run(scene_dir: str, out: str, steps: int, threads: int) -> dict:
    """One training run (EDGS init of 16 references x 4000 samples, EDGS strategy, `steps` steps, final
    evaluation) on `threads` torch threads: wall seconds, process CPU seconds (user + system, all threads)
    and minor page faults of the run, and what the process saw (its environment, torch's threads)."""
    import torch

    from edgs.train.config import EvalConfig, InitSpec, StrategyConfig, TrainConfig
    from edgs.train.trainer import train

    torch.set_num_threads(threads)
    config = TrainConfig(scene=scene_dir, out=out, steps=steps, seed=0, device="cpu", scale_schedule=True,
                         checkpoint_every=0, strategy=StrategyConfig(name="edgs"),
                         init=InitSpec(method="edgs", edgs={"num_references": 16, "samples_per_reference": 4000,
                                                            "num_neighbours": 2}),
                         eval=EvalConfig(steps=[], every=0, convergence_views=2, save_renders=False))
    before, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    metrics = train(config, progress=False)
    wall, after = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    return {"wall": wall, "cpu": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
            "sys": after.ru_stime - before.ru_stime, "faults": after.ru_minflt - before.ru_minflt, "psnr": metrics["test"]["psnr"],
            "torch_threads": torch.get_num_threads(), "interop": torch.get_num_interop_threads(),
            "environ": {k: os.environ.get(k) for k in WATCHED}}


def cluster_config(variant: str) -> tuple[dict, dict]:
    """(dask config overrides, LocalCluster keyword arguments) of a worker variant."""
    spawn = "distributed.nanny.pre-spawn-environ"
    if variant == "no-trim":
        return {f"{spawn}.MALLOC_TRIM_THRESHOLD_": None}, {}
    if variant == "no-profiler":
        return {"distributed.worker.profile.enabled": False}, {}
    if variant == "no-monitor":
        return {}, {"memory_limit": 0}
    if variant == "launch-threads":
        return {f"{spawn}.{name}": None for name in THREAD_VARIABLES}, {}
    return {}, {}


class Place:
    """Where a variant's runs happen, kept for all rounds (so that, as in `edgs bench --workers 1`, its process
    is warm after the first run): "here" is a plain process started from this one (this environment; not
    this process itself, which hosts the clusters' schedulers), the others a 1-worker LocalCluster."""

    def __init__(self, variant: str) -> None:
        import dask
        import distributed

        from edgs.cluster import kept_environment, local_cluster

        self.client = self.cluster = self.pool = None
        if variant == "here":  # a plain process started from here: this environment, no Dask around it
            self.pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
            return
        overrides, kwargs = cluster_config(variant)
        with kept_environment(), dask.config.set(overrides):
            if variant == "edgs":
                self.cluster = local_cluster(1)
            else:
                self.cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                                        dashboard_address=None, silence_logs=logging.CRITICAL,
                                                        **kwargs)
            self.client = distributed.Client(self.cluster)

    def run(self, *args) -> dict:
        if self.pool is not None:
            return self.pool.submit(timed_run, *args).result()
        return self.client.submit(timed_run, *args, pure=False).result()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()
        if self.client is not None:
            self.client.close()
            self.cluster.close()


def main() -> None:
    import torch

    from edgs.scene.synthetic import write_scene

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warm-steps", type=int, default=20, help="steps of the untimed first run of each place")
    parser.add_argument("--variants", default="here,dask,no-trim,no-profiler,no-monitor,launch-threads,edgs")
    args = parser.parse_args()
    variants = args.variants.split(",")
    threads = torch.get_num_threads()
    root = Path(tempfile.mkdtemp(prefix="worker_overhead_"))
    write_scene(root / "scene", n_views=24, width=96, height=72, seed=0, formats=("colmap",))
    scene = str((root / "scene" / "colmap").resolve())
    print(f"{args.steps} steps, {threads} torch threads, load {os.getloadavg()[0]:.1f}", flush=True)
    from edgs.cluster import kept_environment

    with kept_environment():
        places = {v: Place(v) for v in variants}
        for variant, place in places.items():  # a first, untimed run warms every process up
            place.run(scene, str(root / f"{variant}_warm"), args.warm_steps, threads)
        seen: dict[str, list[dict]] = {v: [] for v in variants}
        for r in range(args.rounds):
            for variant, place in places.items():  # alternating: one run of each variant per round
                result = place.run(scene, str(root / f"{variant}_{r}"), args.steps, threads)
                seen[variant].append(result)
                print(f"round {r} {variant:>14}: wall {result['wall']:6.2f} s  cpu {result['cpu']:6.2f} s  (sys "
                      f"{result['sys']:5.2f} s)  faults "
                      f"{result['faults']:>8}  psnr {result['psnr']:.6f}  threads {result['torch_threads']}/"
                      f"{result['interop']}  {result['environ']}  load {os.getloadavg()[0]:.1f}", flush=True)
        for place in places.values():
            place.close()
    median = {v: {k: statistics.median(x[k] for x in results) for k in ("wall", "cpu", "sys", "faults")}
              for v, results in seen.items()}
    base = median[variants[0]]
    print(f"\nmedians of {args.rounds} (ratios: over {variants[0]}'s), load {os.getloadavg()[0]:.1f}")
    for variant, m in median.items():
        print(f"{variant:>14}: wall {m['wall']:6.2f} s ({m['wall'] / base['wall']:.3f}x)  cpu {m['cpu']:6.2f} s "
              f"({m['cpu'] / base['cpu']:.3f}x, sys {m['sys']:5.2f} s)  faults {m['faults']:>9.0f}")


if __name__ == "__main__":
    main()
