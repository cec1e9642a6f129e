"""Wall-clock time per named stage, shared by the init pipeline and the trainer."""
from __future__ import annotations

import time
from contextlib import contextmanager


class StageTimer:
    """Accumulates wall seconds per named stage; `stages` are listed (at 0 s) from the start."""

    def __init__(self, stages: tuple[str, ...] = ()):
        self.seconds: dict[str, float] = {name: 0.0 for name in stages}

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    stage = __call__

    def summary(self) -> str:
        total = sum(self.seconds.values()) or 1.0
        lines = [f"  {name:<12s} {sec:9.2f} s  {100 * sec / total:5.1f} %" for name, sec in self.seconds.items()]
        return "time per stage:\n" + "\n".join(lines)


def process_seconds() -> float:
    """Wall seconds since this process started (Linux /proc; 0.0 where unavailable), so that a run's
    clock includes the interpreter's start and the imports."""
    import os
    import time

    try:
        with open("/proc/self/stat") as f:
            start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return 0.0
