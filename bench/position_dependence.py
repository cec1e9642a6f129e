"""Does a per-element torch CPU kernel give an element the same result wherever it sits in its array?

Lazy pruning (edgs/train/inert.py) keeps inert rows inside the arrays, so every live Gaussian after one sits
at another position than under eager pruning. For each kernel of a training step that touches every
Gaussian, this computes it on an array of --n random values and on copies shifted by 1..--shifts places,
and counts the elements whose results differ (bit for bit):

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/position_dependence.py --n 74000 --shifts 69
"""
from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402


def adam(values: torch.Tensor, grads: torch.Tensor, fused: bool) -> torch.Tensor:
    """Parameter and both moments after 3 Adam steps, interleaved per element ([n * 3])."""
    p = torch.nn.Parameter(values.clone())
    opt = torch.optim.Adam([p], lr=0.01, eps=1e-15, fused=fused)
    for k in range(3):
        p.grad = grads * (k + 1) + values * 1e-4
        opt.step()
    s = opt.state[p]
    return torch.stack([p.detach(), s["exp_avg"], s["exp_avg_sq"]], dim=1).reshape(-1)


KERNELS = {
    "sigmoid": lambda x, g: torch.sigmoid(x),
    "sigmoid_backward": lambda x, g: torch.ops.aten.sigmoid_backward(g, torch.sigmoid(x)),
    "exp": lambda x, g: torch.exp(x),
    "exp backward (mul)": lambda x, g: g * torch.exp(x),
    "sub (opacity decay)": lambda x, g: x - 0.01005,
    "mul + add": lambda x, g: x * 1.37 + 0.3,
    "fused Adam (3 steps)": lambda x, g: adam(x, g, True),
    "for-loop Adam (3 steps)": lambda x, g: adam(x, g, False),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=74_000)
    ap.add_argument("--shifts", type=int, default=69)
    args = ap.parse_args(argv)
    gen = torch.Generator().manual_seed(0)
    x, g = torch.randn(args.n, generator=gen) * 3, torch.randn(args.n, generator=gen) * 1e-3
    print(f"n {args.n}, shifts 1..{args.shifts}, torch {torch.__version__}, "
          f"{torch.backends.cpu.get_cpu_capability()}, {torch.get_num_threads()} threads")
    print("| kernel | results that differ | of |")
    print("|---|---|---|")
    for name, fn in KERNELS.items():
        ref = fn(x, g)
        per = ref.numel() // args.n
        bad = sum(int((fn(x[s:].clone(), g[s:].clone()) != ref[s * per:]).sum()) for s in range(1, args.shifts + 1))
        total = sum((args.n - s) * per for s in range(1, args.shifts + 1))
        print(f"| {name} | {bad} | {total} |")


if __name__ == "__main__":
    main()
