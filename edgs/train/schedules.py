"""Learning-rate and SH-degree schedules (pure functions of the step)."""
from __future__ import annotations

import math


def exponential_lr(step: int, lr_start: float, lr_end: float, decay_steps: int) -> float:
    """Log-linear interpolation from lr_start (step 0) to lr_end (step >= decay_steps)."""
    if decay_steps <= 0:
        return lr_start
    t = min(max(step / decay_steps, 0.0), 1.0)
    return math.exp((1.0 - t) * math.log(lr_start) + t * math.log(lr_end))


def means_lr(step: int, lr_start: float, lr_end: float, decay_steps: int, cap_until: int = 0) -> float:
    """Position LR at `step`; with cap_until > 0 it is held at its value at `cap_until` before then.

    (EDGS: capped at the step-8000 value, ~4.69e-5 x extent, for the first 8000 steps of 30k.)
    """
    lr = exponential_lr(step, lr_start, lr_end, decay_steps)
    if cap_until > 0 and step < cap_until:
        lr = min(lr, exponential_lr(cap_until, lr_start, lr_end, decay_steps))
    return lr


def sh_degree_at(step: int, max_degree: int, interval: int) -> int:
    """SH degree used at `step`: 0 at first, +1 every `interval` steps, up to max_degree."""
    if interval <= 0:
        return max_degree
    return min(max_degree, step // interval)
