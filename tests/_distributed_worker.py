"""Run by tests/test_distributed_training.py under `torchrun --nproc_per_node 2`: exercises every exchange of
edgs.train.distributed.DataParallel on two gloo ranks and writes what each rank saw to OUT/rank<R>.json."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from edgs.errors import EdgsError
from edgs.train.config import OptimConfig
from edgs.train.distributed import DataParallel, launched_by_torchrun, process_group
from edgs.train.rendering import gaussians_to_params
from edgs.train.state import TrainState, build_optimizers


def _params(seed: int) -> torch.nn.ParameterDict:
    from edgs.gaussians import Gaussians

    g = torch.Generator().manual_seed(seed)
    points = torch.rand(6, 3, generator=g)
    return gaussians_to_params(Gaussians.create(points, torch.rand(6, 3, generator=g), torch.full((6, 3), 0.1),
                                                opacity=0.1, sh_degree=1), "cpu")


def main(out: Path) -> None:
    assert launched_by_torchrun()
    with process_group(torch.device("cpu")):
        parallel = DataParallel.current()
        rank = parallel.rank
        seen = {"rank": rank, "world_size": parallel.world_size, "active": parallel.active}
        # gradients averaged in place, scalars alike
        params = _params(0)
        for p in params.values():
            p.grad = torch.full_like(p, float(rank + 1))
        params["shN"].grad = None  # skipped on every rank
        scalars = parallel.average_gradients(params, {"loss": 1.0 + rank, "mse": 4.0 * rank})
        seen["scalars"] = scalars
        seen["grads"] = sorted({float(v) for k, p in params.items() if p.grad is not None for v in p.grad.flatten()})
        seen["shN_grad_none"] = params["shN"].grad is None
        # statistics: summed and maxed
        sums, maxima = [torch.tensor([1.0, 2.0]) * (rank + 1)], [torch.tensor([float(rank), 5.0 - rank])]
        parallel.share_statistics(sums, maxima)
        seen["sums"], seen["maxima"] = sums[0].tolist(), maxima[0].tolist()
        # broadcast, stop flags, batch shares
        seen["broadcast"] = parallel.broadcast({"from": rank})
        seen["any_of"] = parallel.any_of(rank == 1, False)
        seen["share"] = parallel.local_share(list(range(6)))
        # rank 0's state on every rank, RNG streams included
        torch.manual_seed(100 + rank)
        np.random.seed(100 + rank)
        state = None
        if rank == 0:
            p0 = _params(7)
            state = TrainState(params=p0, optimizers=build_optimizers(p0, OptimConfig(), 1.0), strategy_state={"k": 1},
                               order_rng=np.random.default_rng(5), step=3)
        shared = parallel.share_state(state, torch.device("cpu"), OptimConfig(), 1.0)
        seen["state_step"] = shared.step
        seen["state_means"] = shared.params["means"].flatten().tolist()
        seen["next_views"] = shared.next_views(4, 3)
        seen["torch_draw"] = torch.rand(2).tolist()
        seen["numpy_draw"] = np.random.rand(2).tolist()
        # identical parameters pass; a perturbed rank is caught on every rank
        parallel.assert_identical(shared.params, 3)
        if rank == 1:
            with torch.no_grad():
                shared.params["opacities"][0] += 1e-3
        try:
            parallel.assert_identical(shared.params, 4)
            seen["diverged"] = None
        except EdgsError as exc:
            seen["diverged"] = str(exc)
    (out / f"rank{rank}.json").write_text(json.dumps(seen))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
