"""docs/paper_results.md, generated from the result files only: the document, its sections and the
automatic factual statements (numbers and tables: edgs.bench.tables; PNG plots: edgs.bench.figures).

Every number in the report is read from `<out>/<suite>/<scene>/<config>.json`; nothing is
typed by hand except the "Reading" section, which a person fills in and which is kept
when the report is regenerated (text between the READING markers).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from edgs.bench.figures import plot_curves, plot_motion, plot_sweep
from edgs.bench.runner import ResultStore, machine_info
from edgs.bench.suites import Suite
from edgs.bench.tables import (MOTION_KEYS, finite, fmt, fmt_count, md_table, mean_table, metric, metrics_table,
                               sweep_lines, sweep_panels, time_to_baseline, time_to_target_cell)
from edgs.io.files import write_text

READING_BEGIN = "<!-- READING:BEGIN (kept when the report is regenerated) -->"
READING_END = "<!-- READING:END -->"
READING_PLACEHOLDER = ("_To be written by a person after looking at the numbers and plots above: what "
                       "reproduces the paper, what does not, and why (budget, data, CPU)._")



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
            rows.append([scene, f"{e['label']} (`{e['config']}`)", time_to_target_cell(e["psnr"]), time_to_target_cell(e["ssim"])])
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
            *md_table(["scene", "configuration", "to PSNR", "to SSIM"], rows)]


def _sweep_facts(suite: Suite, records: list[dict]) -> list[str]:
    """Per scene and sweep: final PSNR at the smallest and the largest swept value; where groups
    share a panel (EDGS and 3DGS over training views), their PSNR difference at each value."""
    facts = []
    ok = [r for r in records if r.get("status") == "ok" and r.get("x") is not None and finite(metric(r, "psnr"))]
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
    return a - b if finite(a) and finite(b) else None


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
             *md_table(["scene", "configuration", "alive/tracked"] + [t for _, t in MOTION_KEYS], rows),
             "", "The same over the survivors that moved at all (Gaussians no view sees get no gradient "
                 "and stay put; random inits have many):", "",
             *md_table(["scene", "configuration", "moved/alive"] + [t for _, t in MOTION_KEYS], moved_rows)]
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
              "degree grows every 1000 x steps / 30000 steps (EDGS without densification: every band from step 0, "
              "strategy.edgs.sh_degree_interval); learning rates are the paper's except EDGS's colour and "
              "scale and position rates (x4, x8, x1.5: strategy.edgs.sh_lr_scale, scales_lr_scale, means_lr_scale). Wall time includes "
              "initialisation (and any harness-side init post-processing), excludes evaluation. Curves are test "
              "PSNR / SSIM on the budget's curve views (evenly spread test views) rendered in memory; final "
              "metrics use all test views (3DGS protocol). "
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
    return write_text(path, "\n".join(lines) + "\n")

