"""What an initialisation is worth before any optimisation: matching coverage and epipolar
error over the references, and the rendered quality of the initial Gaussians."""
from __future__ import annotations

import numpy as np


def matching_summary(per_reference: dict) -> dict:
    """Totals of the per-reference stats (reference.match_stats): mean coverage, median over
    references of their median and 90th-percentile epipolar distances (px), the matched pixels
    the consistency test rejected, the matched points the free-space test dropped, the filled (on flat
    colour among them) and rejected hole samples, and the hole samples of other training views
    (coverage.py) with how many views got them."""
    stats = [s for s in per_reference.values() if "coverage" in s]
    if not stats:
        return {}
    med = [s["epipolar_median_px"] for s in stats if np.isfinite(s["epipolar_median_px"])]
    p90 = [s["epipolar_p90_px"] for s in stats if np.isfinite(s["epipolar_p90_px"])]
    return {
        "coverage": float(np.mean([s["coverage"] for s in stats])),
        "epipolar_median_px": float(np.median(med)) if med else None,
        "epipolar_p90_px": float(np.median(p90)) if p90 else None,
        "inconsistent": int(sum(s.get("inconsistent", 0) for s in stats)),
        "filled": int(sum(s.get("filled", 0) for s in stats)),
        "fill_rejected": int(sum(s.get("fill_rejected", 0) for s in stats)),
        "filled_flat": int(sum(s.get("filled_flat", 0) for s in stats)),
        "floaters": int(sum(s.get("floaters", 0) for s in stats)),
        "view_filled": int(sum(s.get("view_filled", 0) for s in per_reference.values())),
        "views_filled": int(sum("view_filled" in s for s in per_reference.values())),
    }


def evenly_spaced(ids, count: int) -> list[int]:
    """At most `count` of `ids`, evenly spaced, first included."""
    ids = list(ids)
    if len(ids) <= count:
        return ids
    return [ids[int(i)] for i in np.linspace(0, len(ids) - 1, count).round()]


def render_quality(params, scene, views: list[int], background, sh_degree: int = 0) -> dict:
    """PSNR (dB, of the [0, 1]-clamped render) and mean alpha of `params` (trainer
    ParameterDict, the scene's frame) on `views`, at `sh_degree` (0: what step 0 of the
    training renders with the SH ramp). Returns {"views", "psnr", "mean_alpha", "psnr_per_view", "alpha_per_view"}."""
    import torch

    from edgs.train.rendering import render

    bg = torch.as_tensor(np.asarray(background, np.float32))
    psnrs, alphas = [], []
    for i in views:
        with torch.no_grad():
            rgb, alpha, _ = render(params, scene.cameras[i], sh_degree, bg)
        mse = float(np.mean((rgb.clamp(0, 1).cpu().numpy() - scene.image(i)) ** 2))
        psnrs.append(-10.0 * np.log10(max(mse, 1e-12)))
        alphas.append(float(alpha.mean()))
    return {"views": [int(v) for v in views], "psnr": float(np.mean(psnrs)), "mean_alpha": float(np.mean(alphas)),
            "psnr_per_view": [round(float(p), 3) for p in psnrs], "alpha_per_view": [round(float(a), 4) for a in alphas]}
