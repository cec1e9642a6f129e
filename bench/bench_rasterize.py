"""Benchmark of edgs.render.rasterize (CPU backend) and the fused D-SSIM.

Random scenes (SH degree 3) at (20k, 256x256), (100k, 512x384), (500k, 1024x768):
forward and forward+backward medians, the pure-torch reference at the smallest size in
the same run, D-SSIM forward+backward at 512x384, and a full training step
(render + 0.8 L1 + 0.2 D-SSIM + backward + Adam). Peak RSS is reported at the end.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_rasterize.py [--repeats 7] [--quick] [--threads 1]
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_rasterize.py --stages --threads 1
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_rasterize.py --baseline REV [--quick]
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_rasterize.py --baseline REV --scene S --ply P [--data-factor F]

--baseline REV builds the kernels (edgs/render/csrc) of git revision REV beside the current ones and
times both in this process, alternating run by run, so that a speedup is a ratio measured side by side
(machine speed drifts ~2x between sessions). Both are driven by the current Python bindings, so REV's
kernels must have the same C interface (checked; the bench refuses otherwise). `--baseline portable` is
this tree's kernels built with the portable compositing loops instead of the AVX-512 ones.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import resource
import statistics
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from edgs.render import rasterize  # noqa: E402
from edgs.render.ssim import fused_ssim  # noqa: E402


def random_scene(n: int, width: int, height: int, seed: int = 0):
    """n Gaussians in the view frustum at depth 2..6, anisotropic scales ~0.3..3 % of the depth, SH3.

    Returns (params dict with leaf tensors, viewmats [1,4,4], Ks [1,3,3])."""
    g = torch.Generator().manual_seed(seed)
    focal = 0.9 * width
    depth = 2.0 + 4.0 * torch.rand(n, generator=g)
    u = (torch.rand(n, generator=g) - 0.5) * width / focal * 1.1
    v = (torch.rand(n, generator=g) - 0.5) * height / focal * 1.1
    means = torch.stack([u * depth, v * depth, depth], dim=1)
    log_scales = torch.log(depth[:, None] * 0.004) + 0.6 * torch.randn(n, 3, generator=g)
    quats = torch.randn(n, 4, generator=g)
    opacity_logits = torch.randn(n, generator=g)
    sh = torch.randn(n, 16, 3, generator=g) * 0.2
    sh[:, 0] = torch.randn(n, 3, generator=g) * 0.8
    params = {"means": means, "quats": quats, "log_scales": log_scales, "opacity_logits": opacity_logits, "sh": sh}
    params = {k: v.requires_grad_(True) for k, v in params.items()}
    viewmats = torch.eye(4)[None]
    Ks = torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])[None]
    return params, viewmats, Ks


def render(params, viewmats, Ks, width, height, backend="cpu"):
    return rasterize(
        params["means"], params["quats"], torch.exp(params["log_scales"]), torch.sigmoid(params["opacity_logits"]),
        params["sh"], viewmats, Ks, width, height, sh_degree=3, backend=backend,
    )


CPU_TIMES: list = []  # CPU-time medians of the last median_ms calls (process time, all threads)


def median_ms(fn, repeats: int) -> float:
    """Median wall time in ms; the median process CPU time goes to CPU_TIMES (the machine is
    shared, so CPU time shows what the code costs when the wall clock includes waiting)."""
    fn()  # warm-up (kernel build / load, allocator)
    times, cpu = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    CPU_TIMES.append(1e3 * statistics.median(cpu))
    return 1e3 * statistics.median(times)


def revision_sources(revision: str):
    """A temporary folder holding `revision`'s kernel sources (edgs/render/csrc, git show), as a Path."""
    import subprocess
    import tempfile
    from pathlib import Path

    from edgs.render import _build

    repo = Path(__file__).resolve().parents[1]
    folder = Path(tempfile.mkdtemp(prefix="edgs-baseline-"))
    for name in _build.SOURCES:
        proc = subprocess.run(["git", "-C", str(repo), "show", f"{revision}:edgs/render/csrc/{name}"],
                              capture_output=True)
        if proc.returncode != 0 and name in ("composite_avx512.h", "project_lanes.h"):  # older: unused there
            proc = subprocess.CompletedProcess(proc.args, 0, b"", b"")
        if proc.returncode != 0:
            raise SystemExit(f"--baseline {revision}: cannot read edgs/render/csrc/{name} there "
                             f"({proc.stderr.decode().strip()})")
        (folder / name).write_bytes(proc.stdout)
    return folder


def baseline_library(revision: str) -> str:
    """Path of the kernel library built from `revision`'s edgs/render/csrc (git show into a temp folder)."""
    from edgs.render import _build, cpu

    if revision == "portable":  # this tree's kernels with the portable compositing loops (the fallback)
        return str(_build.build_library(_build.source_dir(), defines=_build.PORTABLE_COMPOSITING))
    folder = revision_sources(revision)
    theirs, ours = set(_build.abi_signature(folder).splitlines()), set(_build.abi_signature().splitlines())
    only_ours = {line for line in ours - theirs if not any(f"edgs_{k}_" in line for k in cpu.OPTIONAL_KERNELS)}
    if not theirs <= ours or only_ours:  # the optional kernels may be missing there: the bindings fall back
        raise SystemExit(f"--baseline {revision}: its kernels' C interface differs from the current one, so the "
                         "current bindings cannot drive them; build that revision in its own checkout instead")
    return str(_build.build_library(folder))


def ab_median_ms(fn, repeats: int, library: str) -> tuple[float, float, float, float]:
    """(current, baseline) median wall ms of fn, then (current, baseline) median process CPU ms (all
    threads: what the shared machine's time-slicing does not inflate), alternating current / baseline
    kernels run by run."""
    from edgs.render import cpu

    with cpu.use_library(library):
        fn()  # warm-up of the baseline
    fn()
    wall: dict = {"current": [], "baseline": []}
    cpu_ms: dict = {"current": [], "baseline": []}
    for _ in range(repeats):
        for side in ("current", "baseline"):
            with cpu.use_library(library) if side == "baseline" else contextlib.nullcontext():
                c0, t0 = time.process_time(), time.perf_counter()
                fn()
                wall[side].append(time.perf_counter() - t0)
                cpu_ms[side].append(time.process_time() - c0)
    med = {k: 1e3 * statistics.median(v) for k, v in wall.items()}
    med_cpu = {k: 1e3 * statistics.median(v) for k, v in cpu_ms.items()}
    return med["current"], med["baseline"], med_cpu["current"], med_cpu["baseline"]


def run_ab(revision: str, repeats: int, quick: bool, real: tuple | None = None) -> None:
    """The forward, forward+backward, D-SSIM and training-step cases (or with `real` = (scene, ply, data factor)
    only the real-scene case), current vs `revision`."""
    library = baseline_library(revision)
    print(f"baseline: kernels of {revision} ({library})")
    print(f"| case | current ms | {revision} ms | speedup ({revision} / current) | current CPU ms | {revision} CPU ms |"
          " CPU speedup |")
    print("|---|---|---|---|---|---|---|")
    if real:
        scene, ply, factor = real
        cases = [(f"{os.path.basename(scene)}, 4 views: render + loss + backward", real_scene_case(scene, ply, factor))]
    else:
        cases = []
        for n, w, h in [(20_000, 256, 256), (100_000, 512, 384)] + ([] if quick else [(500_000, 1024, 768)]):
            fwd, fwd_bwd = size_cases(n, w, h)
            cases += [(f"forward {n} at {w}x{h}", fwd), (f"forward+backward {n} at {w}x{h}", fwd_bwd)]
        cases += [("D-SSIM forward+backward 512x384x3", ssim_case()),
                  ("training step 100k at 512x384", train_step_case(100_000, 512, 384))]
    for name, fn in cases:
        now, base, now_cpu, base_cpu = ab_median_ms(fn, repeats, library)
        print(f"| {name} | {now:.1f} | {base:.1f} | {base / now:.2f}x | {now_cpu:.1f} | {base_cpu:.1f} | "
              f"{base_cpu / now_cpu:.2f}x |", flush=True)


def real_scene_case(scene: str, ply: str, data_factor: int | None, views: int = 4):
    """Render + 0.8 L1 + 0.2 fused D-SSIM + backward on the first `views` training views of a real scene
    from a saved state (a run's point_cloud.ply), SH degree 3: the kernels on what training sees."""
    import tempfile

    from edgs.train.config import TrainConfig
    from edgs.train.losses import photometric_loss
    from edgs.train.rendering import render as render_view
    from edgs.train.trainer import Trainer

    factor = {"data_factor": data_factor} if data_factor else {}
    config = TrainConfig(scene=scene, steps=30_000, out=tempfile.mkdtemp(prefix="edgs-bench-real-"), **factor)
    config.init.method, config.init.ply_path = "ply", ply
    trainer = Trainer(config, progress=False, log=lambda *a, **k: None)
    trainer.setup()
    ids = trainer.scene.train_ids[:views]

    def step():
        for index, view in enumerate(ids):
            image, _, _ = render_view(trainer.params, trainer.scene.cameras[view], 3, trainer.background)
            loss, _ = photometric_loss(image, trainer.train_images[index], 0.2, True)
            for p in trainer.params.values():
                p.grad = None
            loss.backward()

    return step


def size_cases(n, width, height, backend="cpu"):
    """(forward, forward+backward) closures on a random scene of n Gaussians at width x height."""
    params, viewmats, Ks = random_scene(n, width, height)

    def fwd():
        with torch.no_grad():
            render(params, viewmats, Ks, width, height, backend)

    def fwd_bwd():
        colors, alphas, info = render(params, viewmats, Ks, width, height, backend)
        info["means2d"].retain_grad()
        (colors.sum() + alphas.sum()).backward()

    return fwd, fwd_bwd


def bench_size(n, width, height, repeats, backend="cpu"):
    fwd, fwd_bwd = size_cases(n, width, height, backend)
    f = median_ms(fwd, repeats)
    fb = median_ms(fwd_bwd, repeats)
    return f, fb


def intersections(n, width, height):
    params, viewmats, Ks = random_scene(n, width, height)
    with torch.no_grad():
        _, _, info = render(params, viewmats, Ks, width, height)
    radii = info["radii"][0]
    vis = (radii > 0).all(-1)
    m = info["means2d"][0][vis]
    r = radii[vis].float()
    tx = (torch.ceil((m[:, 0] + r[:, 0]) / 16).clamp(0, math.ceil(width / 16))
          - torch.floor((m[:, 0] - r[:, 0]) / 16).clamp(0, math.ceil(width / 16)))
    ty = (torch.ceil((m[:, 1] + r[:, 1]) / 16).clamp(0, math.ceil(height / 16))
          - torch.floor((m[:, 1] - r[:, 1]) / 16).clamp(0, math.ceil(height / 16)))
    from edgs.render import cpu

    _, tile_list = cpu.bin_tiles(info["means2d"].reshape(-1, 2).contiguous(), info["radii"].reshape(-1, 2).contiguous(),
                                 info["depths"].reshape(-1).contiguous(), None, 1, n, width, height,
                                 info["conics"].reshape(-1, 3).contiguous(), info["opacities"].reshape(-1).contiguous())
    return int(vis.sum()), int((tx * ty).sum()), int(tile_list.numel())


def bench_ssim(repeats):
    return median_ms(ssim_case(), repeats)


def ssim_case():
    g = torch.Generator().manual_seed(1)
    target = torch.rand(1, 3, 384, 512, generator=g)
    img = torch.rand(1, 3, 384, 512, generator=g).requires_grad_(True)

    def step():
        img.grad = None
        (1.0 - fused_ssim(img, target)).backward()

    return step


def bench_train_step(n, width, height, repeats):
    return median_ms(train_step_case(n, width, height), repeats)


def train_step_case(n, width, height):
    params, viewmats, Ks = random_scene(n, width, height)
    target = torch.rand(height, width, 3, generator=torch.Generator().manual_seed(2))
    opt = torch.optim.Adam(list(params.values()), lr=1e-3, fused=True)  # fused CPU Adam: ~8 ms vs ~37 ms here

    def step():
        opt.zero_grad(set_to_none=True)
        colors, _, info = render(params, viewmats, Ks, width, height)
        info["means2d"].retain_grad()
        image = colors[0]
        l1 = (image - target).abs().mean()
        d = 1.0 - fused_ssim(image.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None])
        (0.8 * l1 + 0.2 * d).backward()
        opt.step()

    return step


def bench_stages(n, width, height, repeats):
    """CPU-time medians (ms) of each stage of the cpu backend: projection+SH, binning, compositing
    (forward includes binning), compositing backward, projection+SH backward."""
    from edgs.render import cpu

    params, viewmats, Ks = random_scene(n, width, height)
    leaves = [params["means"].detach().requires_grad_(True), params["quats"].detach().requires_grad_(True),
              torch.exp(params["log_scales"]).detach().requires_grad_(True),
              torch.sigmoid(params["opacity_logits"]).detach().requires_grad_(True),
              params["sh"].detach().requires_grad_(True)]
    times: dict = {}

    def timed(name, fn):
        c0 = time.process_time()
        out = fn()
        times.setdefault(name, []).append(1e3 * (time.process_time() - c0))
        return out

    for _ in range(repeats + 1):
        radii, m2d, dep, con, opac, col = timed("projection+SH forward", lambda: cpu.project(
            *leaves[:4], leaves[4], viewmats, Ks, width, height, 0.3, 0.01, 1e10, 0.0, False, 3))
        flat = [t.detach().reshape(-1, k).contiguous() for t, k in ((m2d, 2), (radii, 2), (con, 3))]
        timed("binning", lambda: cpu.bin_tiles(flat[0], flat[1], dep.detach().reshape(-1).contiguous(), None, 1, n,
                                               width, height, flat[2], opac.detach().reshape(-1).contiguous()))
        c, a = timed("compositing forward (incl. binning)", lambda: cpu.composite(m2d, con, col, opac, dep, radii,
                                                                                  width, height))
        grads = timed("compositing backward", lambda: torch.autograd.grad(
            [c, a], [m2d, con, col, opac], [torch.ones_like(c), torch.ones_like(a)], retain_graph=True))
        timed("projection+SH backward", lambda: torch.autograd.grad([m2d, con, col, opac], leaves, list(grads)))
    return {k: statistics.median(v[1:]) for k, v in times.items()}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="skip the 500k size and the reference")
    ap.add_argument("--threads", type=int, default=0, help="torch/kernel threads (0 = torch default)")
    ap.add_argument("--stages", action="store_true", help="only the per-stage CPU times at 100k, 512x384")
    ap.add_argument("--baseline", metavar="REV", help="time the kernels of git revision REV beside the current ones")
    ap.add_argument("--scene", help="with --baseline and --ply: A/B on this real scene instead of the random ones")
    ap.add_argument("--ply", help="the saved state for --scene (a run's point_cloud.ply)")
    ap.add_argument("--data-factor", type=int, default=None)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, load avg {os.getloadavg()}")
    if args.baseline:
        real = (args.scene, args.ply, args.data_factor) if args.scene else None
        run_ab(args.baseline, args.repeats, args.quick, real)
        return
    if args.stages:
        for name, ms in bench_stages(100_000, 512, 384, args.repeats).items():
            print(f"{name:40s} {ms:7.1f} CPU ms")
        return
    sizes = [(20_000, 256, 256), (100_000, 512, 384)] + ([] if args.quick else [(500_000, 1024, 768)])
    print("| Gaussians | image | visible | tile intersections: radii boxes / ellipse-culled (used) |"
          " forward ms (CPU ms) | forward+backward ms (CPU ms) |")
    print("|---|---|---|---|---|---|")
    for n, w, h in sizes:
        vis, isect, used = intersections(n, w, h)
        reps = args.repeats if n < 500_000 else max(3, args.repeats // 2)
        f, fb = bench_size(n, w, h, reps)
        cf, cfb = CPU_TIMES[-2:]
        print(f"| {n} | {w}x{h} | {vis} | {isect} / {used} | {f:.1f} ({cf:.0f}) | {fb:.1f} ({cfb:.0f}) |", flush=True)
    if not args.quick:
        f, fb = bench_size(20_000, 256, 256, 3, backend="reference")
        fc, fbc = bench_size(20_000, 256, 256, args.repeats)
        print(f"| 20000 (reference) | 256x256 | | | {f:.1f} | {fb:.1f} |")
        print(f"reference / cpu at 20k 256x256 (same run): forward {f / fc:.1f}x, forward+backward {fb / fbc:.1f}x")
    t = bench_ssim(args.repeats * 2)
    print(f"D-SSIM forward+backward 512x384x3: {t:.1f} ms (CPU {CPU_TIMES[-1]:.1f} ms)")
    t = bench_train_step(100_000, 512, 384, args.repeats)
    print(f"training step (render + 0.8 L1 + 0.2 D-SSIM + backward + Adam), 100k at 512x384: "
          f"{t:.1f} ms (CPU {CPU_TIMES[-1]:.0f} ms)")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
