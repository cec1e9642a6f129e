"""--time-budget arithmetic: durations, the planned step count, the overrun guard, the long-run warning."""
from __future__ import annotations

import pytest

from edgs.train.budget import BudgetGuard, format_duration, long_run_warning, parse_duration, plan_steps


@pytest.mark.parametrize("text, seconds", [("10m", 600), ("90s", 90), ("1h30m", 5400), ("1.5h", 5400),
                                           ("600", 600), (" 2m 30s ", 150), (45, 45)])
def test_durations_parse(text, seconds):
    assert parse_duration(text) == seconds


@pytest.mark.parametrize("text", ["", "ten minutes", "10x", "m10", "-5m", "0", "10m5"])
def test_bad_durations_are_refused(text):
    with pytest.raises(ValueError):
        parse_duration(text)


def test_format_duration():
    assert format_duration(42.4) == "42 s"
    assert format_duration(450) == "7 min 30 s"
    assert format_duration(7500) == "2 h 05 min"


def test_the_plan_fills_the_budget_less_init_evaluation_and_margin():
    # 600 s budget, 5 % reserve = 570 s; 100 s spent, 20 s evaluation -> 450 s of steps at 0.3 s x 1.5
    plan = plan_steps(600, 100, 0.3, 20, requested_steps=30_000, growth=1.5)
    assert plan.steps == 1000 and plan.limited_by == "budget"
    assert 100 + 20 + plan.steps * 0.3 * 1.5 <= 0.95 * 600 + 1e-9
    # a generous budget keeps the requested steps
    plan = plan_steps(3600, 10, 0.01, 5, requested_steps=2000)
    assert plan.steps == 2000 and plan.limited_by == "steps"
    # a budget already spent still trains the minimum
    assert plan_steps(60, 100, 0.5, 10, requested_steps=30_000, min_steps=100).steps == 100
    assert plan_steps(60, 100, 0.5, 10, requested_steps=50, min_steps=100).steps == 50


def test_the_guard_stops_before_a_step_would_cross_the_deadline():
    guard = BudgetGuard(deadline_seconds=10.0, window=5)
    stopped_at = None
    for step in range(1, 1000):
        seconds = 0.5 * step if step < 10 else 4.5 + 1.0 * (step - 9)  # the pace doubles after step 9
        if guard.check(step, seconds):
            stopped_at = (step, seconds)
            break
    assert stopped_at is not None
    step, seconds = stopped_at
    assert seconds <= 10.0 and seconds + 1.0 > 10.0  # one more step at the recent pace would overrun


def test_long_cpu_runs_say_so_with_the_flags_that_shorten_them():
    message = long_run_warning(30_000, 0.45, 120, "cpu")
    assert message is not None and "3 h 47 min" in message and "--time-budget" in message
    assert long_run_warning(30_000, 0.45, 120, "cuda") is None
    assert long_run_warning(2000, 0.45, 120, "cpu") is None
