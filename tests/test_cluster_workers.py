"""The worker processes of our local clusters compute as the launching process does (issue 15): Dask's
nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536 (every buffer over 128 kB a fresh mmap, page-faulted
at each use: a short bench run made 10x the page faults in a worker, docs/scaling.md) and OMP_NUM_THREADS=1;
edgs.cluster.local_cluster leaves the allocator as it is here, shares this process's threads out and starts
no profiler."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from _cluster_probe import probe  # noqa: E402  (tests/ is on sys.path under pytest)

from edgs.cluster import PROFILER, THREAD_VARIABLES, dask_client, worker_environment  # noqa: E402

PROBE = Path(__file__).with_name("_cluster_probe.py")

pytestmark = pytest.mark.slow


def _fresh_process(**env) -> dict:
    """The probe of a new Python process started from here, with `env` added to this environment."""
    done = subprocess.run([sys.executable, str(PROBE)], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env}, check=True)
    return json.loads(done.stdout)


def _profiler_on() -> bool:
    import dask

    return bool(dask.config.get(PROFILER))


def test_a_task_on_a_local_worker_sees_this_process_threads_and_allocator():
    import torch

    here = _fresh_process()
    dask_default = _fresh_process(MALLOC_TRIM_THRESHOLD_="65536")  # what a Dask nanny gives its worker
    with dask_client(workers=1) as client:
        there = client.submit(probe, pure=False).result()
        profiling = list(client.run(_profiler_on).values())
    # the probe tells the two allocators apart: 256 faults per 1 MB buffer when every allocation is an mmap
    assert dask_default["faults_per_allocation"] > 100 and here["faults_per_allocation"] < 16
    assert there["faults_per_allocation"] < 16, there
    assert there["environ"]["MALLOC_TRIM_THRESHOLD_"] == os.environ.get("MALLOC_TRIM_THRESHOLD_")
    assert there["torch_threads"] == torch.get_num_threads()
    assert profiling == [False]  # no statistical profiler sampling the task's stack every 10 ms
    assert there["cv2_threads"] == here["cv2_threads"]


def test_the_threads_are_shared_out_and_a_set_variable_wins():
    import torch

    cores = torch.get_num_threads()
    two = worker_environment(2, environ={})
    assert two["MALLOC_TRIM_THRESHOLD_"] is None  # None: the nanny sets nothing, the worker inherits ours
    assert all(two[name] == str(max(1, cores // 2)) for name in THREAD_VARIABLES)
    assert worker_environment(cores + 5, environ={})["OMP_NUM_THREADS"] == "1"
    assert worker_environment(1, environ={"OMP_NUM_THREADS": "3"})["OMP_NUM_THREADS"] == "3"
