"""`edgs bench --workers N / --cluster ADDRESS`: the suite's runs as tasks of a Dask cluster
(edgs/cluster.py), one run per worker thread, with the same result files as a serial bench.

run_suite decides here, in the process that writes the result files, which jobs run (finished ones are
kept, equal recipes copied, as in a serial bench); each run is one task, `attempt_on_worker`, which
returns what the job's record adds (the runner's output, or its failure) and the machine it ran on. A
task whose worker dies is rescheduled by the scheduler (up to distributed.scheduler.allowed-failures),
and its record is written only when an attempt has finished, so a dead attempt is never recorded; the
TrainerRunner starts each attempt in a clean run folder. Workers need the scenes and the --out folder at
the same paths as here (a shared file system) and one Dask thread each (`dask worker ADDRESS --nthreads
1`); each run trains on `threads` torch threads (`edgs bench --run-threads`), by default this process's
count, which is what makes its result the serial bench's to the last digit.
"""
from __future__ import annotations

import traceback
import uuid

from edgs.bench.runner import Job, Runner, attempt, machine_info
from edgs.cluster import TASK_RETRIES


def attempt_on_worker(runner: Runner, job: Job, threads: int) -> dict:
    """The task of one run: `attempt` on `threads` torch threads, with the worker's machine in the record.

    A run's last digits depend on torch's thread count (its CPU reductions over more than 32768 values,
    e.g. a regulariser's mean over the Gaussians, are split by thread), so a run on a worker uses the
    thread count of a serial bench to give its result, not the 1 that Dask's nanny sets."""
    import torch

    torch.set_num_threads(threads)
    return {**attempt(runner, job), "machine": machine_info()}


class DaskRuns:
    """run_suite's runs as tasks on the cluster of `client` (see the module docstring)."""

    def __init__(self, client, threads: int = 0) -> None:
        """threads: torch threads of each run (0: this process's, i.e. a serial bench's here)."""
        import torch
        from distributed import as_completed

        self.client = client
        self.threads = threads or torch.get_num_threads()
        self.pending = as_completed()
        self.jobs: dict[str, Job] = {}
        self.tag = uuid.uuid4().hex[:8]

    def submit(self, runner: Runner, job: Job) -> None:
        key = f"edgs-bench-{job.suite}-{job.scene.name}-{job.config.name}-{self.tag}"
        self.jobs[key] = job
        self.pending.add(self.client.submit(attempt_on_worker, runner, job, self.threads, key=key,
                                            retries=TASK_RETRIES))

    def completed(self):
        """(job, attempt outcome) of each submitted run, as the runs finish anywhere on the cluster; a task
        that the cluster could not finish (a worker died too often) is a failed run."""
        for future in self.pending:
            job = self.jobs.pop(future.key)
            try:
                outcome = future.result()
            except Exception as exc:
                outcome = {"status": "failed", "reason": f"{type(exc).__name__} on the Dask cluster: {exc}",
                           "traceback": traceback.format_exc(), "elapsed": None}
            yield job, outcome
