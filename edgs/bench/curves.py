"""Convergence curves (test PSNR/SSIM against wall time) and time to reach a target."""
from __future__ import annotations

import csv
import math
from pathlib import Path

CURVE_COLUMNS = ("step", "seconds", "loss", "psnr", "ssim", "num_gaussians")


def read_convergence_csv(path: str | Path) -> list[dict]:
    """Rows of a trainer's convergence.csv as dicts of floats (missing/empty cells -> nan).

    Columns: step, seconds (wall clock including initialisation), loss, psnr, ssim,
    num_gaussians. Rows are sorted by step.
    """
    path = Path(path)
    rows = []
    with path.open(newline="") as f:
        for raw in csv.DictReader(f):
            row = {}
            for key in CURVE_COLUMNS:
                value = (raw.get(key) or "").strip()
                try:
                    row[key] = float(value) if value else math.nan
                except ValueError:
                    row[key] = math.nan
            rows.append(row)
    rows.sort(key=lambda r: r["step"])
    return rows


def curve_points(rows: list[dict], metric: str, time_offset: float = 0.0) -> list[tuple[float, float]]:
    """(seconds + time_offset, value) for rows where `metric` was evaluated."""
    return [(r["seconds"] + time_offset, r[metric]) for r in rows
            if not math.isnan(r.get(metric, math.nan)) and not math.isnan(r["seconds"])]


def time_to_target(points: list[tuple[float, float]], target: float,
                   higher_is_better: bool = True) -> float | None:
    """First time at which a curve reaches `target`, linearly interpolated between evaluations.

    `points` are (seconds, value) in time order. Returns None when the curve never reaches
    the target. If the first evaluation already reaches it, its time is returned (nothing is
    known before it).
    """
    sign = 1.0 if higher_is_better else -1.0
    prev = None
    for t, v in points:
        if sign * (v - target) >= 0:
            if prev is None:
                return float(t)
            t0, v0 = prev
            dv = v - v0
            if dv == 0:
                return float(t)
            return float(t0 + (target - v0) / dv * (t - t0))
        prev = (t, v)
    return None
