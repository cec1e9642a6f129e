"""The numbers of the bench report: formatting, per-scene and mean tables, time to a target, sweep lines.

Records are the result files' dicts (edgs.bench.runner: `metrics`, `seconds`, `curve`, `motion`, ...);
tables are lists of markdown lines.
"""
from __future__ import annotations

import math

from edgs.bench.curves import time_to_target
from edgs.bench.suites import Suite

MOTION_KEYS = (("displacement_position", "position displacement"),
               ("trajectory_position", "position trajectory length"),
               ("displacement_color", "colour displacement"), ("trajectory_color", "colour trajectory length"))


# -- number formatting (tests parse these back) --------------------------------------
def fmt(value, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def fmt_count(value) -> str:
    return "n/a" if value is None else f"{int(value):d}"


def metric(record: dict, name: str):
    return (record.get("metrics") or {}).get(name)


def final_curve_value(record: dict, name: str):
    """The last evaluated value of `name` on the convergence curve (None if none)."""
    values = [p[name] for p in record.get("curve") or [] if finite(p.get(name))]
    return values[-1] if values else None


def first_curve_value(record: dict, name: str):
    """The value of `name` at the first curve point (step 0: the init as rendered)."""
    values = [p[name] for p in record.get("curve") or [] if finite(p.get(name))]
    return values[0] if values else None


def finite(v) -> bool:
    return isinstance(v, (int, float)) and not math.isnan(v)


def curve_xy(record: dict, name: str) -> list[tuple[float, float]]:
    return [(p["seconds"], p[name]) for p in record.get("curve") or []
            if finite(p.get(name)) and finite(p.get("seconds"))]


# -- tables -----------------------------------------------------------------------
def md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def metrics_table(records: list[dict], config_order: list[str]) -> tuple[list[str], list[str]]:
    """Rows of one scene: config, PSNR, SSIM, LPIPS, wall s (incl. init), init s, #Gaussians."""
    by_config = {r["config"]: r for r in records}
    rows, reasons, lpips_missing = [], [], {}
    for name in config_order:
        r = by_config.get(name)
        if r is None:
            continue
        if r.get("status") != "ok":
            rows.append([f"{r['label']} (`{name}`)", *([r.get("status", "?")] + [""] * 6)])
            reasons.append(f"`{name}` {r.get('status')}: {r.get('reason', '')}")
            continue
        seconds = r.get("seconds") or {}
        lp = metric(r, "lpips")
        if lp is None:
            lpips_missing.setdefault(metric(r, "lpips_reason") or "not reported", []).append(f"`{name}`")
        rows.append([f"{r['label']} (`{name}`)", fmt(metric(r, "psnr"), 2), fmt(metric(r, "ssim"), 3), fmt(lp, 3),
                     fmt(seconds.get("total"), 1), fmt(seconds.get("init"), 1), fmt_count(r.get("num_gaussians")),
                     fmt(first_curve_value(r, "psnr"), 2)])
    for reason, names in lpips_missing.items():
        reasons.append(f"LPIPS n/a for {', '.join(names)}: {reason}")
    header = ["configuration", "PSNR ↑", "SSIM ↑", "LPIPS ↓", "wall s (incl. init)", "init s", "#Gaussians",
              "PSNR at step 0"]
    return md_table(header, rows), reasons


def mean_table(records: list[dict], config_order: list[str], scenes: list[str]) -> list[str]:
    """Mean over scenes of each configuration (finished runs only; the count says how many)."""
    rows = []
    for name in config_order:
        ok = [r for r in records if r["config"] == name and r.get("status") == "ok"]
        if not ok:
            continue
        label = ok[0]["label"]

        def mean(values):
            vals = [v for v in values if finite(v)]
            return sum(vals) / len(vals) if vals else None

        rows.append([f"{label} (`{name}`)", f"{len(ok)}/{len(scenes)}",
                     fmt(mean(metric(r, "psnr") for r in ok), 2), fmt(mean(metric(r, "ssim") for r in ok), 3),
                     fmt(mean(metric(r, "lpips") for r in ok), 3),
                     fmt(mean((r.get("seconds") or {}).get("total") for r in ok), 1),
                     fmt_count(mean(r.get("num_gaussians") for r in ok))])
    header = ["configuration", "scenes", "PSNR ↑", "SSIM ↑", "LPIPS ↓", "wall s (incl. init)", "#Gaussians"]
    return md_table(header, rows)


def time_to_baseline(records: list[dict], baseline: str) -> list[dict]:
    """Per configuration: time to reach the baseline's final curve PSNR and SSIM.

    The targets are the baseline's last convergence-curve values (same test views and
    in-memory evaluation as every curve), times include initialisation, `fraction` is the
    time over the baseline's total wall time.
    """
    base = next((r for r in records if r["config"] == baseline and r.get("status") == "ok"), None)
    if base is None:
        return []
    out = []
    total = (base.get("seconds") or {}).get("total")
    for r in records:
        if r.get("status") != "ok":
            continue
        entry = {"config": r["config"], "label": r["label"]}
        for name in ("psnr", "ssim"):
            target = final_curve_value(base, name)
            t = time_to_target(curve_xy(r, name), target) if target is not None else None
            entry[name] = {"target": target, "seconds": t,
                           "fraction": (t / total) if (t is not None and total) else None}
        out.append(entry)
    return out


def time_to_target_cell(entry: dict) -> str:
    if entry["seconds"] is None:
        return "not reached" if entry["target"] is not None else "n/a"
    frac = entry["fraction"]
    return f"{entry['seconds']:.1f} s" + (f" ({100 * frac:.0f}%)" if frac is not None else "")



# -- sweeps ------------------------------------------------------------------------
def sweep_panels(suite: Suite) -> dict[str, str]:
    """Group -> shared plot panel, for the suite's configurations that name one."""
    return {c.group: c.panel for c in suite.configs if c.group and c.panel}


def sweep_lines(records: list[dict], panels: dict[str, str] | None = None) -> dict[str, dict]:
    """Sweep points by panel: {panel: {(scene, group): [(x, record), ...] sorted by x}}.

    `panels` maps a group to the panel (x-axis) it is drawn in; groups without an entry get
    their own panel, named after the group."""
    panels = panels or {}
    out: dict[str, dict] = {}
    for r in records:
        group = r.get("group")
        if not group or r.get("x") is None or r.get("status") != "ok":
            continue
        line = out.setdefault(panels.get(group) or group, {}).setdefault((r["scene"], group), [])
        line.append((r["x"], r))
    for lines in out.values():
        for pts in lines.values():
            pts.sort(key=lambda p: p[0])
    return out

