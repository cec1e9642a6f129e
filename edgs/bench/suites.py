"""What the benchmark runs: configurations, suites of them, and budgets.

A `BenchConfig` is one training recipe (init + density control + init post-processing); a
`Suite` is a list of them tied to a table or figure of the paper; a `Budget` fixes how much
compute every configuration of a run gets (the same step budget for all of them, as in the
paper). Budgets scale the paper's init sizes (180 reference views, 20k matches per reference,
100k random points) down to what a CPU can train in minutes.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field

from edgs.errors import EdgsError

# Paper values (Sec. 4 / supplement A) that the budgets scale.
PAPER_NUM_REFS = 180
PAPER_MATCHES_PER_REF = 20_000
PAPER_ADC_NUM_REFS = 140  # Table ours_plus_adc: EDGS as the init of ADC methods
PAPER_ADC_MATCHES_PER_REF = 8_500
PAPER_RANDOM_POINTS = 100_000


@dataclass(frozen=True)
class BenchConfig:
    """One training recipe.

    Attributes:
        name: file-safe id, unique within a suite.
        label: what tables and legends show.
        init: "edgs" | "sfm" | "random" | "baseline" (the scene's 3DGS init: sfm, or random
            for NeRF-synthetic and scenes without points).
        strategy: "none" (EDGS schedule) | "3dgs" (adaptive density control) | "mcmc".
        refs_scale, matches_scale: multiply the budget's reference views / matches per reference.
        init_options: harness-level EDGS init switches (see runner.INIT_OPTION_NAMES):
            neighbours, matcher, confidence_filter, reprojection_filter, sh_init, sampling,
            num_refs, matches_per_ref (absolute values override the scaled budget ones).
        noise_means: std of Gaussian noise added to init positions, in normalised scene units
            (camera centres within radius 1).
        noise_colors: std of Gaussian noise added to init RGB colours (values in [0, 1]).
        duplicate: repeat every init Gaussian this many times (SfM x10 baseline), with
            `duplicate_sigma` (normalised units) position noise on the copies.
        train_views: train on this many uniformly spaced training views (0: all).
        track_motion: record positions/colours of a fixed subset of Gaussians over training.
        requires: a capability the runner must have ("roma"), else the config is skipped.
        x: the value on the x-axis of a sweep plot; group: which sweep it belongs to;
            x_from: take x from the resolved recipe instead ("edgs.num_refs": the actual count);
            panel: the x-axis label of the plot panel the group is drawn in (default: the group
            itself); groups with the same panel share its axes, one line each.
    """

    name: str
    label: str
    init: str = "edgs"
    strategy: str = "none"
    refs_scale: float = 1.0
    matches_scale: float = 1.0
    init_options: dict = field(default_factory=dict)
    noise_means: float = 0.0
    noise_colors: float = 0.0
    duplicate: int = 1
    duplicate_sigma: float = 0.0
    train_views: int = 0
    track_motion: bool = False
    requires: str = ""
    x: float | None = None
    group: str = ""
    x_from: str = ""
    panel: str = ""

    @property
    def needs_init_postprocess(self) -> bool:
        return self.noise_means > 0 or self.noise_colors > 0 or self.duplicate > 1


@dataclass(frozen=True)
class Budget:
    """Compute given to every configuration of a run (all budgets are configurable).

    Attributes:
        steps: optimisation steps for every configuration.
        num_refs, matches_per_ref, neighbours: the EDGS init at this budget.
        random_points: size of the random init (the paper's 100k for NeRF-synthetic).
        eval_every: evaluate test PSNR/SSIM for convergence.csv every this many steps.
        convergence_views: test views used for those curve points.
        motion_subset: Gaussians tracked for the motion analysis; motion_every: snapshot period.
        seed: the seed of every run.
    """

    name: str = "custom"
    steps: int = 1000
    num_refs: int = 24
    matches_per_ref: int = 2000
    neighbours: int = 2
    random_points: int = 20_000
    eval_every: int = 100
    convergence_views: int = 4
    motion_subset: int = 2000
    motion_every: int = 1
    seed: int = 0

    def with_steps(self, steps: int | None) -> "Budget":
        """This budget at another step count (curve resolution and motion period follow)."""
        if not steps or steps == self.steps:
            return self
        ratio = steps / self.steps
        return dataclasses.replace(
            self,
            steps=int(steps),
            eval_every=max(1, int(round(self.eval_every * ratio))),
            motion_every=max(1, int(round(self.motion_every * ratio))),
        )


# One budget for the quick and the full preset (the quick preset's runs are reused by the full
# one): 2000 steps with the authors' schedule scaled to them, EDGS init 8 references x 8000
# samples (lego ~48k Gaussians after the alpha-mask carving, fern ~74k, dtu_scan24 ~79k; against
# 16 x 4000 the matching takes half as long and the runs reach the 3DGS final sooner on all three,
# docs/results.md "Fewer references, more samples each"), random init 20k points (lego's 3DGS
# baseline: the paper's 100k). 1.5-4.5 min per run on 2 CPU cores (docs/bench_init6.md). Curve points score up to 8 test views
# (all of dtu_scan24's 7 and fern's 3), so that a curve ends at the final test PSNR.
_CPU_BUDGET = dict(steps=2000, num_refs=8, matches_per_ref=8000, neighbours=2, random_points=20_000,
                   eval_every=100, convergence_views=8, motion_subset=2000, motion_every=10)
BUDGETS: dict[str, Budget] = {
    "quick": Budget(name="quick", **_CPU_BUDGET),
    "full": Budget(name="full", **_CPU_BUDGET),
    # the tests: a tiny generated scene, tens of steps.
    "tiny": Budget(name="tiny", steps=40, num_refs=4, matches_per_ref=300, neighbours=2,
                   random_points=1000, eval_every=10, convergence_views=2, motion_subset=200,
                   motion_every=1),
}


@dataclass(frozen=True)
class Suite:
    """Configurations tied to one table or figure of the paper.

    `baseline` names the configuration whose final PSNR/SSIM are the targets of the
    time-to-target table (3DGS in the paper); `kind` picks the report layout:
    "table" (metrics table, curves, time to target), "sweep" (metric vs x per group),
    "motion" (displacement / trajectory histograms).
    """

    name: str
    title: str
    paper_ref: str
    configs: tuple[BenchConfig, ...]
    kind: str = "table"
    baseline: str = "3dgs"
    note: str = ""
    paper_claim: str = ""


# -- the suites -------------------------------------------------------------------
def _main_configs() -> tuple[BenchConfig, ...]:
    adc_refs = PAPER_ADC_NUM_REFS / PAPER_NUM_REFS
    adc_matches = PAPER_ADC_MATCHES_PER_REF / PAPER_MATCHES_PER_REF
    return (
        BenchConfig("edgs", "EDGS (no densification)", init="edgs", strategy="none"),
        BenchConfig("3dgs", "3DGS (ADC)", init="baseline", strategy="3dgs"),
        BenchConfig("mcmc", "3DGS-MCMC", init="baseline", strategy="mcmc"),
        BenchConfig("edgs_adc", "EDGS init + 3DGS ADC", init="edgs", strategy="3dgs",
                    refs_scale=adc_refs, matches_scale=adc_matches),
        BenchConfig("edgs_mcmc", "EDGS init + MCMC", init="edgs", strategy="mcmc",
                    refs_scale=adc_refs, matches_scale=adc_matches),
        BenchConfig("random_none", "random init, no densification", init="random", strategy="none"),
    )


def _components_configs() -> tuple[BenchConfig, ...]:
    opts = lambda corr, proj, sh, sampling="uniform": {  # noqa: E731
        "confidence_filter": corr, "reprojection_filter": proj, "sh_init": sh, "sampling": sampling}
    return (
        BenchConfig("full", "EDGS (full)", init_options=opts(True, True, True)),
        BenchConfig("no_sh", "w/o SH init", init_options=opts(True, True, False)),
        BenchConfig("no_proj", "w/o p_proj", init_options=opts(True, False, False)),
        BenchConfig("no_corr", "w/o p_corr (sample ∝ confidence)",
                    init_options=opts(False, True, False, "confidence")),
        BenchConfig("baseline", "baseline (no filters, no SH)", init_options=opts(False, False, False)),
        BenchConfig("3dgs", "3DGS (ADC)", init="baseline", strategy="3dgs"),
    )


def _sweep_configs() -> tuple[BenchConfig, ...]:
    out = []
    for scale in (0.25, 0.5, 1.0, 2.0):
        out.append(BenchConfig(f"refs_x{scale:g}", f"reference views x{scale:g}", refs_scale=scale,
                               x=scale, group="reference views", x_from="edgs.num_refs"))
    for k in (1, 2, 3, 4):
        out.append(BenchConfig(f"nn_{k}", f"{k} neighbours", init_options={"neighbours": k},
                               x=k, group="nearest neighbours"))
    for scale in (0.25, 0.5, 1.0, 2.0):
        out.append(BenchConfig(f"matches_x{scale:g}", f"matches per ref x{scale:g}", matches_scale=scale,
                               x=scale, group="samples per reference", x_from="edgs.matches_per_ref"))
    out.append(BenchConfig("3dgs", "3DGS (ADC)", init="baseline", strategy="3dgs"))
    return tuple(out)


NOISE_SIGMAS_MEANS = (0.0, 0.01, 0.03, 0.1)
NOISE_SIGMAS_COLORS = (0.0, 0.05, 0.15, 0.4)


def _noise_configs() -> tuple[BenchConfig, ...]:
    out = []
    for s in NOISE_SIGMAS_MEANS:
        out.append(BenchConfig(f"pos_{s:g}", f"position noise σ={s:g}", noise_means=s, x=s,
                               group="position noise σ (normalised units)"))
    for s in NOISE_SIGMAS_COLORS:
        out.append(BenchConfig(f"col_{s:g}", f"colour noise σ={s:g}", noise_colors=s, x=s,
                               group="colour noise σ (RGB in [0,1])"))
    out.append(BenchConfig("3dgs", "3DGS (ADC)", init="baseline", strategy="3dgs"))
    return tuple(out)


def _matcher_configs() -> tuple[BenchConfig, ...]:
    return (
        BenchConfig("default", "EDGS, offline default matcher"),
        BenchConfig("dis", "EDGS, DIS optical flow only", init_options={"matcher": "dis"}),
        BenchConfig("roma", "EDGS, RoMa", init_options={"matcher": "roma"}, requires="roma"),
        BenchConfig("3dgs", "3DGS (ADC)", init="baseline", strategy="3dgs"),
    )


def _init_configs() -> tuple[BenchConfig, ...]:
    return (
        BenchConfig("random_3dgs", "3DGS, random init", init="random", strategy="3dgs"),
        BenchConfig("3dgs", "3DGS, SfM init", init="sfm", strategy="3dgs"),
        BenchConfig("sfm_none", "SfM init, no densification", init="sfm", strategy="none"),
        BenchConfig("sfm_x10_s0.001", "3DGS, SfM x10, σ=1e-3", init="sfm", strategy="3dgs",
                    duplicate=10, duplicate_sigma=1e-3),
        BenchConfig("sfm_x10_s0.1", "3DGS, SfM x10, σ=1e-1", init="sfm", strategy="3dgs",
                    duplicate=10, duplicate_sigma=1e-1),
        BenchConfig("edgs", "EDGS (no densification)", init="edgs", strategy="none"),
        BenchConfig("edgs_3dgs", "EDGS + densification", init="edgs", strategy="3dgs"),
    )


def _sparse_configs() -> tuple[BenchConfig, ...]:
    out = []
    for views in (12, 24):
        # supplement B: every training view is a reference, 2 NN, 50k matches (2.5x the default)
        out.append(BenchConfig(f"edgs_{views}v", f"EDGS, {views} views", train_views=views,
                               matches_scale=2.5, init_options={"num_refs": views}, x=views, group="EDGS",
                               panel="training views"))
        out.append(BenchConfig(f"3dgs_{views}v", f"3DGS, {views} views", init="baseline", strategy="3dgs",
                               train_views=views, x=views, group="3DGS", panel="training views"))
    return tuple(out)


def _motion_configs() -> tuple[BenchConfig, ...]:
    return (
        BenchConfig("edgs", "EDGS", track_motion=True),
        BenchConfig("3dgs", "3DGS (ADC)", init="baseline", strategy="3dgs", track_motion=True),
    )


SUITES: dict[str, Suite] = {
    s.name: s
    for s in (
        Suite("main", "Main comparison", "Table merged_comparison, Table ours_plus_adc, Fig. teaser",
              _main_configs(),
              paper_claim="Mip-NeRF360, A100, 30k steps: EDGS 28.02 PSNR / 0.839 SSIM / 0.141 LPIPS with 1.9M "
                          "Gaussians vs 3DGS* 27.49 / 0.816 / 0.215 with 2.8M; EDGS reaches 3DGS quality in ~15% "
                          "of its training time (init included); EDGS init + MCMC 28.29 / 0.847 / 0.159 vs MCMC "
                          "28.15 / 0.842 / 0.176."),
        Suite("components", "Init components", "Table hyperparam_abl", _components_configs(),
              paper_claim="full 28.02 / 0.839 / 0.141; w/o SH init 27.80 / 0.840 / 0.175; w/o p_proj 27.72 / "
                          "0.830 / 0.179; w/o p_corr 27.55 / 0.829 / 0.197; baseline 27.43 / 0.822 / 0.202 "
                          "(PSNR / SSIM / LPIPS, Mip-NeRF360)."),
        Suite("sweeps", "Reference views, neighbours, samples per reference",
              "Fig. ablation_num_reference_num_matches", _sweep_configs(), kind="sweep",
              paper_claim="quality improves with each of the three and saturates; defaults 180 references, "
                          "2 neighbours, 20k samples per reference."),
        Suite("noise", "Robustness to init noise", "Fig. ablation_noise", _noise_configs(), kind="sweep",
              note="Noise is added by the harness to the EDGS init (positions in normalised scene units, "
                   "colours as RGB) before training.",
              paper_claim="gradual degradation; colour noise hurts less than position noise; only sigma > 0.15 "
                          "degrades significantly (Mip-NeRF360 units)."),
        Suite("matchers", "Dense matchers", "Table matching_algorithms", _matcher_configs(),
              paper_claim="RoMa 28.02 / 0.839 / 0.141, DKM 27.81, LoFTR 27.79, RAFT 26.90 PSNR; 3DGS 27.49."),
        Suite("inits", "Initialisations", "Table init, Table densification, Table rebuttal", _init_configs(),
              paper_claim="3DGS random 22.19 PSNR, SfM 27.49, SfM without densification 25.60, SfM x10 27.22-27.25 "
                          "(more Gaussians alone do not help), EDGS 28.02, EDGS + densification 28.08."),
        Suite("sparse", "Sparse views", "Table few_view (supplement B)", _sparse_configs(), kind="sweep",
              baseline="", note="Training views are uniformly spaced among the training split; "
                                "the test split is unchanged. Same step budget for 12 and 24 views.",
              paper_claim="Mip-NeRF360 12 views: EDGS 0.594 / 18.96 / 0.388 vs 3DGS 0.499 / 17.49 / 0.431; "
                          "24 views: 0.699 / 22.25 / 0.289 vs 0.588 / 19.93 / 0.401 (SSIM / PSNR / LPIPS)."),
        Suite("motion", "Gaussian motion", "Sec. 4.5, Fig. colorcoor_adjustment", _motion_configs(),
              kind="motion", baseline="",
              paper_claim="EDGS reduces coordinate displacement ~50x and coordinate trajectory length ~30x "
                          "relative to 3DGS; colour trajectory length ~2x."),
    )
}

# Meta-suites: which suites, on which scenes, at which budget. The quick preset (~15 min on 2 CPU
# cores) is the main comparison on lego and fern plus the motion analysis on lego; the full preset
# (~3 h) runs every suite, the ablations on one or two scenes each to fit the 3 h (lego has no SfM
# points, so the SfM-based inits run on fern; fern has only 17 training views, so the sparse-view
# suite runs on lego); `--scenes` runs any suite on other scenes.
PRESETS: dict[str, dict] = {
    "quick": {"suites": ("main", "motion"), "scenes": ("lego", "fern"), "budget": "quick",
              "configs": {"main": ("edgs", "3dgs")},
              "suite_scenes": {"motion": ("lego",)}},
    "full": {"suites": tuple(SUITES), "scenes": ("lego", "fern", "dtu_scan24"), "budget": "full",
             "configs": {},
             "suite_scenes": {"motion": ("lego", "fern"), "components": ("lego", "fern"), "sweeps": ("lego",),
                              "noise": ("lego",), "matchers": ("lego", "fern"), "inits": ("fern",),
                              "sparse": ("lego",)}},
}


def get_suite(name: str) -> Suite:
    if name not in SUITES:
        raise EdgsError(f"unknown suite '{name}' (known: {', '.join(list(SUITES) + list(PRESETS))})")
    return SUITES[name]


def select_configs(suite: Suite, names: list[str] | tuple[str, ...] | None) -> Suite:
    """The suite restricted to `names` (in the suite's order); unknown names raise."""
    if not names:
        return suite
    known = {c.name for c in suite.configs}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise EdgsError(f"suite '{suite.name}' has no configuration {', '.join(unknown)} "
                        f"(has: {', '.join(c.name for c in suite.configs)})")
    return dataclasses.replace(suite, configs=tuple(c for c in suite.configs if c.name in names))


def fingerprint(data: dict) -> str:
    """A short stable hash of a JSON-serialisable dict (what makes a result reusable)."""
    text = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
