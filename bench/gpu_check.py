"""The first thing to run on a CUDA machine: does the gsplat path agree with our CPU kernels, and how fast
does it train?

1. Agreement: random scenes (SH 0 and 3, classic and antialiased, several cameras) rendered by
   rasterize(backend="gsplat") on the GPU and backend="cpu" here: images, alphas, radii and the gradients
   of every input, compared with tolerances (float32, different summation orders).
2. Training: `edgs train` on lego and dtu_scan24 at the bench budget (2000 steps, EDGS init 16 x 4000) on
   the GPU, with test PSNR and wall time, against the CPU numbers recorded in docs/paper_results.md.
3. Timings: forward / forward+backward of the 100k 512x384 bench scene on both backends.

    python bench/gpu_check.py [--scenes ../shared/scenes] [--skip-train] [--out runs/gpu_check]

Exits 0 when every agreement check passes (training runs are reported, not judged), 1 otherwise, and 2
with a message when there is no CUDA device or gsplat is missing. On a CPU-only machine
`--backends cpu,reference` runs the same agreement checks between our two CPU backends (what the
test suite does), so the script itself is exercised everywhere.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from edgs.render import rasterize  # noqa: E402

TOLERANCES = {"image": 2e-3, "alpha": 2e-3, "grad": 2e-2}  # max abs (images) / relative L2 (gradients)


def random_scene(n: int, width: int, height: int, cameras: int, sh_degree: int, seed: int):
    """Inputs of rasterize (leaf tensors on the CPU, float32) for n Gaussians seen by `cameras` views."""
    g = torch.Generator().manual_seed(seed)
    focal = 0.9 * width
    depth = 2.0 + 4.0 * torch.rand(n, generator=g)
    u = (torch.rand(n, generator=g) - 0.5) * width / focal * 1.1
    v = (torch.rand(n, generator=g) - 0.5) * height / focal * 1.1
    inputs = {
        "means": torch.stack([u * depth, v * depth, depth], dim=1),
        "quats": torch.randn(n, 4, generator=g),
        "scales": (depth[:, None] * 0.01) * torch.exp(0.5 * torch.randn(n, 3, generator=g)),
        "opacities": torch.rand(n, generator=g) * 0.9 + 0.05,
        "colors": torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g) * 0.3,
    }
    viewmats = torch.eye(4).repeat(cameras, 1, 1)
    for c in range(1, cameras):  # small sideways moves
        viewmats[c, 0, 3] = 0.05 * c
    Ks = torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]]).repeat(cameras, 1, 1)
    return inputs, viewmats, Ks


def render_with_grads(backend: str, device: str, inputs, viewmats, Ks, width, height, sh_degree, mode):
    """(image, alpha, radii, {input: grad}) with a fixed random cotangent on image and alpha."""
    leaves = {k: v.to(device).clone().requires_grad_(True) for k, v in inputs.items()}
    colors, alphas, info = rasterize(
        leaves["means"], leaves["quats"], leaves["scales"], leaves["opacities"], leaves["colors"],
        viewmats.to(device), Ks.to(device), width, height, sh_degree=sh_degree, rasterize_mode=mode,
        backend=backend,
    )
    g = torch.Generator().manual_seed(7)
    w_colors = torch.rand(colors.shape, generator=g).to(device)
    w_alphas = torch.rand(alphas.shape, generator=g).to(device)
    ((colors * w_colors).sum() + (alphas * w_alphas).sum()).backward()
    grads = {k: v.grad.detach().cpu() for k, v in leaves.items()}
    return colors.detach().cpu(), alphas.detach().cpu(), info["radii"].detach().cpu(), grads


def compare(backend_a: str, device_a: str, backend_b: str, device_b: str) -> list[dict]:
    """Agreement of two backends on the random scenes; one row per case."""
    rows = []
    for sh_degree, mode, cameras in ((0, "classic", 1), (3, "classic", 2), (3, "antialiased", 1)):
        inputs, viewmats, Ks = random_scene(3000, 160, 120, cameras, sh_degree, seed=sh_degree + cameras)
        a = render_with_grads(backend_a, device_a, inputs, viewmats, Ks, 160, 120, sh_degree, mode)
        b = render_with_grads(backend_b, device_b, inputs, viewmats, Ks, 160, 120, sh_degree, mode)
        row = {"case": f"SH {sh_degree}, {mode}, {cameras} camera(s)",
               "image": float((a[0] - b[0]).abs().max()), "alpha": float((a[1] - b[1]).abs().max()),
               "radii_differ": float((a[2] != b[2]).any(-1).float().mean())}
        for name in inputs:
            ga, gb = a[3][name], b[3][name]
            row[f"grad {name}"] = float((ga - gb).norm() / gb.norm().clamp(min=1e-12))
        row["ok"] = (row["image"] <= TOLERANCES["image"] and row["alpha"] <= TOLERANCES["alpha"]
                     and row["radii_differ"] <= 0.01
                     and all(v <= TOLERANCES["grad"] for k, v in row.items() if k.startswith("grad")))
        rows.append(row)
    return rows


def time_backend(backend: str, device: str, repeats: int = 10) -> tuple[float, float]:
    """Median (forward, forward+backward) ms of the 100k 512x384 SH3 bench scene."""
    import statistics

    inputs, viewmats, Ks = random_scene(100_000, 512, 384, 1, 3, seed=0)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def fwd():
        with torch.no_grad():
            rasterize(*(inputs[k].to(device) for k in ("means", "quats", "scales", "opacities", "colors")),
                      viewmats.to(device), Ks.to(device), 512, 384, sh_degree=3, backend=backend)

    def fwd_bwd():
        render_with_grads(backend, device, inputs, viewmats, Ks, 512, 384, 3, "classic")

    out = []
    for fn in (fwd, fwd_bwd):
        fn()
        times = []
        for _ in range(repeats):
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            times.append(1e3 * (time.perf_counter() - t0))
        out.append(statistics.median(times))
    return out[0], out[1]


def train_scene(scene: Path, out: Path, device: str) -> dict:
    """`edgs train` at the bench budget; returns metrics.json's test numbers and the wall time."""
    cmd = [sys.executable, "-m", "edgs", "train", str(scene), "--out", str(out), "--steps", "2000",
           "--device", device, "--init-refs", "16", "--init-samples", "4000", "--quiet"]
    if scene.name == "lego":
        cmd += ["--data-factor", "4"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        return {"scene": scene.name, "error": proc.stderr[-2000:], "seconds": seconds}
    metrics = json.loads((out / "metrics.json").read_text())
    test = metrics.get("test") or {}
    return {"scene": scene.name, "psnr": test.get("psnr"), "ssim": test.get("ssim"), "seconds": seconds,
            "num_gaussians": metrics.get("num_gaussians")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backends", default="gsplat,cpu", help="two backends to compare (default gsplat,cpu)")
    ap.add_argument("--scenes", default=str(Path(__file__).resolve().parents[2] / "shared" / "scenes"))
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--out", default="runs/gpu_check")
    args = ap.parse_args(argv)
    backend_a, backend_b = args.backends.split(",")
    device_of = {"gsplat": "cuda", "cpu": "cpu", "reference": "cpu"}
    if "gsplat" in (backend_a, backend_b):
        if not torch.cuda.is_available():
            print("gpu_check: no CUDA device here (torch.cuda.is_available() is False)")
            return 2
        try:
            import gsplat
        except ImportError as exc:
            print(f"gpu_check: gsplat is not installed ({exc}); pip install gsplat==1.5.3")
            return 2
        print(f"CUDA device: {torch.cuda.get_device_name(0)}, torch {torch.__version__}, gsplat {gsplat.__version__}")
    rows = compare(backend_a, device_of[backend_a], backend_b, device_of[backend_b])
    print(f"\nagreement {backend_a} vs {backend_b} (tolerances {TOLERANCES}):")
    for row in rows:
        numbers = ", ".join(f"{k} {v:.2e}" for k, v in row.items() if k not in ("case", "ok"))
        print(f"  [{'ok' if row['ok'] else 'FAIL'}] {row['case']}: {numbers}")
    for backend in (b for b in (backend_a, backend_b) if b != "reference"):  # the reference takes minutes
        f, fb = time_backend(backend, device_of[backend], repeats=3 if backend == "reference" else 10)
        print(f"timing {backend}: 100k Gaussians at 512x384 SH3: forward {f:.1f} ms, forward+backward {fb:.1f} ms")
    if not args.skip_train and "gsplat" in (backend_a, backend_b):
        for name in ("lego", "dtu_scan24"):
            scene = Path(args.scenes) / name
            if scene.exists():
                print(f"train {name} on the GPU: {train_scene(scene, Path(args.out) / name, 'cuda')}", flush=True)
    return 0 if all(row["ok"] for row in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
