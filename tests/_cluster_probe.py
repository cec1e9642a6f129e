"""What a process computes with, for tests/test_cluster_workers.py: its thread counts, the environment
variables that set them, and how many page faults a freed-and-reallocated 1 MB buffer costs (glibc's
dynamic mmap threshold keeps such a buffer on the heap; MALLOC_TRIM_THRESHOLD_ in the environment switches
that off, and every allocation is then a fresh mmap, faulted in page by page). Run as a script it prints
the probe of a fresh process as JSON."""
from __future__ import annotations

import json
import os
import resource

WATCHED = ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def faults_per_allocation(size: int = 1 << 20, count: int = 20) -> float:
    """Minor page faults per allocation of `size` bytes, written, freed and allocated again (after 2 warm-up
    rounds that let glibc raise its mmap threshold where it may)."""
    import numpy as np

    def once() -> None:
        buffer = np.ones(size // 4, dtype=np.float32)
        del buffer

    once(), once()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(count):
        once()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / count


def probe() -> dict:
    import cv2
    import torch

    return {"torch_threads": torch.get_num_threads(), "cv2_threads": cv2.getNumThreads(),
            "environ": {k: os.environ.get(k) for k in WATCHED}, "faults_per_allocation": faults_per_allocation()}


if __name__ == "__main__":
    print(json.dumps(probe()))
