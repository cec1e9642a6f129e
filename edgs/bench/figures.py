"""The PNG figures of the bench report (matplotlib, Agg backend, written atomically by edgs.io.files)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from edgs.bench.tables import MOTION_KEYS, curve_xy, finite, metric, sweep_lines
from edgs.io.files import save_figure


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



def plot_sweep(records: list[dict], path: Path, reference: str = "3dgs",
               panels: dict[str, str] | None = None) -> Path | None:
    """Metric against the swept value, one panel per (sweep panel, metric); one line per scene
    and group, the reference configuration (3DGS) as a dashed line per scene."""
    by_panel = sweep_lines(records, panels)
    if not by_panel:
        return None
    names = ["psnr", "ssim", "lpips"]
    names = [m for m in names if any(finite(metric(r, m)) for r in records if r.get("status") == "ok")]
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
                xy = [(x, metric(r, m)) for x, r in pts if finite(metric(r, m))]
                if xy:
                    label = scene if len(groups) == 1 else f"{scene}, {group}"
                    ax.plot([p[0] for p in xy], [p[1] for p in xy], styles[group], color=colors[scene], label=label)
            for scene in scenes:
                ref = next((r for r in records if r["scene"] == scene and r["config"] == reference
                            and r.get("status") == "ok" and finite(metric(r, m))), None)
                if ref:
                    ax.axhline(metric(ref, m), color=colors[scene], ls="--", lw=1, label=f"{scene} 3DGS")
            ax.set_xlabel(title)
            ax.set_ylabel(m.upper())
            ax.grid(alpha=0.3)
            if i == 0 and (len(groups) > 1 or j == len(titles) - 1):
                ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_motion(records: list[dict], path: Path) -> Path | None:
    """Histograms of displacement and trajectory length (log x), per scene and quantity."""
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
    return save_figure(fig, path, dpi=110)
