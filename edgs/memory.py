"""How much memory a run will need, how much there is, and a guard that stops a run before it starts.

    estimate = estimate_training(num_gaussians=3_600_000, width=1216, height=832, sh_degree=3, num_images=180)
    check_memory(estimate, "--data-factor 2")   # EdgsError naming both numbers when it does not fit

The estimates are peaks of the resident set (bytes), interpreter included, from a linear model whose
coefficients were measured on the CPU path by bench/bench_memory.py (docs/performance.md, "Memory"):

    training = base + per_gaussian(sh) * N + per_pixel * W * H + image_bytes * images
    init     = base + per_sample * refs * samples * (1 + fill_holes) + per_reference_pixel * J * W * H
                    + image_bytes * images + hole filling (per matched sample, z-buffer per gate view)

`available_memory()` is MemAvailable (psutil if installed, else /proc/meminfo), lowered to the cgroup limit
when there is one; EDGS_MEMORY_LIMIT (e.g. "8G") replaces it, EDGS_MEMORY_CHECK=0 turns the guard off.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from edgs.errors import EdgsError

GIB = 1024 ** 3
BASE_BYTES = 400 * 1024 ** 2       # python + torch + edgs + cv2/numba imported, allocator slack
TRAIN_PER_PIXEL = 160              # render, alpha, loss / SSIM maps and their gradients, per pixel of the view
TRAIN_EXTRA_PER_GAUSSIAN = 380     # projection / rasteriser buffers and the concatenated SH, per Gaussian
INIT_PER_SAMPLE = 850              # kept points + SH of every reference, then their union and kNN scales
INIT_PER_REFERENCE_PIXEL = 180     # per neighbour and pixel: matches, triangulated points, errors, masks
HOLES_PER_SAMPLE = 84              # hole filling: a copy of the matched points and their projection
HOLES_PER_GATE_PIXEL = 4           # hole filling: the float32 z-buffer of every gate view
IMAGE_BYTES_PER_PIXEL = 12         # cached float32 RGB
ALPHA_BYTES_PER_PIXEL = 4          # cached float32 alpha (RGBA scenes)


def num_param_floats(sh_degree: int) -> int:
    """Floats per Gaussian in the trainer: means 3, quats 4, log scales 3, opacity 1, SH 3 (d + 1)^2."""
    return 11 + 3 * (sh_degree + 1) ** 2


@dataclass
class MemoryEstimate:
    """A peak-memory estimate: total bytes, what it is made of (name -> bytes) and of which phase."""

    total: int
    parts: dict[str, int] = field(default_factory=dict)
    phase: str = ""

    def describe(self) -> str:
        parts = ", ".join(f"{name} {gib(b)}" for name, b in self.parts.items() if b > 0)
        return f"{self.phase}: {parts}" if self.phase else parts


def gib(num_bytes: float) -> str:
    value = num_bytes / GIB
    return f"{value:.2f} GiB" if value < 10 else f"{value:.1f} GiB"


def _estimate(parts: dict[str, float], phase: str) -> MemoryEstimate:
    parts = {k: int(v) for k, v in parts.items()}
    return MemoryEstimate(sum(parts.values()), parts, phase)


def estimate_training(num_gaussians: int, width: int, height: int, sh_degree: int = 3, num_images: int = 0,
                      alpha: bool = False) -> MemoryEstimate:
    """Peak bytes of CPU training: N Gaussians (parameters, their gradients and two Adam moments, plus the
    step's buffers), one W x H view rendered per step, `num_images` training images cached."""
    per_gaussian = 16 * num_param_floats(sh_degree) + TRAIN_EXTRA_PER_GAUSSIAN
    return _estimate({
        "interpreter": BASE_BYTES,
        f"{_count(num_gaussians)} Gaussians": per_gaussian * num_gaussians,
        f"rendering {width}x{height}": TRAIN_PER_PIXEL * width * height,
        f"{num_images} cached images": _image_bytes(width, height, alpha) * num_images,
    }, "training step")


def estimate_init(num_references: int, samples_per_reference: int, num_neighbours: int, width: int, height: int,
                  num_images: int, fill_holes: float = 0.0, alpha: bool = False, gate_views: int = 0) -> MemoryEstimate:
    """Peak bytes of the EDGS initialisation: every reference's samples kept until their union, one
    reference's dense matches at a time, `num_images` training images cached; with hole filling
    (fill_holes > 0) up to fill_holes x samples more points (more where a reference's matches cover less
    than half of it) and the z-buffers of `gate_views` views."""
    matched = num_references * samples_per_reference
    samples = matched * (1.0 + fill_holes)
    holes = (HOLES_PER_SAMPLE * matched + HOLES_PER_GATE_PIXEL * width * height * gate_views) if fill_holes > 0 else 0
    return _estimate({
        "interpreter": BASE_BYTES,
        f"{_count(samples)} initial points": INIT_PER_SAMPLE * samples,
        f"dense matches {width}x{height} x {num_neighbours}": INIT_PER_REFERENCE_PIXEL * num_neighbours * width * height,
        f"{num_images} cached images": _image_bytes(width, height, alpha) * num_images,
        f"hole filling over {gate_views} views": holes,
    }, "EDGS init")


def _image_bytes(width: int, height: int, alpha: bool) -> int:
    return (IMAGE_BYTES_PER_PIXEL + (ALPHA_BYTES_PER_PIXEL if alpha else 0)) * width * height


def _count(n: float) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e5 else f"{int(n)}"


# -- what is available ----------------------------------------------------------------------------
def parse_size(text: str) -> int:
    """Bytes from "8G", "512M", "2.5GiB", "1000000" (K, M, G, T are powers of 1024)."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([KMGT]?)(I?B)?\s*", str(text).upper())
    if match is None:
        raise EdgsError(f"EDGS_MEMORY_LIMIT: expected a size like 8G or 512M, got '{text}'")
    return int(float(match.group(1)) * 1024 ** " KMGT".index(match.group(2) or " "))


def available_memory() -> tuple[int, str]:
    """(bytes a new allocation can get without swapping or the OOM killer, where that number came from)."""
    limit = os.environ.get("EDGS_MEMORY_LIMIT")
    if limit:
        return parse_size(limit), "EDGS_MEMORY_LIMIT"
    try:
        import psutil

        available, source = int(psutil.virtual_memory().available), "psutil available"
    except ImportError:
        available, source = _meminfo_available(), "MemAvailable in /proc/meminfo"
    cgroup = _cgroup_headroom()
    if cgroup is not None and cgroup < available:
        return cgroup, "cgroup memory.max - memory.current"
    return available, source


def _meminfo_available() -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    raise EdgsError("/proc/meminfo: no MemAvailable line (set EDGS_MEMORY_LIMIT, e.g. 8G)")


def _cgroup_headroom() -> int | None:
    """memory.max - memory.current of this process's cgroup (v2), None without a limit."""
    try:
        rel = Path("/proc/self/cgroup").read_text().strip().split("::")[-1]
        folder = Path("/sys/fs/cgroup") / rel.lstrip("/")
        limit = (folder / "memory.max").read_text().strip()
        if limit == "max":
            return None
        return max(0, int(limit) - int((folder / "memory.current").read_text()))
    except (OSError, ValueError, IndexError):
        return None


def check_memory(estimate: MemoryEstimate, lower_with: str, available: int | None = None) -> None:
    """EdgsError when `estimate` exceeds the available memory, naming both and the flags that lower it.

    lower_with: the flags, e.g. "--data-factor N or fewer references (--refs)". EDGS_MEMORY_CHECK=0 skips
    the check; available: bytes (default: available_memory()).
    """
    if os.environ.get("EDGS_MEMORY_CHECK", "1").strip() == "0":
        return
    source = "given"
    if available is None:
        available, source = available_memory()
    if estimate.total > available:
        raise EdgsError(
            f"not enough memory: this run needs about {gib(estimate.total)} ({estimate.describe()}) but only "
            f"{gib(available)} is available ({source}). Lower it with {lower_with}; or set EDGS_MEMORY_CHECK=0 "
            "to start anyway (the system may then kill the process)")


# -- the runs' guards --------------------------------------------------------------------------------
def _largest_view(scene) -> tuple[int, int, int]:
    """(width, height, number) of the scene's training views, the size being the largest one's."""
    cams = scene.train_cameras or scene.cameras
    big = max(cams, key=lambda c: c.width * c.height)
    return big.width, big.height, len(cams)


def _has_alpha(scene) -> bool:
    return scene.format == "blender"  # RGBA images: their alpha is cached next to the colours


def images_cached_by_init(references: int, neighbours: int, train_images: int, gate_views: int = 0) -> int:
    """At most how many training images the EDGS init decodes and keeps: references, their neighbours and
    the views hole filling gates against."""
    return min(train_images, references * (1 + neighbours + gate_views))


def gate_views(init_config, train_images: int) -> int:
    """Training views whose z-buffers hole filling builds (0 without hole filling)."""
    if init_config.fill_holes <= 0:
        return 0
    refs = min(init_config.num_references, train_images)
    per_reference = min(getattr(init_config, "fill_gate_views", train_images), max(train_images - 1, 0))
    return min(train_images, refs * (1 + per_reference))


def init_config_estimate(init_config, width: int, height: int, train_images: int, alpha: bool = False,
                         all_images: bool = False) -> MemoryEstimate:
    """Peak of edgs.init.initialize with `init_config` (an InitConfig) on the CPU for `train_images` views of
    width x height. The init caches the images it reads (references, neighbours, hole-filling gates);
    all_images: every training image is cached already (the trainer's case)."""
    refs = min(init_config.num_references, train_images)
    neighbours = min(init_config.num_neighbours, max(train_images - 1, 1))
    gates = gate_views(init_config, train_images)
    images = train_images if all_images else max(images_cached_by_init(refs, neighbours, train_images), gates)
    return estimate_init(refs, init_config.samples_per_reference, neighbours, width, height, images,
                         init_config.fill_holes, alpha, gates)


def init_estimate(scene, init_config, all_images: bool = False) -> MemoryEstimate:
    """init_config_estimate for a loaded scene (its largest training view, its number of training views)."""
    width, height, count = _largest_view(scene)
    return init_config_estimate(init_config, width, height, count, _has_alpha(scene), all_images)


def check_init_memory(scene, init_config) -> None:
    """EdgsError before an EDGS initialisation that would not fit in memory."""
    check_memory(init_estimate(scene, init_config),
                 "--data-factor N (1/N^2 of the pixels), fewer references (--refs) or fewer samples per reference "
                 "(--samples; Gaussians = references x samples)")


def ply_vertex_count(path) -> int:
    """The vertex count in a .ply header (0 when unreadable: the reader reports the file itself)."""
    try:
        with open(path, "rb") as f:
            for _ in range(200):
                line = f.readline().decode("ascii", "replace").split()
                if line[:2] == ["element", "vertex"]:
                    return int(line[2])
                if line[:1] == ["end_header"]:
                    break
    except (OSError, ValueError, IndexError):
        pass
    return 0


def training_gaussians(config, scene, initial_count: int | None = None) -> tuple[int, str]:
    """(Gaussians the trainer will hold, the flag that lowers it) for a TrainConfig on `scene` (or for
    `initial_count` Gaussians handed to the trainer). 3DGS densification can grow the count later; MCMC
    grows it to strategy.mcmc.cap_max."""
    from edgs.init.config import InitConfig

    init = config.init
    if initial_count is not None:
        count, flag = int(initial_count), "fewer initial Gaussians"
    elif init.method == "edgs":
        edgs = InitConfig(**init.edgs)
        refs = min(edgs.num_references, len(scene.train_ids))
        count, flag = int(refs * edgs.samples_per_reference * (1 + edgs.fill_holes)), \
            "--init-refs / --init-samples (EDGS: references x samples Gaussians)"
    elif init.method == "sfm":
        count, flag = 0 if scene.points is None else len(scene.points), "another --init"
    elif init.method == "random":
        count, flag = int(init.num_random), "init.num_random in --config"
    else:
        count, flag = ply_vertex_count(init.ply_path), "a smaller --init ply:PATH"
    if config.strategy.name == "mcmc" and config.strategy.mcmc.cap_max > count:
        count, flag = int(config.strategy.mcmc.cap_max), "strategy.mcmc.cap_max in --config"
    return count, flag


def training_estimate(config, scene, device=None, initial_count: int | None = None) -> MemoryEstimate:
    """Peak of a training run (TrainConfig) on `scene` in host memory: its EDGS init or its training steps,
    whichever is larger; on a GPU only the cached images and the init stay on the host."""
    width, height, count = _largest_view(scene)
    n, _ = training_gaussians(config, scene, initial_count)
    on_cpu = device is None or getattr(device, "type", str(device)) == "cpu"
    steps = estimate_training(n if on_cpu else 0, width, height, config.sh_degree, count, _has_alpha(scene))
    if config.init.method != "edgs" or initial_count is not None:
        return steps
    from edgs.init.config import InitConfig

    init = init_estimate(scene, InitConfig(**config.init.edgs), all_images=True)
    return init if init.total > steps.total else steps


def check_training_memory(config, scene, device=None, initial_count: int | None = None) -> None:
    """EdgsError before a training run (TrainConfig on a loaded scene; `initial_count` Gaussians when they
    are handed to the trainer) that would not fit in memory."""
    _, flag = training_gaussians(config, scene, initial_count)
    check_memory(training_estimate(config, scene, device, initial_count),
                 f"--data-factor N (1/N^2 of the pixels) or {flag}")
