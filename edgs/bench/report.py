"""docs/paper_results.md and its PNG plots, generated from the result files only.

Every number in the report is read from `<out>/<suite>/<scene>/<config>.json`; nothing is
typed by hand except the "Reading" section, which a person fills in and which is kept
when the report is regenerated (text between the READING markers).
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from edgs.bench.curves import time_to_target
from edgs.bench.runner import ResultStore, machine_info
from edgs.bench.suites import Suite

READING_BEGIN = "<!-- READING:BEGIN (kept when the report is regenerated) -->"
READING_END = "<!-- READING:END -->"
READING_PLACEHOLDER = ("_To be written by a person after looking at the numbers and plots above: what "
                       "reproduces the paper, what does not, and why (budget, data, CPU)._")

METRICS = (("psnr", "PSNR ↑", 2), ("ssim", "SSIM ↑", 3), ("lpips", "LPIPS ↓", 3))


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
    values = [p[name] for p in record.get("curve") or [] if _finite(p.get(name))]
    return values[-1] if values else None


def first_curve_value(record: dict, name: str):
    """The value of `name` at the first curve point (step 0: the init as rendered)."""
    values = [p[name] for p in record.get("curve") or [] if _finite(p.get(name))]
    return values[0] if values else None


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not math.isnan(v)


def curve_xy(record: dict, name: str) -> list[tuple[float, float]]:
    return [(p["seconds"], p[name]) for p in record.get("curve") or []
            if _finite(p.get(name)) and _finite(p.get("seconds"))]


# -- tables -----------------------------------------------------------------------
def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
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
    return _md_table(header, rows), reasons


def mean_table(records: list[dict], config_order: list[str], scenes: list[str]) -> list[str]:
    """Mean over scenes of each configuration (finished runs only; the count says how many)."""
    rows = []
    for name in config_order:
        ok = [r for r in records if r["config"] == name and r.get("status") == "ok"]
        if not ok:
            continue
        label = ok[0]["label"]

        def mean(values):
            vals = [v for v in values if _finite(v)]
            return sum(vals) / len(vals) if vals else None

        rows.append([f"{label} (`{name}`)", f"{len(ok)}/{len(scenes)}",
                     fmt(mean(metric(r, "psnr") for r in ok), 2), fmt(mean(metric(r, "ssim") for r in ok), 3),
                     fmt(mean(metric(r, "lpips") for r in ok), 3),
                     fmt(mean((r.get("seconds") or {}).get("total") for r in ok), 1),
                     fmt_count(mean(r.get("num_gaussians") for r in ok))])
    header = ["configuration", "scenes", "PSNR ↑", "SSIM ↑", "LPIPS ↓", "wall s (incl. init)", "#Gaussians"]
    return _md_table(header, rows)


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


def _ttt_cell(entry: dict) -> str:
    if entry["seconds"] is None:
        return "not reached" if entry["target"] is not None else "n/a"
    frac = entry["fraction"]
    return f"{entry['seconds']:.1f} s" + (f" ({100 * frac:.0f}%)" if frac is not None else "")


# -- plots ------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(records_by_scene: dict[str, list[dict]], config_order: list[str], path: Path,
                metric_name: str = "psnr") -> Path | None:
    """Test metric over wall time (incl. init), one panel per scene (paper Fig. teaser)."""
    scenes = [s for s, recs in records_by_scene.items() if any(curve_xy(r, metric_name) for r in recs)]
    if not scenes:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.6 * len(scenes), 3.6), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        by_config = {r["config"]: r for r in records_by_scene[scene]}
        for name in config_order:
            r = by_config.get(name)
            xy = curve_xy(r, metric_name) if r else []
            if xy:
                ax.plot([p[0] for p in xy], [p[1] for p in xy], marker=".", label=r["label"])
        ax.set_title(scene)
        ax.set_xlabel("wall time incl. init (s)")
        ax.set_ylabel(f"test {metric_name.upper()}")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return _save(fig, path)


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


def plot_sweep(records: list[dict], path: Path, reference: str = "3dgs",
               panels: dict[str, str] | None = None) -> Path | None:
    """Metric against the swept value, one panel per (sweep panel, metric); one line per scene
    and group, the reference configuration (3DGS) as a dashed line per scene."""
    by_panel = sweep_lines(records, panels)
    if not by_panel:
        return None
    names = ["psnr", "ssim", "lpips"]
    names = [m for m in names if any(_finite(metric(r, m)) for r in records if r.get("status") == "ok")]
    plt = _plt()
    titles = sorted(by_panel)
    fig, axes = plt.subplots(len(names), len(titles), figsize=(4.2 * len(titles), 3.0 * len(names)), squeeze=False)
    scenes = sorted({r["scene"] for r in records})
    colors = {s: f"C{i}" for i, s in enumerate(scenes)}
    for j, title in enumerate(titles):
        lines = by_panel[title]
        groups = sorted({g for _, g in lines})
        styles = {g: ("-o", "-s", "-^", "-D")[k % 4] for k, g in enumerate(groups)}
        for i, m in enumerate(names):
            ax = axes[i][j]
            for (scene, group), pts in sorted(lines.items()):
                xy = [(x, metric(r, m)) for x, r in pts if _finite(metric(r, m))]
                if xy:
                    label = scene if len(groups) == 1 else f"{scene}, {group}"
                    ax.plot([p[0] for p in xy], [p[1] for p in xy], styles[group], color=colors[scene], label=label)
            for scene in scenes:
                ref = next((r for r in records if r["scene"] == scene and r["config"] == reference
                            and r.get("status") == "ok" and _finite(metric(r, m))), None)
                if ref:
                    ax.axhline(metric(ref, m), color=colors[scene], ls="--", lw=1, label=f"{scene} 3DGS")
            ax.set_xlabel(title)
            ax.set_ylabel(m.upper())
            ax.grid(alpha=0.3)
            if i == 0 and (len(groups) > 1 or j == len(titles) - 1):
                ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


MOTION_KEYS = (("displacement_position", "position displacement"),
               ("trajectory_position", "position trajectory length"),
               ("displacement_color", "colour displacement"), ("trajectory_color", "colour trajectory length"))


def plot_motion(records: list[dict], path: Path) -> Path | None:
    """Histograms of displacement and trajectory length (log x), per scene and quantity."""
    import numpy as np

    ok = [r for r in records if r.get("status") == "ok" and r.get("motion")]
    scenes = sorted({r["scene"] for r in ok})
    if not scenes:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(scenes), 4, figsize=(16, 3.0 * len(scenes)), squeeze=False)
    for i, scene in enumerate(scenes):
        recs = [r for r in ok if r["scene"] == scene]
        for j, (key, title) in enumerate(MOTION_KEYS):
            ax = axes[i][j]
            vals = {r["label"]: np.asarray(r["motion"]["values"][key], float) for r in recs}
            positive = np.concatenate([v[v > 0] for v in vals.values()] or [np.ones(1)])
            if positive.size == 0:
                positive = np.ones(1)
            lo, hi = positive.min(), max(positive.max(), positive.min() * 10)
            bins = np.logspace(np.log10(lo), np.log10(hi), 40)
            for label, v in vals.items():
                ax.hist(np.clip(v, lo, hi), bins=bins, alpha=0.5, label=label)
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(plt.NullFormatter())
            ax.set_title(f"{scene}: {title}", fontsize=9)
            ax.set_xlabel("normalised scene units" if "position" in key else "RGB")
        axes[i][0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    plt = _plt()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


# -- the document -----------------------------------------------------------------
def _existing_reading(path: Path) -> str | None:
    if not path.is_file():
        return None
    text = path.read_text()
    if READING_BEGIN in text and READING_END in text:
        return text.split(READING_BEGIN, 1)[1].split(READING_END, 1)[0].strip("\n")
    return None


def _rel(path: Path, start: Path) -> str:
    return os.path.relpath(path, start).replace(os.sep, "/")


def suite_section(suite: Suite, store: ResultStore, scenes: list[str], figures_dir: Path,
                  report_dir: Path) -> tuple[list[str], list[str]]:
    """Markdown lines of one suite and its automatic factual statements."""
    records = store.records(suite.name, scenes)
    order = [c.name for c in suite.configs]
    records = [r for r in records if r["config"] in order]
    lines = [f"## {suite.title} (`{suite.name}`)", "", f"Paper: {suite.paper_ref}."]
    if suite.paper_claim:
        lines += ["", f"What the paper reports (for orientation; other data, GPU, 30k steps): {suite.paper_claim}"]
    if suite.note:
        lines += ["", suite.note]
    facts: list[str] = []
    if not records:
        return lines + ["", "_No results yet for this suite._", ""], facts
    by_scene = {s: [r for r in records if r["scene"] == s] for s in scenes if any(r["scene"] == s for r in records)}
    budgets = {(r["budget"]["name"], r["budget"]["steps"]) for r in records}
    lines += ["", "Budget: " + ", ".join(f"`{n}`, {s} steps" for n, s in sorted(budgets)) + "."]
    from edgs.bench.runner import code_version

    versions = sorted({r.get("code_version") or "unknown" for r in records if r.get("status") == "ok"})
    if len(versions) > 1 or (versions and versions[0] != code_version()):
        lines += ["", f"**Warning:** these results come from {len(versions)} code version(s) "
                      f"({', '.join(versions)}; current {code_version()}): numbers may not be comparable; "
                      "`--stale` recomputes the out-of-date ones."]
    commands = sorted({r.get("command") for r in records if r.get("command")})
    if commands:
        lines += ["", "Produced by: " + "; ".join(f"`{c}`" for c in commands) + "."]
    for scene, recs in by_scene.items():
        table, reasons = metrics_table(recs, order)
        note = recs[0].get("scene_spec", {}).get("note", "")
        lines += ["", f"### {suite.name}: {scene}" + (f" — {note}" if note else ""), "", *table]
        if reasons:
            lines += [""] + [f"- {x}" for x in reasons]
    if len(by_scene) > 1:
        lines += ["", f"### {suite.name}: mean over scenes", "", *mean_table(records, order, list(by_scene))]
    stem = f"bench_{suite.name}"
    if suite.kind == "table":
        fig = plot_curves(by_scene, order, figures_dir / f"{stem}_psnr_vs_time.png")
        if fig:
            lines += ["", f"![PSNR over wall time, {suite.name}]({_rel(fig, report_dir)})"]
        if suite.baseline:
            lines += _time_to_target_lines(suite, by_scene, facts)
    elif suite.kind == "sweep":
        facts += _sweep_facts(suite, records)
        fig = plot_sweep(records, figures_dir / f"{stem}_sweep.png", panels=sweep_panels(suite))
        if fig:
            lines += ["", f"![{suite.title}]({_rel(fig, report_dir)})"]
    elif suite.kind == "motion":
        lines += _motion_lines(records, facts)
        fig = plot_motion(records, figures_dir / f"{stem}_histograms.png")
        if fig:
            lines += ["", f"![Gaussian motion histograms]({_rel(fig, report_dir)})"]
    return lines + [""], facts


def _time_to_target_lines(suite: Suite, by_scene: dict, facts: list[str]) -> list[str]:
    base_label = next((c.label for c in suite.configs if c.name == suite.baseline), suite.baseline)
    rows = []
    for scene, recs in by_scene.items():
        entries = time_to_baseline(recs, suite.baseline)
        base = next((r for r in recs if r["config"] == suite.baseline and r.get("status") == "ok"), None)
        for e in entries:
            rows.append([scene, f"{e['label']} (`{e['config']}`)", _ttt_cell(e["psnr"]), _ttt_cell(e["ssim"])])
            if e["config"] == suite.baseline or base is None:
                continue
            total = (base.get("seconds") or {}).get("total")
            p = e["psnr"]
            if p["seconds"] is not None and p["fraction"] is not None:
                facts.append(f"{suite.name}/{scene}: {e['label']} reached the {base_label} final curve PSNR "
                             f"({p['target']:.2f} dB) after {p['seconds']:.1f} s, {100 * p['fraction']:.0f}% of "
                             f"the {base_label} wall time ({total:.1f} s).")
            elif p["target"] is not None:
                facts.append(f"{suite.name}/{scene}: {e['label']} did not reach the {base_label} final curve PSNR "
                             f"({p['target']:.2f} dB) within its budget.")
            r = next(x for x in recs if x["config"] == e["config"])
            dp = _diff(metric(r, "psnr"), metric(base, "psnr"))
            if dp is not None:
                facts.append(f"{suite.name}/{scene}: final test PSNR of {e['label']} minus {base_label}: {dp:+.2f} dB "
                             f"({fmt_count(r.get('num_gaussians'))} vs "
                             f"{fmt_count(base.get('num_gaussians'))} Gaussians).")
    if not rows:
        return []
    return ["", f"Time to reach the {base_label} final PSNR / SSIM (from convergence.csv, linear interpolation, "
                "wall time incl. init; % of the baseline's wall time):", "",
            *_md_table(["scene", "configuration", "to PSNR", "to SSIM"], rows)]


def _sweep_facts(suite: Suite, records: list[dict]) -> list[str]:
    """Per scene and sweep: final PSNR at the smallest and the largest swept value; where groups
    share a panel (EDGS and 3DGS over training views), their PSNR difference at each value."""
    facts = []
    ok = [r for r in records if r.get("status") == "ok" and r.get("x") is not None and _finite(metric(r, "psnr"))]
    for scene in sorted({r["scene"] for r in ok}):
        for group in sorted({r["group"] for r in ok if r["scene"] == scene}):
            pts = sorted((r["x"], metric(r, "psnr")) for r in ok if r["scene"] == scene and r["group"] == group)
            if len(pts) < 2:
                continue
            best = max(pts, key=lambda p: p[1])
            facts.append(f"{suite.name}/{scene}, {group}: PSNR {pts[0][1]:.2f} dB at {pts[0][0]:g}, "
                         f"{pts[-1][1]:.2f} dB at {pts[-1][0]:g} (best {best[1]:.2f} dB at {best[0]:g}).")
    for title, lines in sorted(sweep_lines(ok, sweep_panels(suite)).items()):
        groups = sorted({g for _, g in lines})
        if len(groups) != 2:
            continue
        for scene in sorted({s for s, _ in lines}):
            first = {x: metric(r, "psnr") for x, r in lines.get((scene, groups[0]), [])}
            second = {x: metric(r, "psnr") for x, r in lines.get((scene, groups[1]), [])}
            for x in sorted(set(first) & set(second)):
                facts.append(f"{suite.name}/{scene}, {x:g} {title}: {groups[1]} minus {groups[0]} "
                             f"{second[x] - first[x]:+.2f} dB ({second[x]:.2f} vs {first[x]:.2f}).")
    return facts


def _diff(a, b):
    return a - b if _finite(a) and _finite(b) else None


def _moved_medians(motion: dict) -> tuple[int, dict]:
    """(count, medians) over the surviving tracked Gaussians that moved at all (a Gaussian that
    no view ever sees, e.g. a random point hidden inside an object, gets no gradient)."""
    values = {k: np.asarray(v, float) for k, v in motion["values"].items()}
    moved = values["trajectory_position"] > 1e-9
    return int(moved.sum()), {k: float(np.median(v[moved])) if moved.any() else None for k, v in values.items()}


def _motion_lines(records: list[dict], facts: list[str]) -> list[str]:
    ok = [r for r in records if r.get("status") == "ok" and r.get("motion")]
    if not ok:
        return []
    rows, moved_rows = [], []
    for r in ok:
        m = r["motion"]
        n_moved, moved_median = _moved_medians(m)
        rows.append([r["scene"], r["label"], f"{m['alive']}/{m['tracked']}"] +
                    [fmt(m["median"][k], 4) for k, _ in MOTION_KEYS])
        moved_rows.append([r["scene"], r["label"], f"{n_moved}/{m['alive']}"] +
                          [fmt(moved_median[k], 4) for k, _ in MOTION_KEYS])
    lines = ["", "Medians over the tracked Gaussians that survive to the end (positions in the trainer's "
                 "normalised scene units, colours as RGB):", "",
             *_md_table(["scene", "configuration", "alive/tracked"] + [t for _, t in MOTION_KEYS], rows),
             "", "The same over the survivors that moved at all (Gaussians no view sees get no gradient "
                 "and stay put; random inits have many):", "",
             *_md_table(["scene", "configuration", "moved/alive"] + [t for _, t in MOTION_KEYS], moved_rows)]
    for scene in sorted({r["scene"] for r in ok}):
        edgs = next((r for r in ok if r["scene"] == scene and r["config"] == "edgs"), None)
        base = next((r for r in ok if r["scene"] == scene and r["config"] == "3dgs"), None)
        if not (edgs and base):
            continue
        moved_a, moved_b = _moved_medians(edgs["motion"])[1], _moved_medians(base["motion"])[1]
        for key, title in MOTION_KEYS:
            a, b = moved_a[key], moved_b[key]
            if a and b:
                facts.append(f"motion/{scene}: median {title} of 3DGS is {b / a:.1f}x that of EDGS "
                             f"({b:.4g} vs {a:.4g}; Gaussians that moved).")
    return lines


def write_report(path: str | Path, suites: list[Suite], store: ResultStore, scenes: list[str],
                 figures_dir: str | Path, command: str) -> Path:
    """Write the report (atomically), keeping an existing Reading section."""
    path, figures_dir = Path(path), Path(figures_dir)
    report_dir = path.parent
    reading = _existing_reading(path) or READING_PLACEHOLDER
    machine = machine_info()
    lines = ["# Paper comparisons at CPU budgets", "",
             "_Generated by `edgs bench` from the result files; do not edit by hand except the Reading section._", "",
             f"Command: `{command}`", "",
             f"Machine: {machine.get('cpu') or 'unknown CPU'}, {machine.get('cores')} cores, "
             f"torch {machine.get('torch')} ({machine.get('torch_threads')} threads), "
             f"{'CUDA ' + machine['cuda'] if machine.get('cuda') else 'no CUDA'}, {machine.get('system')}.", "",
             f"Result files: `{store.root}`.", ""]
    budgets = {}
    for s in suites:
        for r in store.records(s.name, scenes):
            budgets[r["budget"]["name"], r["budget"]["steps"]] = r["budget"]
    if budgets:
        lines += ["Budgets (the same for every configuration of a suite):", ""]
        for (name, _), b in sorted(budgets.items()):
            lines.append(f"- `{name}`: {b['steps']} steps, EDGS init {b['num_refs']} reference views x "
                         f"{b['matches_per_ref']} matches, {b['neighbours']} neighbours; random init "
                         f"{b['random_points']} points; curve every {b['eval_every']} steps on "
                         f"{b['convergence_views']} test views; seed {b['seed']}.")
        lines.append("")
    all_facts: list[str] = []
    body: list[str] = []
    for s in suites:
        section, facts = suite_section(s, store, scenes, figures_dir, report_dir)
        body += section
        all_facts += facts
    lines += ["Protocol at CPU budgets: every configuration of a suite gets the same step budget; the step "
              "thresholds of the authors' 30k-step schedule (position-LR decay, EDGS pruning / opacity decay, "
              "ADC and MCMC refine windows, opacity reset) are scaled by steps / 30000 (`scale_schedule`), the SH "
              "degree grows every 1000 x steps / 30000 steps; learning rates are the paper's. Wall time includes "
              "initialisation (and any harness-side init post-processing), excludes evaluation. Curves are test "
              "PSNR / SSIM on a few test views rendered in memory; final metrics use all test views (3DGS protocol). "
              "EDGS init sizes are scaled to the budget (the paper: 180 references x 20k matches); 'EDGS init + "
              "ADC/MCMC' uses 140/180 of the references and 8.5k/20k of the matches, as in Table ours_plus_adc.", ""]
    lines += ["How to reproduce (results are resumable; a finished configuration is never recomputed):", "",
              "```", "edgs bench quick   # ~15 min on 2 CPU cores: EDGS vs 3DGS on lego and fern, motion on lego",
              "edgs bench full    # every suite (same budget; reuses the quick runs), ~3 h on 2 CPU cores",
              "edgs bench SUITE --scenes lego,fern --budget full --steps N   # one suite, other budget",
              "edgs bench full --list   # the jobs and a time estimate from earlier runs", "```", ""]
    lines += ["## Automatic comparisons", ""]
    lines += [f"- {f}" for f in all_facts] or ["_None yet._"]
    lines += ["", "## Reading", "", READING_BEGIN, reading, READING_END, "", *body]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)
    return path
