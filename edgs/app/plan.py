"""`edgs run` settings for the machine it runs on.

On a CUDA GPU the paper's settings (full resolution, 30k steps, 180 references x 20k samples). On a
CPU a total time budget (10 minutes unless --time-budget says otherwise) and settings that fit it:
training images of long side ~512 px, fewer video frames, SIFT at 1024 px with sequential matching
for videos, and an init whose number of Gaussians follows the training images' size. A value the user
gave on the command line always wins over the plan; every choice is printed and recorded.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

CPU_BUDGET_SECONDS = 600.0
CPU_LONG_SIDE = 512            # training resolution on a CPU, pixels (long side)
CPU_VIDEO_FRAMES = 40          # frames picked from a video on a CPU (60 on CUDA)
CPU_SIFT_SIDE = 1024           # longest side SIFT sees on a CPU (1600 on CUDA)
CPU_GAUSSIANS_PER_PIXEL = 0.4  # initial Gaussians per pixel of one training image on a CPU
CPU_MAX_REFERENCES = 8       # references of the init for the 10-minute budget (scaled with the budget)
CPU_VIDEO_RENDER_FRAMES = 90


@dataclass
class RunPlan:
    """What `edgs run` will do; None means "the library default" (full resolution, no budget...)."""

    device: str
    budget_seconds: float | None
    long_side: int | None
    num_frames: int
    sift_max_image_size: int
    video_matcher: str
    video_frames: int
    num_references: int | None = None
    samples_per_reference: int | None = None
    reasons: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)

    def lines(self) -> list[str]:
        """One printable line per choice, with where it came from."""
        out = [f"device: {self.device}"]
        for name in (f.name for f in fields(self) if f.name not in ("device", "reasons")):
            value = getattr(self, name)
            shown = "none" if value is None else value
            out.append(f"{name}: {shown} ({self.reasons.get(name, 'default')})")
        return out


def plan_run(device: str, user: dict | None = None) -> RunPlan:
    """The plan for `device` ("cpu" or "cuda"); `user` holds the values given on the command line
    (keys as in RunPlan; budget_seconds may be 0 for "no budget")."""
    user = {k: v for k, v in (user or {}).items() if v is not None}
    cpu = device == "cpu"
    plan = RunPlan(
        device=device,
        budget_seconds=CPU_BUDGET_SECONDS if cpu else None,
        long_side=CPU_LONG_SIDE if cpu else None,
        num_frames=CPU_VIDEO_FRAMES if cpu else 60,
        sift_max_image_size=CPU_SIFT_SIDE if cpu else 1600,
        video_matcher="sequential" if cpu else "auto",
        video_frames=CPU_VIDEO_RENDER_FRAMES if cpu else 120,
    )
    why = "CPU: fits the time budget" if cpu else "CUDA: the paper's setting"
    plan.reasons = {name: why for name in ("budget_seconds", "long_side", "num_frames", "sift_max_image_size",
                                           "video_matcher", "video_frames")}
    for name, value in user.items():
        if name == "budget_seconds" and value == 0:
            value = None
        setattr(plan, name, value)
        plan.reasons[name] = "given"
    if cpu and plan.budget_seconds and "num_frames" not in user:  # a longer budget affords more frames
        plan.num_frames = int(min(200, max(20, round(CPU_VIDEO_FRAMES * budget_scale(plan)))))
    return plan


def budget_scale(plan: RunPlan) -> float:
    """The plan's budget over the CPU default (1 = 10 minutes); 1 without a budget."""
    return (plan.budget_seconds or CPU_BUDGET_SECONDS) / CPU_BUDGET_SECONDS


def data_factor_for(width: int, height: int, long_side: int | None) -> int:
    """Integer downscale that brings the image's long side closest to `long_side` (1 = full size)."""
    if not long_side:
        return 1
    return max(1, int(round(max(width, height) / long_side)))


def init_size_for(plan: RunPlan, width: int, height: int, num_train: int) -> tuple[int | None, int | None]:
    """(references, samples per reference) of the EDGS init for training images of width x height.

    On a CPU the init gets ~CPU_GAUSSIANS_PER_PIXEL Gaussians per pixel of one image (the step time
    follows the pixels and the Gaussians' overlap), spread over CPU_MAX_REFERENCES references for
    10 minutes, more or fewer in proportion to the budget (docs/results.md, "Fewer references, more
    samples each"); on CUDA the library's (paper) defaults. Values the user gave are kept."""
    refs, samples = plan.num_references, plan.samples_per_reference
    if plan.device != "cpu":
        return refs, samples
    if refs is None:  # 8 references for 10 minutes, in proportion to the budget (4 .. 180, the paper's)
        budget_refs = int(min(180, max(4, round(CPU_MAX_REFERENCES * budget_scale(plan)))))
        refs = max(1, min(budget_refs, num_train))
        plan.reasons.setdefault("num_references", f"CPU: {budget_refs} for the budget, {num_train} training views")
    if samples is None:
        total = CPU_GAUSSIANS_PER_PIXEL * width * height
        samples = int(math.ceil(total / refs / 100.0)) * 100
        plan.reasons.setdefault("samples_per_reference",
                                f"CPU: ~{CPU_GAUSSIANS_PER_PIXEL} Gaussians per pixel of a {width}x{height} image")
    plan.num_references, plan.samples_per_reference = refs, samples
    return refs, samples
