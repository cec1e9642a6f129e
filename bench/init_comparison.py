"""Old EDGS init vs new EDGS init vs 3DGS, per scene: one PSNR-over-time plot and a table.

    .venv/bin/python bench/init_comparison.py --out docs/figures/init2 \
        --scene fern /work/lab/runs/old_fern runs/bench2/runs/main/fern/edgs/train runs/bench2/runs/main/fern/3dgs/train \
        --scene dtu_scan24 ...

Each --scene takes NAME OLD_RUN NEW_RUN 3DGS_RUN (run folders with convergence.csv and
metrics.json). Prints a markdown table: init matching coverage and epipolar error, the
step-0 PSNR (test curve views) and mean alpha (training views), the final test PSNR / SSIM,
wall times, and when each EDGS run first reaches the 3DGS run's final curve PSNR (linear
interpolation in convergence.csv, init included).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def time_to(rows: list[dict], target: float) -> float | None:
    """First wall time (s) at which the curve reaches `target` dB (linear interpolation)."""
    prev = None
    for r in rows:
        if r["psnr"] >= target:
            if prev is None:
                return r["seconds"]
            f = (target - prev["psnr"]) / (r["psnr"] - prev["psnr"])
            return prev["seconds"] + f * (r["seconds"] - prev["seconds"])
        prev = r
    return None


def summary(run: Path) -> dict:
    from edgs.eval.plots import read_convergence

    metrics = json.loads((run / "metrics.json").read_text())
    rows = [r for r in read_convergence(run / "convergence.csv") if r.get("psnr") is not None]
    quality = metrics.get("init_quality", {})
    return {"rows": rows, "test": metrics["test"], "total": metrics["seconds"]["total"],
            "init": metrics["seconds"]["init"], "gaussians": metrics["initial_gaussians"],
            "matching": quality.get("matching", {}), "step0_train": quality.get("step0_train", {})}


def main() -> None:
    from edgs.eval.plots import plot_psnr_over_time

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", nargs=4, action="append", required=True, metavar=("NAME", "OLD", "NEW", "3DGS"))
    p.add_argument("--out", required=True, help="folder for init_comparison_<scene>.png")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print("| scene | run | init Gaussians | coverage | epipolar median / p90 (px) | step-0 PSNR (test curve) | "
          "step-0 train PSNR / mean alpha | test PSNR | SSIM | init s | total s | reaches 3DGS final curve PSNR at |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, old, new, gs in args.scene:
        runs = {"EDGS, old init": Path(old), "EDGS, new init": Path(new), "3DGS": Path(gs)}
        s = {k: summary(v) for k, v in runs.items()}
        target = s["3DGS"]["rows"][-1]["psnr"]
        for label, r in s.items():
            m, q = r["matching"], r["step0_train"]
            cov = f"{100 * m['coverage']:.1f} %" if m else "-"
            epi = f"{m['epipolar_median_px']:.2f} / {m['epipolar_p90_px']:.2f}" if m else "-"
            train0 = f"{q['psnr']:.2f} / {q['mean_alpha']:.3f}" if q else "-"
            reach = "-"
            if label != "3DGS":
                t = time_to(r["rows"], target)
                reach = (f"{t:.0f} s = {100 * t / s['3DGS']['total']:.0f} % of the 3DGS time" if t is not None
                         else f"not reached (curve {r['rows'][-1]['psnr']:.2f} vs {target:.2f})")
            print(f"| {name} | {label} | {r['gaussians']} | {cov} | {epi} | {r['rows'][0]['psnr']:.2f} | {train0} | "
                  f"{r['test']['psnr']:.2f} | {r['test']['ssim']:.3f} | {r['init']:.1f} | {r['total']:.1f} | {reach} |")
        plot_psnr_over_time({k: v / "convergence.csv" for k, v in runs.items()}, out / f"init_comparison_{name}.png",
                            title=f"{name}: EDGS old vs new init vs 3DGS (2000 steps)")


if __name__ == "__main__":
    main()
