"""Pruning cost: edgs.train.strategies.remove_gaussians (one index, index_select) against the earlier
bool-mask version (p[keep] per tensor, which runs nonzero once per tensor), alternating in one process on
the same parameter set (6 tensors of a 3DGS model with SH degree 3 and their Adam moments).

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_prune.py [--gaussians 74000] [--repeats 9]
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from edgs.train import strategies  # noqa: E402

SHAPES = {"means": (3,), "quats": (4,), "scales": (3,), "opacities": (), "sh0": (1, 3), "shN": (15, 3)}


def model(n: int, seed: int = 0):
    """(ParameterDict, one Adam per tensor with one step taken, so both moments exist)."""
    torch.manual_seed(seed)
    params = torch.nn.ParameterDict({k: torch.nn.Parameter(torch.randn(n, *s)) for k, s in SHAPES.items()})
    optimizers = {k: torch.optim.Adam([{"params": [params[k]], "lr": 1e-3}]) for k in params}
    for k in params:
        params[k].grad = torch.randn_like(params[k])
        optimizers[k].step()
    return params, optimizers


def remove_with_bool_mask(params, optimizers, remove):
    """The version before 2026-12-16 (baseline)."""
    keep = ~remove
    strategies.replace_params(params, optimizers, lambda _n, p: p[keep], lambda _k, v: v[keep])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gaussians", type=int, default=74_000)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    old, new = model(args.gaussians), model(args.gaussians)
    times = {"bool mask": [], "index_select": []}
    for r in range(args.repeats):
        for name, (params, opts), fn in (("bool mask", old, remove_with_bool_mask),
                                         ("index_select", new, strategies.remove_gaussians)):
            remove = torch.rand(len(params["means"]), generator=torch.Generator().manual_seed(r)) < 0.001
            t0 = time.perf_counter()
            fn(params, opts, remove)
            times[name].append(time.perf_counter() - t0)
    same = all(torch.equal(old[0][k], new[0][k]) for k in SHAPES)
    med = {k: 1e3 * statistics.median(v) for k, v in times.items()}
    print(f"{args.gaussians} Gaussians, load avg {os.getloadavg()[0]:.1f}: bool mask {med['bool mask']:.1f} ms, "
          f"index_select {med['index_select']:.1f} ms per prune, ratio {med['bool mask'] / med['index_select']:.2f}x; "
          f"same parameters: {same}")


if __name__ == "__main__":
    main()
