"""A/B of the step overheads outside the compositing kernels, in one process, alternating run by run.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_step_overheads.py --scene ../shared/scenes/fern \
        --data-factor 8 --ply runs/.../point_cloud.ply --repeats 21

Cases (medians of wall and process CPU ms; "new" / "old" below 1 is faster):
- projection forward + backward (SH degree 3, the first training view) with the uninitialised buffers that
  the kernels fill row by row (edgs_features_v) against zero-filled ones (what earlier kernels need);
- one prune of `--prune` Gaussians of the state: lazy (made inert) against eager (every parameter and both
  Adam moments copied with index_select);
- 0.8 L1 + 0.2 D-SSIM forward + backward on the first training image (a noisy copy as the render): the fused
  node (edgs.render.ssim.fused_l1_dssim) against the autograd graph it replaces.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def timed(fn) -> tuple[float, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)


def ab(name: str, new, old, repeats: int) -> None:
    """Print the medians of new() and old(), called alternately `repeats` times after one warm-up each."""
    new(), old()
    runs = {"new": [], "old": []}
    for _ in range(repeats):
        for side, fn in (("new", new), ("old", old)):
            runs[side].append(timed(fn))
    (nw, nc), (ow, oc) = ([statistics.median(r[i] for r in runs[s]) for i in (0, 1)] for s in ("new", "old"))
    print(f"| {name} | {nw:.2f} | {ow:.2f} | {nw / ow:.3f}x | {nc:.2f} | {oc:.2f} | {nc / oc:.3f}x |", flush=True)


def projection_case(trainer, zeroed: bool):
    from edgs.render import cpu
    from edgs.train.rendering import camera_tensors

    params = trainer.params
    camera = trainer.scene.cameras[trainer.scene.train_ids[0]]
    viewmats, Ks = camera_tensors([camera], "cpu")
    leaves = [params[k].detach().clone().requires_grad_(True) for k in ("means", "quats", "scales", "opacities",
                                                                         "sh0", "shN")]

    def run():
        features = cpu._fns["features"]
        if zeroed:
            cpu._fns["features"] = 0
        try:
            means, quats, log_scales, logits, sh0, shN = leaves
            out = cpu.project(means, quats, torch.exp(log_scales), torch.sigmoid(logits), sh0, viewmats, Ks,
                              camera.width, camera.height, 0.3, 0.01, 1e10, 0.0, False, 3, sh_rest=shN)
            _, means2d, depths, conics, opac, colors = out
            total = means2d.sum() + depths.sum() + conics.sum() + opac.sum() + colors.sum()
            torch.autograd.grad(total, leaves)
        finally:
            cpu._fns["features"] = features

    return run


def prune_case(trainer, count: int, lazy: bool):
    from edgs.train import inert
    from edgs.train.strategies import remove_gaussians
    from edgs.train.state import build_optimizers

    base = {k: v.detach().clone() for k, v in trainer.params.items()}
    low = torch.zeros(len(base["means"]), dtype=torch.bool)
    low[torch.randperm(len(low), generator=torch.Generator().manual_seed(0))[:count]] = True
    rows = torch.nonzero(low).squeeze(1)
    params = torch.nn.ParameterDict({k: torch.nn.Parameter(v.clone()) for k, v in base.items()})
    optimizers = build_optimizers(params, trainer.config.optim, trainer.extent)
    for name, opt in optimizers.items():  # Adam moments as in training
        params[name].grad = torch.zeros_like(params[name])
        opt.step()
        opt.zero_grad(set_to_none=True)

    def run():
        if lazy:
            saved = params["opacities"].detach().clone()
            inert.make_inert(params, rows)
            params["opacities"].data.copy_(saved)  # put back for the next repeat (its cost is not a prune's)
        else:
            fresh = torch.nn.ParameterDict({k: torch.nn.Parameter(v) for k, v in params.items()})
            opts = {k: torch.optim.Adam([fresh[k]]) for k in fresh}
            for k in fresh:
                opts[k].state[fresh[k]] = dict(optimizers[k].state[params[k]])
            remove_gaussians(fresh, opts, low)

    return run


def loss_case(trainer, fused: bool):
    from edgs.render.ssim import fused_l1_dssim, fused_ssim
    from edgs.train.losses import _to_bchw

    target = trainer.train_images[0]
    render = (target + 0.05 * torch.randn(target.shape, generator=torch.Generator().manual_seed(0))).requires_grad_(True)

    def run():
        if fused:
            loss = fused_l1_dssim(render, target, 0.2)[0]
        else:
            l1 = (render - target).abs().mean()
            loss = 0.8 * l1 + 0.2 * (1.0 - fused_ssim(_to_bchw(render), _to_bchw(target)))
        render.grad = None
        loss.backward()

    return run


def main(argv=None):
    from edgs.train.config import TrainConfig
    from edgs.train.trainer import Trainer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", required=True)
    ap.add_argument("--data-factor", type=int, default=None)
    ap.add_argument("--ply", required=True, help="the saved state (a run's point_cloud.ply)")
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--prune", type=int, default=40, help="Gaussians pruned in the prune case")
    args = ap.parse_args(argv)
    config = TrainConfig(scene=args.scene, data_factor=args.data_factor, steps=30_000,
                         out=tempfile.mkdtemp(prefix="edgs-bench-overheads-"))
    config.init.method, config.init.ply_path = "ply", args.ply
    trainer = Trainer(config, progress=False, log=lambda *a, **k: None)
    trainer.setup()
    print(f"{args.scene}, {len(trainer.params['means'])} Gaussians, {args.repeats} alternating repeats, "
          f"load avg {os.getloadavg()}")
    print("| case | new wall ms | old wall ms | ratio | new CPU ms | old CPU ms | ratio |")
    print("|---|---|---|---|---|---|---|")
    ab("projection fwd+bwd: uninitialised (new) / zero-filled (old) buffers",
       projection_case(trainer, False), projection_case(trainer, True), args.repeats)
    ab(f"prune {args.prune}: lazy (new) / eager index_select (old)",
       prune_case(trainer, args.prune, True), prune_case(trainer, args.prune, False), args.repeats)
    ab("L1 + D-SSIM fwd+bwd: fused node (new) / autograd graph (old)",
       loss_case(trainer, True), loss_case(trainer, False), args.repeats)


if __name__ == "__main__":
    main()
