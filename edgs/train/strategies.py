"""Density-control strategies, all with gsplat's interface.

Parameters live in a `torch.nn.ParameterDict` keyed like gsplat's trainer:
means (N,3), quats (N,4) wxyz, scales (N,3) log, opacities (N,) logit, sh0 (N,1,3), shN (N,K-1,3),
with one Adam per key in `optimizers` (a dict with the same keys). Besides gsplat's interface every
strategy carries `TrainerHooks` (its initial opacity, absgrad, position-LR cap and regularisers) and is
built by `from_config`, so the trainer treats all three alike.

* `EdgsStrategy` (--strategy edgs, formerly `none`): no densification; prune low opacity every step
  and decay the opacity logits until step 15k (the EDGS authors' schedule).
* `DefaultStrategy3DGS` (--strategy 3dgs): gsplat's DefaultStrategy, plus the opacity reset that
  gsplat 1.5.3 skips (configurable).
* `MCMCStrategyCPU` (--strategy mcmc): gsplat's MCMCStrategy; on CUDA tensors it runs gsplat's own
  kernels, on the CPU our implementation of the relocation (3DGS-MCMC, Kheradmand et al. 2024,
  Eq. 9) and of the position noise.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import torch
from gsplat.strategy import DefaultStrategy, MCMCStrategy

from edgs.errors import EdgsError
from edgs.rotations import quat_to_rotmat
from edgs.train import inert
from edgs.train.config import TrainConfig

Params = torch.nn.ParameterDict


# -- parameter / optimiser surgery ------------------------------------------------------
@torch.no_grad()
def replace_params(
    params: Params,
    optimizers: dict[str, torch.optim.Optimizer],
    param_fn: Callable[[str, torch.Tensor], torch.Tensor],
    state_fn: Callable[[str, torch.Tensor], torch.Tensor],
    names: list[str] | None = None,
) -> None:
    """Swap each parameter for `param_fn(name, p)` and map its Adam moments with `state_fn(key, v)`."""
    for name in names or list(params.keys()):
        old = params[name]
        new = torch.nn.Parameter(param_fn(name, old.detach()), requires_grad=old.requires_grad)
        params[name] = new
        optimizer = optimizers.get(name)
        if optimizer is None:
            continue
        state = optimizer.state.pop(old, {})
        for key in list(state.keys()):
            if key != "step":
                state[key] = state_fn(key, state[key])
        optimizer.param_groups[0]["params"] = [new]
        if state:
            optimizer.state[new] = state


@torch.no_grad()
def remove_gaussians(params: Params, optimizers: dict, remove: torch.Tensor) -> int:
    """Delete the Gaussians where the bool mask `remove` (N,) is True; returns how many."""
    n_removed = int(remove.sum())
    if n_removed == 0:
        return 0
    keep = torch.nonzero(~remove).squeeze(1)  # once, not per tensor (a bool index runs nonzero each time)
    replace_params(params, optimizers, lambda _n, p: p.index_select(0, keep), lambda _k, v: v.index_select(0, keep))
    return n_removed


# -- 3DGS-MCMC relocation ----------------------------------------------------------------
def binomial_table(n_max: int = 51) -> torch.Tensor:
    """(n_max, n_max) table of C(n, k) (0 above the diagonal), float64."""
    table = torch.zeros(n_max, n_max, dtype=torch.float64)
    for n in range(n_max):
        for k in range(n + 1):
            table[n, k] = math.comb(n, k)
    return table


def relocation_update(
    opacities: torch.Tensor, scales: torch.Tensor, counts: torch.Tensor, n_max: int = 51
) -> tuple[torch.Tensor, torch.Tensor]:
    """Opacity and scale of each of N copies that together replace one Gaussian (MCMC Eq. 9).

    opacities (M,) in (0,1), scales (M,3) linear, counts (M,) int >= 1 (copies incl. the original).
    new_opacity = 1 - (1 - o)^(1/N);
    new_scale = o / (sum_{i=1..N} sum_{k=0..i-1} C(i-1,k) (-1)^k new_opacity^(k+1) / sqrt(k+1)) * scale.
    The double sum is evaluated as sum_k (-1)^k C(N, k+1) new_o^(k+1) / sqrt(k+1) (hockey-stick
    identity sum_{i=k+1..N} C(i-1,k) = C(N,k+1)), in float64. N is clipped to n_max - 1.
    """
    dtype = opacities.dtype
    o = opacities.to(torch.float64)
    n = counts.to(torch.int64).clamp(1, n_max - 1)
    new_o = 1.0 - torch.pow(1.0 - o, 1.0 / n.to(torch.float64))
    table = binomial_table(n_max).to(o.device)
    denom = torch.zeros_like(o)
    power = torch.ones_like(o)
    for k in range(int(n.max()) if n.numel() else 0):
        power = power * new_o
        coeff = table[n, k + 1]  # C(N, k+1), 0 once k+1 > N
        denom = denom + ((-1.0) ** k) * coeff * power / math.sqrt(k + 1)
    factor = o / denom
    new_scales = scales.to(torch.float64) * factor[:, None]
    return new_o.to(dtype), new_scales.to(scales.dtype)


@torch.no_grad()
def _sample_by_opacity(weights: torch.Tensor, n: int) -> torch.Tensor:
    return torch.multinomial(weights, n, replacement=True)


@torch.no_grad()
def mcmc_relocate(params: Params, optimizers: dict, min_opacity: float) -> int:
    """Move dead Gaussians (opacity <= min_opacity) onto live ones sampled by opacity."""
    opacities = torch.sigmoid(params["opacities"].detach())
    dead = opacities <= min_opacity
    dead_ids = dead.nonzero(as_tuple=True)[0]
    alive_ids = (~dead).nonzero(as_tuple=True)[0]
    if len(dead_ids) == 0 or len(alive_ids) == 0:
        return 0
    sampled = alive_ids[_sample_by_opacity(opacities[alive_ids], len(dead_ids))]
    _split_sampled(params, optimizers, sampled, opacities, min_opacity, dead_ids)
    return len(dead_ids)


@torch.no_grad()
def mcmc_add(params: Params, optimizers: dict, n_new: int, min_opacity: float) -> int:
    """Append n_new copies of Gaussians sampled by opacity (their opacity/scale shared out)."""
    if n_new <= 0:
        return 0
    opacities = torch.sigmoid(params["opacities"].detach())
    sampled = _sample_by_opacity(opacities, n_new)
    _split_sampled(params, optimizers, sampled, opacities, min_opacity, None)
    return n_new


def _split_sampled(params, optimizers, sampled, opacities, min_opacity, targets) -> None:
    """Give every sampled source its share (relocation_update) and copy it onto `targets`
    (existing dead slots) or onto new slots appended at the end (targets None)."""
    counts = torch.bincount(sampled, minlength=len(opacities))[sampled] + 1
    new_o, new_s = relocation_update(opacities[sampled], torch.exp(params["scales"].detach()[sampled]), counts)
    eps = torch.finfo(torch.float32).eps
    new_o = new_o.clamp(min_opacity, 1.0 - eps)

    def param_fn(name: str, p: torch.Tensor) -> torch.Tensor:
        p = p.clone()
        if name == "opacities":
            p[sampled] = torch.logit(new_o).to(p.dtype)
        elif name == "scales":
            p[sampled] = torch.log(new_s).to(p.dtype)
        if targets is None:
            return torch.cat([p, p[sampled]])
        p[targets] = p[sampled]
        return p

    def state_fn(_key: str, v: torch.Tensor) -> torch.Tensor:
        v = v.clone()
        v[sampled] = 0
        if targets is None:
            return torch.cat([v, torch.zeros_like(v[sampled])])
        v[targets] = 0
        return v

    replace_params(params, optimizers, param_fn, state_fn)


@torch.no_grad()
def mcmc_inject_noise(params: Params, scale: float) -> None:
    """means += Sigma @ (eps * sigmoid(100 (1 - o - 0.995)) * scale), eps ~ N(0, I), Sigma = R S^2 R^T."""
    opacities = torch.sigmoid(params["opacities"].detach())
    scales = torch.exp(params["scales"].detach())
    R = quat_to_rotmat(params["quats"].detach())
    covariance = R @ torch.diag_embed(scales * scales) @ R.transpose(1, 2)
    gate = torch.sigmoid(100.0 * ((1.0 - opacities) - 0.995))
    noise = torch.randn_like(params["means"]) * gate[:, None] * scale
    params["means"].add_(torch.einsum("nij,nj->ni", covariance, noise))


# -- what the trainer asks every strategy ------------------------------------------------
INITIAL_OPACITY = 0.1  # 3DGS and EDGS start every Gaussian at opacity 0.1 (MCMC: strategy.mcmc.init_opacity)


class TrainerHooks:
    """What a strategy tells the trainer besides gsplat's interface; the trainer never tests a strategy's name.

    initial_opacity: opacity in (0, 1) of every initial Gaussian built from points (sfm / random init).
    absgrad: the render fills info["means2d"].absgrad (gsplat's absgrad densification).
    means_lr_cap_until: the position LR is held at its value at this (scaled) step before it; 0: no cap.
    opacity_reg, scale_reg: weights of mean(opacity) and mean(scale) added to the loss; 0: off.
    share_statistics: under torchrun, fn(sums, maxima) that all-reduces this step's per-Gaussian statistics
    in place across the ranks (edgs.train.distributed.DataParallel.share_statistics); None in one process.
    """

    initial_opacity: float = INITIAL_OPACITY
    absgrad: bool = False
    means_lr_cap_until: int = 0
    opacity_reg: float = 0.0
    scale_reg: float = 0.0
    share_statistics: Callable | None = None

    def set_regularisers(self, config: TrainConfig, opacity_default: float = 0.0, scale_default: float = 0.0):
        """Weights from config.loss; None there means this strategy's default. Returns self."""
        loss = config.loss
        self.opacity_reg = opacity_default if loss.opacity_reg is None else loss.opacity_reg
        self.scale_reg = scale_default if loss.scale_reg is None else loss.scale_reg
        return self

    def compact(self, params: Params, optimizers: dict, state: dict) -> None:
        """Bring the parameters to the form the trainer reads (evaluation, checkpoints, export); only
        EdgsStrategy's lazy pruning leaves anything to do."""

    def regularisation(self, params: Params) -> torch.Tensor | float:
        """opacity_reg * mean(sigmoid(opacity logits)) + scale_reg * mean(exp(log scales)); 0.0 when both are off."""
        total = 0.0
        if self.opacity_reg > 0:
            total = total + self.opacity_reg * torch.sigmoid(params["opacities"]).mean()
        if self.scale_reg > 0:
            total = total + self.scale_reg * torch.exp(params["scales"]).mean()
        return total


class EdgsStrategy(TrainerHooks):
    """EDGS without densification: prune opacity < threshold, decay the opacity logits.

    Gaussian count only ever shrinks. Step thresholds come from the (possibly scaled) config.
    Pruning is lazy (edgs.train.inert): a pruned Gaussian is made inert at once and the arrays are compacted
    every `compact_every` steps, at the end of the pruning window and whenever the trainer reads the
    Gaussians (`compact`), with the results of eager pruning bit for bit; compact_every 1 prunes eagerly.
    """

    def __init__(self, prune_opacity, prune_every, prune_until, decay, decay_every, decay_until, compact_every=1):
        self.prune_opacity = prune_opacity
        self.prune_every = prune_every
        self.prune_until = prune_until
        self.decay = decay
        self.decay_every = decay_every
        self.decay_until = decay_until
        self.compact_every = compact_every
        self.max_inert_fraction = 0.05  # compact sooner once this share of the rows is inert (fast pruning)

    @classmethod
    def from_config(cls, config: TrainConfig) -> "EdgsStrategy":
        e, s = config.strategy.edgs, config.scaled_step
        strategy = cls(e.prune_opacity, e.prune_every, s(e.prune_until), e.opacity_decay,
                       e.opacity_decay_every, s(e.opacity_decay_until), e.compact_every)
        strategy.means_lr_cap_until = s(e.means_lr_cap_until)
        return strategy.set_regularisers(config)

    def lazy(self, params) -> bool:
        """Prune lazily? Not with a regulariser (its mean over all rows would count the inert ones), under
        torchrun (its gradient exchange was not checked for this) or on CUDA (gsplat's kernels)."""
        return (self.compact_every > 1 and self.opacity_reg == 0 and self.scale_reg == 0
                and self.share_statistics is None and not params["means"].is_cuda)

    def initialize_state(self, scene_scale: float = 1.0) -> dict[str, Any]:
        return {"pruned": 0}

    def check_sanity(self, params, optimizers) -> None:
        assert set(optimizers) == {k for k, p in params.items() if p.requires_grad}

    def step_pre_backward(self, params, optimizers, state, step, info) -> None:
        pass

    @torch.no_grad()
    def step_post_backward(self, params, optimizers, state, step, info, live=inert.FIND, **_ignored) -> None:
        """Prune, decay, compact when due; live: edgs.train.inert.live_rows(params), or FIND."""
        crowded = False
        if self.prune_every > 0 and step < self.prune_until and step % self.prune_every == 0:
            live = inert.live_rows(params) if live is inert.FIND else live
            pruned = self._prune(params, optimizers, live)
            state["pruned"] += pruned
            n_rows = len(params["opacities"])
            crowded = (0 if live is None else n_rows - len(live)) + pruned > self.max_inert_fraction * n_rows
        if self.decay_every > 0 and step < self.decay_until and step % self.decay_every == 0 and step > 0:
            params["opacities"].sub_(self.decay)  # an inert logit stays INERT_LOGIT (far below its spacing)
        if crowded or (step + 1) % max(1, self.compact_every) == 0 or step + 1 == self.prune_until:
            self.compact(params, optimizers, state)

    def _prune(self, params, optimizers, live) -> int:
        """Prune the live Gaussians (`live`: edgs.train.inert.live_rows) under the opacity threshold (lazily:
        made inert); returns how many."""
        if live is not None and not self.lazy(params):  # inert rows left by a lazy strategy: eager from here
            self.compact(params, optimizers, {})
            live = None
        logits = params["opacities"] if live is None else params["opacities"].index_select(0, live)
        low = torch.sigmoid(logits) < self.prune_opacity  # on the live rows: eager pruning's array
        if bool(low.all()):  # never delete the whole model
            low[torch.argmax(logits)] = False
        if not self.lazy(params):
            return remove_gaussians(params, optimizers, low)
        rows = torch.nonzero(low).squeeze(1)
        inert.make_inert(params, rows if live is None else live.index_select(0, rows))
        return int(rows.numel())

    @torch.no_grad()
    def compact(self, params, optimizers, state) -> None:
        """Remove the inert Gaussians' rows from the parameters and Adam moments (see the class docstring)."""
        if not params["opacities"].is_cuda:
            remove_gaussians(params, optimizers, params["opacities"].detach() == inert.INERT_LOGIT)


class DefaultStrategy3DGS(DefaultStrategy, TrainerHooks):
    """gsplat's DefaultStrategy; `fix_opacity_reset` performs the 3DGS opacity reset
    (to 2 x prune_opa every reset_every steps before refine_stop_iter) that gsplat 1.5.3 skips."""

    fix_opacity_reset: bool = True

    @classmethod
    def from_config(cls, config: TrainConfig) -> "DefaultStrategy3DGS":
        d, s = config.strategy.default, config.scaled_step
        strategy = cls(
            prune_opa=d.prune_opa, grow_grad2d=d.grow_grad2d, grow_scale3d=d.grow_scale3d,
            grow_scale2d=d.grow_scale2d, prune_scale3d=d.prune_scale3d, prune_scale2d=d.prune_scale2d,
            refine_start_iter=s(d.refine_start_iter), refine_stop_iter=s(d.refine_stop_iter),
            reset_every=s(d.reset_every), refine_every=d.refine_every, absgrad=d.absgrad,
        )
        strategy.fix_opacity_reset = d.fix_opacity_reset
        return strategy.set_regularisers(config)

    def step_post_backward(self, params, optimizers, state, step, info, packed=False, **_ignored):
        super().step_post_backward(params, optimizers, state, step, info, packed=packed)
        if self.fix_opacity_reset and 0 < step < self.refine_stop_iter and step % self.reset_every == 0:
            reset_opacities(params, optimizers, 2.0 * self.prune_opa)

    def step_pre_backward(self, params, optimizers, state, step, info):
        """Keep the screen-space gradients of every render of the step (`info`: one render's or a list)."""
        for one in info if isinstance(info, list) else [info]:
            super().step_pre_backward(params, optimizers, state, step, one)

    def _update_state(self, params, state, info, packed=False):
        """gsplat's accumulation of the screen-space gradient norms (grad2d), visibility counts (count) and,
        when tracked, max radii; `info` is one render's or a batch's list. The renders of a batch (and, under
        torchrun, the ranks' shares) are accumulated apart, summed over the ranks (max for radii), then added:
        every rank holds the statistics of the whole batch and takes the same densification decisions."""
        renders = info if isinstance(info, list) else [info]
        if len(renders) == 1 and self.share_statistics is None:
            return super()._update_state(params, state, renders[0], packed=packed)  # one view, one process
        step = {"grad2d": None, "count": None, "radii": None}
        for one in renders:
            super()._update_state(params, step, one, packed=packed)
        if self.share_statistics is not None:
            self.share_statistics([step["grad2d"], step["count"]], [] if step["radii"] is None else [step["radii"]])
        for key in ("grad2d", "count"):
            state[key] = step[key] if state[key] is None else state[key] + step[key]
        if step["radii"] is not None:
            state["radii"] = step["radii"] if state["radii"] is None else torch.maximum(state["radii"], step["radii"])


@torch.no_grad()
def reset_opacities(params: Params, optimizers: dict, value: float) -> None:
    """Clamp opacities to at most `value` and zero their Adam moments."""
    cap = math.log(value / (1.0 - value))
    replace_params(params, optimizers, lambda _n, p: p.clamp(max=cap), lambda _k, v: torch.zeros_like(v),
                   names=["opacities"])


class MCMCStrategyCPU(MCMCStrategy, TrainerHooks):
    """gsplat's MCMCStrategy; on CPU tensors the relocation, growth and noise are ours."""

    @classmethod
    def from_config(cls, config: TrainConfig) -> "MCMCStrategyCPU":
        m, s = config.strategy.mcmc, config.scaled_step
        strategy = cls(cap_max=m.cap_max, noise_lr=m.noise_lr, refine_start_iter=s(m.refine_start_iter),
                       refine_stop_iter=s(m.refine_stop_iter), refine_every=m.refine_every,
                       min_opacity=m.min_opacity)
        strategy.initial_opacity = m.init_opacity
        return strategy.set_regularisers(config, m.opacity_reg, m.scale_reg)

    def initialize_state(self, scene_scale: float = 1.0) -> dict[str, Any]:
        """gsplat's MCMC state (the scene scale does not enter it)."""
        return super().initialize_state()

    def step_post_backward(self, params, optimizers, state, step, info, lr, **_ignored):
        if params["means"].is_cuda:
            return super().step_post_backward(params, optimizers, state, step, info, lr)
        if self.refine_start_iter < step < self.refine_stop_iter and step % self.refine_every == 0:
            mcmc_relocate(params, optimizers, self.min_opacity)
            n = len(params["means"])
            mcmc_add(params, optimizers, max(0, min(self.cap_max, int(1.05 * n)) - n), self.min_opacity)
        mcmc_inject_noise(params, lr * self.noise_lr)


# --strategy name (config.strategy.name) -> strategy class
STRATEGIES = {"edgs": EdgsStrategy, "3dgs": DefaultStrategy3DGS, "mcmc": MCMCStrategyCPU}


def build_strategy(config: TrainConfig):
    """The strategy object for config.strategy.name with config's (possibly scaled) thresholds."""
    name = config.strategy.name
    if name not in STRATEGIES:
        raise EdgsError(f"unknown strategy '{name}' (choose {', '.join(STRATEGIES)})")
    return STRATEGIES[name].from_config(config)
