"""The state of a training run in one place: what it holds, how a checkpoint stores it, how it comes back.

A checkpoint payload keeps the keys it has always had (older checkpoints still resume).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from edgs.io.checkpoint import rng_state, set_rng_state
from edgs.train.config import OptimConfig
from edgs.train.rendering import PARAM_NAMES


def build_optimizers(params: torch.nn.ParameterDict, optim: OptimConfig, extent: float) -> dict[str, torch.optim.Adam]:
    """One Adam per parameter (keys of PARAM_NAMES) at the 3DGS learning rates; the position LR is
    multiplied by the scene extent (normalised-frame units). The trainer sets the position LR every step."""
    lrs = {"means": optim.means_lr * extent, "quats": optim.quats_lr, "scales": optim.scales_lr,
           "opacities": optim.opacities_lr, "sh0": optim.sh0_lr, "shN": optim.shN_lr}
    return {name: _adam(params[name], name, lrs[name], optim) for name in PARAM_NAMES}


def _adam(param: torch.nn.Parameter, name: str, lr: float, optim: OptimConfig) -> torch.optim.Adam:
    groups = [{"params": [param], "lr": lr, "name": name}]
    if optim.fused_adam:
        try:
            return torch.optim.Adam(groups, eps=optim.eps, betas=(0.9, 0.999), fused=True)
        except (RuntimeError, TypeError, ValueError):  # no fused kernel for this device/dtype
            pass
    return torch.optim.Adam(groups, eps=optim.eps, betas=(0.9, 0.999))


@dataclass
class TrainState:
    """Everything that changes while a run trains; a checkpoint of it resumes the run bit-identically
    (together with the global RNG states, which `payload` adds).

    params: the live Gaussians (edgs.train.rendering layout: log scales, opacity logits), normalised frame.
    optimizers: one Adam per parameter name; strategy_state: the strategy's own dict.
    order_rng, epoch_order: the training-view order (a fresh permutation per epoch, popped from the end;
    under torchrun every rank holds the same order and trains on its share of each batch).
    step: optimisation steps done. train_seconds / init_seconds: wall time of the steps / of the init.
    initial_count: Gaussians at step 0. history: convergence.csv rows so far.
    loss_sum, loss_count: training losses since the last convergence row. init_info: what the init reported.
    """

    params: torch.nn.ParameterDict
    optimizers: dict[str, torch.optim.Optimizer]
    strategy_state: dict
    order_rng: np.random.Generator
    epoch_order: list[int] = field(default_factory=list)
    step: int = 0
    train_seconds: float = 0.0
    init_seconds: float = 0.0
    initial_count: int = 0
    history: list[dict] = field(default_factory=list)
    loss_sum: float = 0.0
    loss_count: int = 0
    init_info: dict = field(default_factory=dict)

    def next_view(self, num_views: int) -> int:
        """Index (into the training views) of the view to train on next."""
        if not self.epoch_order:
            self.epoch_order = self.order_rng.permutation(num_views).tolist()
        return self.epoch_order.pop()

    def next_views(self, num_views: int, count: int) -> list[int]:
        """The next `count` views of the epoch order (one optimiser step's batch); a batch that runs past
        the end of an epoch continues with the next epoch's permutation. count 1 is `next_view`."""
        return [self.next_view(num_views) for _ in range(count)]

    def payload(self, config_dict: dict) -> dict:
        """The checkpoint content (tensors cloned, RNG states captured now)."""
        return {
            "step": self.step,
            "config": config_dict,
            "params": {k: v.detach().clone() for k, v in self.params.items()},
            "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
            "strategy_state": self.strategy_state,
            "rng": rng_state(),
            "order_rng": self.order_rng.bit_generator.state,
            "epoch_order": list(self.epoch_order),
            "train_seconds": self.train_seconds,
            "init_seconds": self.init_seconds,
            "initial_count": self.initial_count,
            "history": self.history,
            "loss_accumulator": (self.loss_sum, self.loss_count),
            "init_info": self.init_info,
        }

    @classmethod
    def from_payload(cls, data: dict, device, optim: OptimConfig, extent: float) -> "TrainState":
        """The state a checkpoint payload holds, on `device`; restores the global RNG states too."""
        params = torch.nn.ParameterDict({k: torch.nn.Parameter(v.to(device)) for k, v in data["params"].items()})
        optimizers = build_optimizers(params, optim, extent)
        for name, saved in data["optimizers"].items():
            optimizers[name].load_state_dict(saved)
        set_rng_state(data["rng"])
        order_rng = np.random.default_rng()
        order_rng.bit_generator.state = data["order_rng"]
        loss_sum, loss_count = data["loss_accumulator"]
        return cls(params=params, optimizers=optimizers, strategy_state=data["strategy_state"], order_rng=order_rng,
                   epoch_order=list(data["epoch_order"]), step=int(data["step"]),
                   train_seconds=float(data["train_seconds"]), init_seconds=float(data["init_seconds"]),
                   initial_count=int(data["initial_count"]), history=list(data["history"]),
                   loss_sum=loss_sum, loss_count=loss_count, init_info=data.get("init_info", {}))
