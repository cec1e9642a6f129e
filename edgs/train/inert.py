"""Lazy pruning: a pruned Gaussian is made inert at once and removed from the arrays only every K steps.

An inert Gaussian keeps its row in every parameter and Adam moment, with its opacity logit set to
INERT_LOGIT (float32 -1e30: its sigmoid is 0, so the projection culls it before binning, it gets no gradient,
and neither Adam's updates nor the opacity decay move the logit: both are far below its float spacing).
Removing the rows (edgs.train.strategies.EdgsStrategy.compact) gives the arrays eager pruning would hold.

Bit-identity with eager pruning (tests/test_train_lazy_prune.py): a per-Gaussian result must not depend on
where the Gaussian sits in its array. Two of torch's CPU kernels of a step are position dependent: the
vectorised loops finish each array (sigmoid: each thread's chunk) with a scalar loop that rounds differently
(measured on shifted arrays: torch.sigmoid, sigmoid_backward and fused Adam's update differ by an ulp in some
of the tail elements, ~1 in 60 for the sigmoid; exp, add, mul, sub and the for-loop Adam never:
bench/position_dependence.py). While rows
are inert:
- the opacities are the sigmoid of the live logits gathered into one array (the array eager pruning would hold,
  so the same chunks and tails), scattered back with 0 at the inert rows; its backward likewise
  (`opacities_of`);
- fused Adam steps the whole arrays, then recomputes the last 16-31 elements of the eager array on a gathered
  copy that starts where the eager array has a multiple of 16 elements (`adam_step`). This relies on what was
  measured of torch's fused CPU Adam: its vector lanes do not depend on the position, and the scalar tail is
  the last numel % V elements (V = 8 or 16, the SIMD width), so that copy is stepped exactly as the eager
  array's end, and every other live element is in a vector lane of both arrays.
"""
from __future__ import annotations

import torch

INERT_LOGIT = -1e30  # opacity logit of an inert Gaussian (finite: the trainer's finiteness checks stay as they are)
ADAM_BLOCK = 16  # torch's fused CPU Adam steps 16-float units (a cache line); its SIMD width divides 16
FIND = "find"  # as `live` argument: look the inert rows up (else: live_rows' answer, taken once per step)


def live_rows(params) -> torch.Tensor | None:
    """int64 indices of the live (not inert) Gaussians in ascending order, or None when none is inert (always
    on CUDA, where pruning is eager: no device sync for the question)."""
    if params["opacities"].is_cuda:
        return None
    inert = params["opacities"].detach() == INERT_LOGIT
    if not bool(inert.any()):
        return None
    return torch.nonzero(~inert).squeeze(1)


def count_live(params) -> int:
    """Gaussians that are not inert."""
    return int(params["opacities"].shape[0] - (params["opacities"].detach() == INERT_LOGIT).sum())


@torch.no_grad()
def make_inert(params, rows: torch.Tensor) -> None:
    """Make the Gaussians at `rows` (int64 indices) inert, in place."""
    params["opacities"].index_fill_(0, rows, INERT_LOGIT)


class _LiveSigmoid(torch.autograd.Function):
    """sigmoid(logits) evaluated on the live rows gathered (N_live,), 0 at the inert rows; the backward
    evaluates sigmoid's derivative on the gathered rows too and is 0 at the inert ones."""

    @staticmethod
    def forward(ctx, logits, live):
        live_opacities = torch.sigmoid(logits.index_select(0, live))
        out = logits.new_zeros(logits.shape)
        out.index_copy_(0, live, live_opacities)
        ctx.save_for_backward(live, live_opacities)
        return out

    @staticmethod
    def backward(ctx, grad):
        live, live_opacities = ctx.saved_tensors
        out = torch.zeros_like(grad)
        out.index_copy_(0, live, torch.ops.aten.sigmoid_backward(grad.index_select(0, live), live_opacities))
        return out, None


def opacities_of(logits: torch.Tensor, live=FIND) -> torch.Tensor:
    """Opacities (N,) in [0, 1] of opacity logits (N,): torch.sigmoid, or while Gaussians are inert the same
    values the compacted array would give, with 0 at the inert rows (differentiable in `logits`).
    live: live_rows' answer for these logits, or FIND."""
    if logits.is_cuda:
        return torch.sigmoid(logits)
    if live is FIND:
        live = live_rows({"opacities": logits})
    return torch.sigmoid(logits) if live is None else _LiveSigmoid.apply(logits, live)


def adam_step(optimizers: dict, params, live=FIND) -> None:
    """Step every optimiser and clear its gradients (set to None), as eager pruning's arrays would be stepped
    (module docstring); without inert rows or on non-fused Adam a plain `step()`. live: live_rows(params)
    before the step, or FIND."""
    if live is FIND:
        live = live_rows(params)
    for optimizer in optimizers.values():
        tail = None if live is None else _eager_tail(optimizer, live)
        optimizer.step()
        if tail is not None:
            _restep_tail(optimizer, *tail)
        optimizer.zero_grad(set_to_none=True)


def _fused_cpu_adam(optimizer) -> bool:
    group = optimizer.param_groups[0]
    return (isinstance(optimizer, torch.optim.Adam) and bool(optimizer.defaults.get("fused"))
            and not group["amsgrad"] and len(optimizer.param_groups) == 1 and len(group["params"]) == 1
            and not group["params"][0].is_cuda)


def _tail_positions(param: torch.Tensor, live: torch.Tensor) -> torch.Tensor:
    """Flat indices into `param` (N, ...) of the elements that the compacted array (live rows only) holds
    from its last multiple of ADAM_BLOCK elements but one to its end (16-31 elements, all if fewer)."""
    per_row = param[0].numel() if param.shape[0] else 1
    length = live.shape[0] * per_row
    start = max(0, (length // ADAM_BLOCK - 1) * ADAM_BLOCK)
    eager = torch.arange(start, length, dtype=torch.int64)
    return live[eager // per_row] * per_row + eager % per_row


def _eager_tail(optimizer, live: torch.Tensor):
    """(param, flat indices, the tail's parameter / gradient / moments before the step), or None when no
    fix-up is needed (not fused CPU Adam, no gradient, no Gaussians)."""
    if not _fused_cpu_adam(optimizer):
        return None
    param = optimizer.param_groups[0]["params"][0]
    if param.grad is None or live.numel() == 0:
        return None
    where = _tail_positions(param, live)
    state = optimizer.state.get(param, {})
    tails = [t.reshape(-1).index_select(0, where) for t in (param.detach(), param.grad)]
    for key in ("exp_avg", "exp_avg_sq"):  # Adam's first step starts them at 0
        tails.append(state[key].reshape(-1).index_select(0, where) if key in state else torch.zeros_like(tails[0]))
    return param, where, tails


@torch.no_grad()
def _restep_tail(optimizer, param, where, before) -> None:
    """Recompute the tail's Adam update from its values before the step and write it over the step's."""
    group, state = optimizer.param_groups[0], optimizer.state[param]
    tail_param, tail_grad, exp_avg, exp_avg_sq = before
    beta1, beta2 = group["betas"]
    torch._fused_adam_([tail_param], [tail_grad], [exp_avg], [exp_avg_sq], [], [state["step"].clone()],
                       lr=float(group["lr"]), beta1=beta1, beta2=beta2, weight_decay=group["weight_decay"],
                       eps=group["eps"], amsgrad=group["amsgrad"], maximize=group["maximize"])
    param.view(-1).index_copy_(0, where, tail_param)
    state["exp_avg"].view(-1).index_copy_(0, where, exp_avg)
    state["exp_avg_sq"].view(-1).index_copy_(0, where, exp_avg_sq)
