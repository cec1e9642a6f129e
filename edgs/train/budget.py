"""Runs that fit the time a user gives them: `--time-budget 10m`.

The trainer measures what it can (the initialisation's wall time, a few probe steps, the render and
metrics of one test view) and this module turns those measurements into a step count; during training
a guard cuts the run short if the measured pace would overrun the budget (the step time grows with
the SH degree and, under 3DGS / MCMC, with the number of Gaussians).
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass

_UNITS = {"s": 1.0, "m": 60.0, "h": 3600.0}
LONG_RUN_SECONDS = 3600.0  # without a budget, a CPU run longer than this says so at the start


def parse_duration(text: str | float | int) -> float:
    """Seconds in '10m', '90s', '1h30m', '1.5h' or a bare number of seconds; ValueError otherwise."""
    if isinstance(text, (int, float)):
        seconds = float(text)
    else:
        spec = str(text).strip().lower().replace(" ", "")
        if re.fullmatch(r"\d+(\.\d+)?", spec):
            seconds = float(spec)
        else:
            parts = re.findall(r"(\d+(?:\.\d+)?)([hms])", spec)
            if not parts or "".join(n + u for n, u in parts) != spec:
                raise ValueError(f"not a duration: {text!r} (examples: 10m, 90s, 1h30m)")
            seconds = sum(float(n) * _UNITS[u] for n, u in parts)
    if not math.isfinite(seconds) or seconds <= 0:
        raise ValueError(f"a time budget must be positive, got {text!r}")
    return seconds


def format_duration(seconds: float) -> str:
    """'2 h 05 min', '7 min 30 s', '42 s'."""
    seconds = max(0.0, float(seconds))
    if seconds >= 3600:
        return f"{int(seconds // 3600)} h {int(seconds % 3600 // 60):02d} min"
    if seconds >= 60:
        return f"{int(seconds // 60)} min {int(seconds % 60):02d} s"
    return f"{seconds:.0f} s"


@dataclass
class BudgetPlan:
    """What a time budget chose, as recorded in metrics.json (seconds are wall-clock)."""

    budget_seconds: float
    spent_before_training: float   # loading + initialisation, measured
    step_seconds: float            # median of the probe steps, measured
    growth: float                  # expected mean step time over the run / probe step time
    evaluation_seconds: float      # estimated from one test view
    steps: int                     # chosen
    requested_steps: int           # what --steps (or the default) asked for
    limited_by: str                # "budget" or "steps"
    final_evaluation_seconds: float = 0.0  # the part of evaluation_seconds after the last step
    margin: float = 0.05           # share of the budget kept in reserve

    def as_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        return (f"time budget {format_duration(self.budget_seconds)}: {self.steps} steps at ~"
                f"{1e3 * self.step_seconds * self.growth:.0f} ms (init took "
                f"{format_duration(self.spent_before_training)}, evaluation ~"
                f"{format_duration(self.evaluation_seconds)})")


def plan_steps(budget_seconds: float, spent_seconds: float, step_seconds: float, evaluation_seconds: float,
               requested_steps: int, growth: float = 1.0, min_steps: int = 100, margin: float = 0.05) -> BudgetPlan:
    """The number of steps that ends init + training + evaluation within the budget.

    `growth` scales the probe's step time to the run's mean (e.g. SH degree 0 -> 3, densification);
    `margin` is the share of the budget kept in reserve. The result never exceeds `requested_steps`
    and is at least `min_steps` (a budget too small for even that still runs them: the plan says so)."""
    mean_step = max(step_seconds * growth, 1e-6)
    left = budget_seconds * (1.0 - margin) - spent_seconds - evaluation_seconds
    fit = int(left // mean_step) if left > 0 else 0
    steps = max(min(fit, requested_steps), min(min_steps, requested_steps))
    return BudgetPlan(budget_seconds, spent_seconds, step_seconds, growth, evaluation_seconds, steps,
                      requested_steps, "budget" if fit < requested_steps else "steps", margin=margin)


def step_growth(strategy: str) -> float:
    """Expected mean step time over a run / the time of its first steps.

    From the 2000-step runs of `edgs bench main --scenes lego,fern,dtu_scan24 --budget full` (their
    convergence.csv: seconds per step over the run / over its first 200 steps): EDGS without
    densification 1.04 / 1.02 / 0.90 on fern / dtu_scan24 / lego (the SH degree rises, pruning removes
    little); 3DGS from SfM points 1.6 / 2.1 (the Gaussians grow 6x / 12x); MCMC is assumed to grow alike.
    A growth guessed too low is caught by BudgetGuard, one too high only leaves time unused."""
    return 2.0 if strategy in ("3dgs", "mcmc") else 1.05


class BudgetGuard:
    """Stops a run before its next step would cross the deadline.

    deadline_seconds: training time by which the last step must end (the budget less what was spent
    before training and the evaluation's estimate); check(steps_done, seconds) after each step is True
    when one more step at the recent pace (the mean of the last `window` steps) would not fit."""

    def __init__(self, deadline_seconds: float, window: int = 20):
        self.deadline = float(deadline_seconds)
        self.window = int(window)
        self._marks: list[tuple[int, float]] = []

    def check(self, steps_done: int, seconds: float) -> bool:
        self._marks = (self._marks + [(steps_done, seconds)])[-(self.window + 1):]
        if len(self._marks) < 2:
            return seconds >= self.deadline
        (s0, t0), (s1, t1) = self._marks[0], self._marks[-1]
        pace = (t1 - t0) / max(s1 - s0, 1)
        return seconds + pace > self.deadline


def long_run_warning(steps: int, step_seconds: float, spent_seconds: float, device: str) -> str | None:
    """Without a budget: a message when a CPU run would take longer than LONG_RUN_SECONDS, else None."""
    total = spent_seconds + steps * step_seconds
    if device != "cpu" or total <= LONG_RUN_SECONDS:
        return None
    return (f"this run would take about {format_duration(total)} on this machine ({steps} steps at "
            f"~{1e3 * step_seconds:.0f} ms); shorten it with --time-budget 10m, --steps N or a larger "
            f"--data-factor (a lower resolution)")


# -- measuring a run ----------------------------------------------------------------------
PROBE_STEPS = 5


def probe_step_seconds(trainer, steps: int = PROBE_STEPS) -> float:
    """Median wall time of `steps` training steps (after one warm-up step; each on the run's batch of
    views), run on a copy of the trainer's state: the state, the RNGs and the stage timer are put back
    afterwards, so the run that follows is exactly the run `--steps N` would give."""
    import copy
    import statistics
    import time

    from edgs.train.config import to_dict
    from edgs.train.state import TrainState

    snapshot = copy.deepcopy(trainer.state.payload(to_dict(trainer.config)))
    timer = dict(trainer.timer.seconds)
    times = []
    for step in range(steps + 1):
        t0 = time.perf_counter()
        trainer.train_step(step)
        times.append(time.perf_counter() - t0)
    trainer.state = TrainState.from_payload(snapshot, trainer.device, trainer.config.strategy_optim(), trainer.extent)
    trainer.timer.seconds = timer
    trainer.timer.seconds["budget probe"] = sum(times)
    return statistics.median(times[1:])


def evaluation_seconds(trainer) -> tuple[float, float]:
    """(curve evaluations during training, final evaluation + export) estimated from one test view.

    The final evaluation's allowances (x1.3 for PNG writes, x2 with LPIPS, +3 s for the .ply and the plot)
    are rough guesses, not measurements; the guard absorbs an error in them."""
    import time

    from edgs.train import outputs

    scene = trainer.scene
    views = scene.test_ids[:1] or scene.train_ids[:1]
    t0 = time.perf_counter()
    outputs.quick_eval(trainer.params, scene, views, trainer.config.sh_degree, trainer.background_rgb)
    per_view = time.perf_counter() - t0
    cfg = trainer.config
    curve = len(outputs.eval_steps(cfg)) * len(trainer.convergence_views()) * per_view
    final = len(scene.test_ids) * per_view * (2.0 if cfg.eval.lpips_weights else 1.3) + 3.0
    final += cfg.time_budget_renders * per_view  # e.g. the video edgs run renders afterwards
    return curve, final


def plan_for_trainer(trainer, started: float) -> BudgetPlan:
    """The BudgetPlan of a set-up trainer whose config has a time_budget; `started`: time.perf_counter()
    when the run began (the probe's and the estimate's own time count as spent). Nothing is changed.
    The probe measures a step on the run's batch; under torchrun every rank probes (a step is collective),
    rank 0 estimates the evaluation (it alone evaluates) and every rank takes rank 0's plan."""
    import time

    cfg, parallel = trainer.config, trainer.parallel
    step_seconds = probe_step_seconds(trainer)
    plan = None
    if parallel.is_main:
        curve, final = evaluation_seconds(trainer)
        plan = plan_steps(parse_duration(cfg.time_budget), time.perf_counter() - started, step_seconds,
                          curve + final, cfg.steps, step_growth(cfg.strategy.name))
        plan.final_evaluation_seconds = final
    return parallel.broadcast(plan)


def guard_for(plan: BudgetPlan) -> BudgetGuard:
    """The guard of a planned run: the last step must end before the budget less reserve and final evaluation
    (seconds since the run began)."""
    return BudgetGuard(plan.budget_seconds * (1.0 - plan.margin) - plan.final_evaluation_seconds)


class RunPace:
    """The whole run's clock during training: the budget guard, the ETA of the whole run (training and
    the final evaluation) and, without a budget, the one-time warning that a CPU run will be long."""

    def __init__(self, trainer, window: int = 20):
        import collections

        self.trainer = trainer
        plan = trainer.budget_plan
        self.guard = guard_for(plan) if plan is not None else None
        self.final_seconds = plan.final_evaluation_seconds if plan is not None else 0.0
        self.marks: collections.deque = collections.deque(maxlen=window + 1)
        self.warned = False

    def seconds(self) -> float:
        import time

        return time.perf_counter() - self.trainer.started

    def pace(self) -> float | None:
        """Recent seconds per step (curve evaluations included), None before two steps."""
        if len(self.marks) < 2:
            return None
        (s0, t0), (s1, t1) = self.marks[0], self.marks[-1]
        return (t1 - t0) / max(s1 - s0, 1)

    def eta(self) -> str:
        pace = self.pace()
        if pace is None:
            return "?"
        left = (self.trainer.config.steps - self.marks[-1][0]) * pace + self.final_seconds
        return format_duration(left)

    def after_step(self, step: int) -> bool:
        """Record the step; True when the budget says stop now."""
        now = self.seconds()
        self.marks.append((step, now))
        if self.guard is not None:
            return self.guard.check(step, now)
        if not self.warned and len(self.marks) == self.marks.maxlen:
            self.warned = True
            trainer = self.trainer
            message = long_run_warning(trainer.config.steps - step, self.pace(), now, trainer.device.type)
            if message:
                trainer.log(f"warning: {message}")
        return False
