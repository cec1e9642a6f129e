"""Typed training configs (nerfstudio style): one dataclass per concern, defaults = the paper.

Every value is saved with a run (`RUN_DIR/config.yaml`) and can be loaded back with
`load_config` (YAML or JSON, nested dicts with the field names below; unknown keys are
an error so that a typo never silently falls back to a default).
"""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edgs.errors import EdgsError

# The authors' absolute step thresholds refer to their 30k-step schedule.
REFERENCE_STEPS = 30_000


@dataclass
class OptimConfig:
    """Adam, one optimiser per parameter group, standard 3DGS learning rates.

    The position learning rate is multiplied by the scene extent (normalised frame) and
    decays exponentially from `means_lr` to `means_lr_final` over `means_lr_decay_steps`
    (the Inria/EDGS code uses 30k whatever the run length; 0 means: over this run).
    """

    means_lr: float = 1.6e-4
    means_lr_final: float = 1.6e-6
    means_lr_decay_steps: int = REFERENCE_STEPS
    sh0_lr: float = 2.5e-3
    shN_lr: float = 2.5e-3 / 20.0
    opacities_lr: float = 2.5e-2  # EDGS / Inria; gsplat's simple_trainer uses 5e-2
    scales_lr: float = 5e-3
    quats_lr: float = 1e-3
    eps: float = 1e-15
    fused_adam: bool = True  # torch's fused Adam kernel (same update rule; ~3x faster on CPU here)


@dataclass
class LossConfig:
    """loss = (1 - ssim_lambda) L1 + ssim_lambda (1 - SSIM), SSIM with an 11x11 Gaussian window, sigma 1.5.

    Regularisers opacity_reg * mean(opacity) + scale_reg * mean(scale) are added when their weight is > 0;
    None means the strategy's default: strategy.mcmc.opacity_reg / scale_reg (0.01, as gsplat's MCMC setup)
    under --strategy mcmc, 0 (off) under edgs and 3dgs. An explicit 0 switches a regulariser off everywhere.
    """

    ssim_lambda: float = 0.2
    fused_ssim: bool = True  # edgs.render.ssim.fused_ssim when present (same values, much faster on CPU)
    opacity_reg: float | None = None
    scale_reg: float | None = None


@dataclass
class EdgsScheduleConfig:
    """What EDGS does instead of densification (--strategy edgs), as in the authors' code.

    Every `prune_every` steps until `prune_until` remove Gaussians with opacity below
    `prune_opacity`; every `opacity_decay_every` steps until `opacity_decay_until` subtract
    `opacity_decay` from every opacity logit; for the first `means_lr_cap_until` steps the
    position LR is capped at its value at that step. Set a step value to 0 to switch a rule off.
    `sh_lr_scale` multiplies the colour learning rates (optim.sh0_lr, optim.shN_lr) of EDGS runs: without
    densification the initial colours and fitted SH bands are corrected by the optimiser alone (not in
    the paper, which keeps the 3DGS rates: 1.0; 4.0 measured +0.10 to +0.65 dB at 2000 steps on fern,
    dtu_scan24 and lego, docs/results.md). `scales_lr_scale` does the same for the (log) scales: the
    init's sizes are estimates from the sample density that the run corrects (1.0 = the paper; 8.0 measured
    +1.1 dB on dtu_scan24 at 2000 steps and the 3DGS final at step 460 instead of 1400, docs/results.md).
    `means_lr_scale` multiplies the position rates (optim.means_lr and means_lr_final; the cap above applies
    to the multiplied schedule) of EDGS runs (1.0 = the paper; 1.5 measured +0.08 / +0.11 / -0.15 dB on
    fern / lego / dtu_scan24 at 2000 steps, and fern at the same PSNR ~200 steps earlier, docs/results.md).
    `compact_every` > 1 prunes lazily (edgs.train.inert): the same run bit for bit, without copying every
    parameter and Adam moment at each prune; 1 copies them at once (eager).
    `sh_degree_interval` replaces the trainer's SH ramp (`sh_degree_interval`, steps of the 30k schedule
    between degree increases) in EDGS runs: 0 = every band from step 0 (a dense init gives the view-dependent
    bands a surface to fit at once; with init.edgs.fit_sh off, against the paper's SH fit and the ramp,
    measured +0.05 / +0.2 / +0.4-0.6 dB at steps 100-200 on fern / lego / dtu_scan24, docs/results.md);
    None = the trainer's ramp (the paper).
    """

    prune_opacity: float = 0.005
    prune_every: int = 1
    prune_until: int = 15_000
    opacity_decay: float = math.log(1.0 / 0.99)
    opacity_decay_every: int = 10
    opacity_decay_until: int = 15_000
    means_lr_cap_until: int = 8_000
    sh_lr_scale: float = 4.0
    scales_lr_scale: float = 8.0
    means_lr_scale: float = 1.5
    compact_every: int = 50  # lazy pruning: pruned Gaussians stay as inert rows for up to this many steps
    sh_degree_interval: int | None = 0


@dataclass
class DefaultStrategyConfig:
    """gsplat DefaultStrategy (3DGS adaptive density control) with gsplat's defaults.

    `fix_opacity_reset`: gsplat 1.5.3 never performs the opacity reset (an operator-precedence
    slip in its `step % reset_every == 0 & step > 0`); True performs it as 3DGS does.
    """

    prune_opa: float = 0.005
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    grow_scale2d: float = 0.05
    prune_scale3d: float = 0.1
    prune_scale2d: float = 0.15
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    reset_every: int = 3_000
    refine_every: int = 100
    absgrad: bool = False
    fix_opacity_reset: bool = True


@dataclass
class MCMCStrategyConfig:
    """gsplat MCMCStrategy (3DGS-MCMC) with gsplat's defaults; CPU ops are ours."""

    cap_max: int = 1_000_000
    noise_lr: float = 5e5
    refine_start_iter: int = 500
    refine_stop_iter: int = 25_000
    refine_every: int = 100
    min_opacity: float = 0.005
    opacity_reg: float = 0.01
    scale_reg: float = 0.01
    init_opacity: float = 0.5


# old strategy names still accepted on input (CLI, config files, run folders, bench recipes) -> today's name
STRATEGY_ALIASES = {"none": "edgs"}


@dataclass
class StrategyConfig:
    """Which density control: 'edgs' (no densification, the EDGS schedule; 'none' is accepted as its old
    name), '3dgs' (gsplat DefaultStrategy) or 'mcmc'."""

    name: str = "edgs"
    edgs: EdgsScheduleConfig = field(default_factory=EdgsScheduleConfig)
    default: DefaultStrategyConfig = field(default_factory=DefaultStrategyConfig)
    mcmc: MCMCStrategyConfig = field(default_factory=MCMCStrategyConfig)

    def __post_init__(self) -> None:
        self.name = STRATEGY_ALIASES.get(self.name, self.name)


@dataclass
class InitSpec:
    """How the Gaussians start: 'edgs' (dense correspondences), 'sfm' (scene.points),
    'random' (num_random uniform points in the camera/points box) or 'ply' (ply_path).

    `edgs` holds overrides of edgs.init.config.InitConfig fields (a dict, applied by name).
    """

    method: str = "edgs"
    ply_path: str = ""
    num_random: int = 100_000
    random_scale_neighbours: int = 3
    edgs: dict = field(default_factory=dict)


@dataclass
class EvalConfig:
    """3DGS protocol: test renders saved as 8-bit PNG and scored from those files.

    During training a cheap evaluation runs at `steps`, every `every` steps and at the last step on at most
    `convergence_views` test views, rendered in memory (not via PNG), for convergence.csv.
    """

    steps: list[int] = field(default_factory=lambda: [7_000, 30_000])
    every: int = -1  # also every N steps; -1: steps // 20 (a convergence curve of ~20 points), 0: off
    convergence_views: int = 4
    lpips_weights: str = ""
    lpips_input_range: str = "zero_one"  # the 3DGS protocol feeds [0,1] images to LPIPS
    save_renders: bool = True


@dataclass
class TrainConfig:
    """A complete training run."""

    scene: str = ""
    out: str = ""
    scene_format: str = ""
    data_factor: int | None = None  # None: 1, or the largest images_N/ when there is no images/ (scene loader)
    steps: int = REFERENCE_STEPS  # optimiser steps (each on a batch of `batch_size` views)
    # training views per optimiser step (the loss is the batch's mean); under torchrun the global batch,
    # shared out evenly between the processes (edgs.train.step, edgs.train.distributed)
    batch_size: int = 1
    seed: int = 0
    device: str = "auto"
    sh_degree: int = 3
    sh_degree_interval: int = 1_000
    background: str = "auto"  # auto | scene | black | white | "r,g,b"; auto: scene's for blender, else black
    random_background: bool = False
    # scale every step threshold of the authors' 30k schedule (SH interval included) by steps / 30000;
    # False = the authors' exact thresholds whatever `steps` is
    scale_schedule: bool = True
    checkpoint_every: int = 1_000
    keep_checkpoints: int = 1
    log_every: int = 10
    # "10m", "90s", "1h30m" or seconds: init + training + evaluation end within it (the step count is
    # chosen from measured step times, edgs.train.budget); "" = no budget (`steps` as given)
    time_budget: str = ""
    time_budget_renders: int = 0  # renders after the run that the budget must also hold (edgs run's video)
    # coarse-to-fine: the first `coarse_fraction` of the steps render at the reduced `coarse_levels`
    # (downscale factors, coarsest first, ending at 1), split evenly; 0 = off (edgs.train.resolution)
    coarse_fraction: float = 0.0
    coarse_levels: list[int] = field(default_factory=lambda: [4, 2, 1])
    init: InitSpec = field(default_factory=InitSpec)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    strategy: StrategyConfig = field(default_factory=StrategyConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def strategy_optim(self) -> OptimConfig:
        """The learning rates the run trains with: `optim`, with EDGS's colour, scale and position rates
        multiplied by strategy.edgs.sh_lr_scale, scales_lr_scale and means_lr_scale."""
        edgs = self.strategy.edgs
        for name in ("sh_lr_scale", "scales_lr_scale", "means_lr_scale"):
            if not getattr(edgs, name) > 0:
                raise EdgsError(f"config: strategy.edgs.{name} must be > 0, got {getattr(edgs, name)}")
        if self.strategy.name != "edgs":
            return self.optim
        o = self.optim
        return dataclasses.replace(o, sh0_lr=o.sh0_lr * edgs.sh_lr_scale, shN_lr=o.shN_lr * edgs.sh_lr_scale,
                                   scales_lr=o.scales_lr * edgs.scales_lr_scale, means_lr=o.means_lr * edgs.means_lr_scale,
                                   means_lr_final=o.means_lr_final * edgs.means_lr_scale)

    def sh_interval(self) -> int:
        """Steps between SH degree increases in this run (0 = all bands at once): strategy.edgs's
        sh_degree_interval in EDGS runs when set, else sh_degree_interval; scaled like every threshold."""
        interval = self.sh_degree_interval
        if self.strategy.name == "edgs" and self.strategy.edgs.sh_degree_interval is not None:
            interval = self.strategy.edgs.sh_degree_interval
        if interval < 0:
            raise EdgsError(f"config: the SH degree interval must be >= 0, got {interval}")
        return self.scaled_step(interval)

    def scaled_step(self, reference_step: int) -> int:
        """A step threshold from the authors' 30k schedule, scaled when `scale_schedule`."""
        if not self.scale_schedule or reference_step <= 0:
            return int(reference_step)
        return max(1, int(round(reference_step * self.steps / REFERENCE_STEPS)))


# -- (de)serialisation --------------------------------------------------------------
def to_dict(config: Any) -> dict:
    return dataclasses.asdict(config)


def from_dict(cls, data: dict, where: str = "config"):
    """Build dataclass `cls` from a nested dict; unknown keys raise EdgsError."""
    if not isinstance(data, dict):
        raise EdgsError(f"{where}: expected a mapping, got {type(data).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise EdgsError(f"{where}: unknown key(s) {', '.join(unknown)} for {cls.__name__}")
    kwargs = {}
    hints = _resolved_types(cls)
    for name, value in data.items():
        sub = hints.get(name)
        if dataclasses.is_dataclass(sub) and isinstance(value, dict):
            kwargs[name] = from_dict(sub, value, f"{where}.{name}")
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _resolved_types(cls) -> dict:
    import typing

    return typing.get_type_hints(cls)


def merge(config, overrides: dict, where: str = "config"):
    """A copy of dataclass `config` with the nested `overrides` applied (unknown keys raise)."""
    if not isinstance(overrides, dict):
        raise EdgsError(f"{where}: expected a mapping, got {type(overrides).__name__}")
    types = {f.name: f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
             for f in dataclasses.fields(config)}
    known = set(types)
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise EdgsError(f"{where}: unknown key(s) {', '.join(unknown)} for {type(config).__name__}")
    changes = {}
    for name, value in overrides.items():
        current = getattr(config, name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[name] = merge(current, value, f"{where}.{name}")
        elif isinstance(config, InitSpec) and name == "edgs" and isinstance(value, dict):
            changes[name] = {**current, **_init_overrides(value, f"{where}.{name}")}
        else:
            changes[name] = _typed(value, types[name], f"{where}.{name}")
    return dataclasses.replace(config, **changes)


def _init_overrides(overrides: dict, where: str) -> dict:
    """init.edgs overrides checked against edgs.init.config.InitConfig: its keys, typed as its fields."""
    from edgs.init.config import InitConfig

    checked = merge(InitConfig(), overrides, where)
    return {name: getattr(checked, name) for name in overrides}


def _typed(value, annotation: str, where: str):
    """`value` for a field whose annotation reads `annotation` ("float", "int | None"): numbers
    that YAML 1.1 reads as strings ("8e-05") become floats; other strings for a number field raise."""
    if not isinstance(value, str) or annotation.split("|")[0].strip() not in ("float", "int"):
        return value
    try:
        number = float(value)
    except ValueError:
        raise EdgsError(f"{where}: expected a number, got {value!r}") from None
    if annotation.startswith("int"):
        raise EdgsError(f"{where}: expected an integer, got {value!r}")
    return number


def save_config(config: TrainConfig, path: str | Path) -> None:
    """Write YAML (or JSON when the name ends in .json), atomically."""
    from edgs.io.files import write_text

    path = Path(path)
    data = to_dict(config)
    if path.suffix == ".json":
        text = json.dumps(data, indent=2)
    else:
        import yaml

        text = yaml.safe_dump(data, sort_keys=False)
    write_text(path, text)


def load_config_dict(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise EdgsError(f"{path}: config file not found")
    text = path.read_text()
    try:
        if path.suffix == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # yaml/json raise several types
        raise EdgsError(f"{path}: cannot parse config ({exc})") from exc
    return data or {}


def load_config(path: str | Path, base: TrainConfig | None = None) -> TrainConfig:
    """TrainConfig from a YAML/JSON file (partial files override `base` or the defaults)."""
    return merge(base or TrainConfig(), load_config_dict(path), str(path))
