"""PNG plots of convergence (matplotlib, Agg backend, written atomically)."""
from __future__ import annotations

import csv
from pathlib import Path

from edgs.io.files import save_figure


def read_convergence(path: str | Path) -> list[dict]:
    """Rows of a convergence.csv as dicts of floats (empty cells -> None)."""
    rows = []
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            rows.append({k: (float(v) if v not in ("", "None", None) else None) for k, v in row.items()})
    return rows


def plot_psnr_over_time(runs: dict[str, str | Path], out_png: str | Path, title: str = "") -> Path:
    """One line per run (label -> convergence.csv): test PSNR (dB) against wall time (s, init included)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for label, csv_path in runs.items():
        rows = [r for r in read_convergence(csv_path) if r.get("psnr") is not None]
        if rows:
            ax.plot([r["seconds"] for r in rows], [r["psnr"] for r in rows], marker="o", ms=3, label=label)
    ax.set_xlabel("wall time incl. initialisation (s)")
    ax.set_ylabel("test PSNR (dB)")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    if runs:
        ax.legend()
    fig.tight_layout()
    return save_figure(fig, out_png)
