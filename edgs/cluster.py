"""Dask distributed clusters for `edgs init` and `edgs bench` (the optional extra `pip install
edgs[cluster]`; docs/scaling.md says why Dask and how to run a cluster).

    with dask_client(workers=2) as client:              # a LocalCluster of 2 processes, 1 thread each
        ...
    with dask_client(address="tcp://host:8786") as client:  # an existing scheduler (`dask scheduler`)
        ...

Tasks are submitted with `retries=TASK_RETRIES`; a worker that dies has its tasks rescheduled by the
scheduler (and the results it held recomputed), which is what makes a lost worker harmless.
"""
from __future__ import annotations

import logging
import os
from contextlib import contextmanager

from edgs.errors import EdgsError

# a task that raises is tried this many more times; a task whose worker dies is rescheduled by the
# scheduler (up to its distributed.scheduler.allowed-failures, 3 by default)
TASK_RETRIES = 3
CONNECT_TIMEOUT_S = 30
WAIT_FOR_WORKERS_S = 300
PRE_SPAWN_ENVIRON = "distributed.nanny.pre-spawn-environ"  # the environment a nanny gives its worker
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
# a worker's statistical profiler samples every thread's stack every 10 ms for the dashboard, which our
# local clusters do not start: off (docs/scaling.md, "A run inside a worker")
PROFILER = "distributed.worker.profile.enabled"


def import_distributed():
    """The `distributed` module, or an EdgsError that says how to install it."""
    try:
        import distributed
    except ImportError as exc:
        raise EdgsError("--workers / --cluster need Dask distributed: pip install 'edgs[cluster]' "
                        f"(or pip install dask distributed): {exc}") from None
    return distributed


@contextmanager
def dask_client(workers: int = 0, address: str = ""):
    """A distributed.Client, closed on exit.

    address: an existing scheduler ("tcp://host:8786"); with workers > 0 as well, waits (up to
    WAIT_FOR_WORKERS_S) until that many workers have joined it, else until one has. Without an address, a
    LocalCluster of `workers` worker processes with one thread each is started here and shut down on exit.
    """
    distributed = import_distributed()
    if not address and workers < 1:
        raise EdgsError("a Dask cluster needs --workers N (N >= 1) or --cluster ADDRESS")
    with kept_environment():
        if address:
            client, cluster = _connect(distributed, address), None
        else:
            cluster = local_cluster(workers)
            client = distributed.Client(cluster)
        try:
            try:
                client.wait_for_workers(max(workers, 1), timeout=WAIT_FOR_WORKERS_S)
            except TimeoutError:
                raise EdgsError(f"the Dask scheduler {address} has fewer than {max(workers, 1)} workers after "
                                f"{WAIT_FOR_WORKERS_S} s") from None
            yield client
        finally:
            client.close()
            if cluster is not None:
                cluster.close()


def _connect(distributed, address: str):
    try:
        return distributed.Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise EdgsError(f"cannot reach the Dask scheduler {address}: {exc}") from None


def local_cluster(workers: int):
    """A LocalCluster of `workers` processes with one Dask thread each, without a dashboard, its logs or the
    workers' profiler, whose processes start with this process's environment but for the thread counts
    (worker_environment; close it, or use it as a context manager, within kept_environment: see there)."""
    import dask

    distributed = import_distributed()
    settings = {PRE_SPAWN_ENVIRON: worker_environment(workers), PROFILER: False}
    with kept_environment(), dask.config.set(settings):
        return distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=logging.CRITICAL)


def worker_environment(workers: int, environ=None) -> dict:
    """The nanny's pre-spawn environment of a local cluster of `workers` processes (what Dask writes into a
    worker's environment before it starts; a variable set in this process's environment wins over it):

    * MALLOC_TRIM_THRESHOLD_ not set (Dask sets 65536): setting it switches off glibc's dynamic mmap
      threshold, so that every buffer over 128 kB is a fresh mmap, page-faulted in at each use and unmapped
      at each free: a short bench run made ~10x the page faults of the same run in a plain process
      (docs/scaling.md, "A run inside a worker"; bench/worker_overhead.py);
    * OMP_NUM_THREADS, MKL_NUM_THREADS, OPENBLAS_NUM_THREADS (Dask sets 1): this process's torch threads
      shared out between the workers, so that 1 worker computes on the threads this process has (torch's
      and numpy's BLAS; OpenCV keeps its own pool) and N workers on as many cores do not oversubscribe them."""
    import torch

    environ = os.environ if environ is None else environ
    threads = str(max(1, torch.get_num_threads() // max(1, workers)))
    spawn = {"MALLOC_TRIM_THRESHOLD_": None}
    spawn.update({name: environ.get(name, threads) for name in THREAD_VARIABLES})
    return spawn


@contextmanager
def kept_environment():
    """Undo on exit what starting Dask worker processes writes into this process's environment: a nanny
    sets its pre-spawn environment (OMP_NUM_THREADS=1, MKL_NUM_THREADS=1, PYTHONHASHSEED, ...) here too,
    each time it (re)starts a worker, and a torch imported or a process started after that would run on one
    thread (and give other last digits, see edgs.bench.distributed). dask_client keeps it around the start
    of a local cluster and around its whole life (a worker restarted after a crash sets it again)."""
    saved = dict(os.environ)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def describe(client, address: str = "") -> dict:
    """What a run records about the cluster it ran on: the scheduler's address, the number of workers
    and threads, and whether it was a LocalCluster started for the run."""
    workers = client.scheduler_info().get("workers", {})
    return {"executor": "dask", "scheduler": address or client.scheduler.address, "local": not address,
            "workers": len(workers), "threads": int(sum(w.get("nthreads", 0) for w in workers.values()))}
