"""EDGS initialisation, in the order of the paper's method (Sec. 3): reference views and their nearest
neighbours -> per reference: dense matches, triangulation, the sampling distribution p^i, colour, SH and
scale of the sampled splats (edgs/init/reference.py, run as tasks by edgs/init/tasks.py: in this process,
or on a Dask cluster with edgs/init/distributed.py) -> the union over references (edgs/init/splats.py).
Not in the paper: the free-space test of the matched points (edgs/init/consistency.py), hole filling
(edgs/init/holes.py, and of the views the references leave uncovered: edgs/init/coverage.py) and the
visual-hull carving of RGBA scenes. A user
point cloud replaces the matching altogether (edgs/init/pointcloud_path.py).

Entry point for the trainer: `initialize(scene, config, progress) -> InitResult`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from edgs.gaussians import Gaussians
from edgs.init.appearance import balance_appearance
from edgs.init.config import InitConfig
from edgs.init.consistency import free_space_floaters
from edgs.init.coverage import fill_uncovered_views
from edgs.init.holes import candidates_at, merged
from edgs.init.neighbours import nearest_neighbours, select_reference_views
from edgs.init.pointcloud_path import pointcloud_parts
from edgs.init.report import evenly_spaced, matching_summary
from edgs.init.splats import ReferencePoints, assemble, hole_scales
from edgs.init.tasks import MatchPlan, ReferenceWork, SerialExecutor
from edgs.init.triangulation import project
from edgs.scene.scene import Scene
from edgs.timing import StageTimer

STAGES = ("neighbours", "matching", "triangulation", "sampling", "colour_sh", "assemble")


@dataclass
class InitResult:
    """gaussians: in the scene's frame, SH degree 3. seconds: per stage plus "total".
    info: counts etc. (JSON-serialisable). preview: matches of the first reference view
    (reference, neighbours, warps, confidences, sampled pixels) for plots, or None."""

    gaussians: Gaussians
    seconds: dict
    info: dict
    config: InitConfig
    preview: dict | None = None


def initialize(scene: Scene, config: InitConfig | None = None, progress: bool = True,
               background=None, matcher=None) -> InitResult:
    """EDGS initialisation of `scene` (in whatever frame it is given, e.g. scene.normalized()).

    background: (3,) RGB in [0, 1] that renders are composited onto (the trainer's), or None;
    used only by hole filling.
    matcher: a matcher object to use instead of the one config.matcher names (edgs/init/matchers/base.py's
    interface, or any object with `match_views(scene, a, b)`, see tasks.match_pair); this process only.

    Returns Gaussians with SH degree 3, isotropic scale k * depth / focal, identity
    rotation, the configured opacity, plus per-stage seconds and counts.
    """
    config = config or InitConfig()
    config.validate()
    timer = StageTimer(STAGES)
    t0 = time.perf_counter()
    if config.matcher == "pointcloud":
        parts, info, preview = pointcloud_parts(scene, config, timer, progress)
    else:  # Sec. 3.2-3.5, reference view by reference view, then hole filling
        parts, info, preview = matched_gaussians(scene, config, progress, timer, background, matcher)
    with timer.stage("assemble"):
        carved = carve_visual_hull(scene, parts) if config.use_alpha_mask and config.matcher != "pointcloud" else 0
        gaussians = assemble(parts, config)  # Sec. 3.4: the union over the references
    if config.colour_views > 0 and config.matcher != "pointcloud":  # not in the paper
        with timer.stage("colour_sh"):
            views = evenly_spaced(scene.train_ids, config.colour_views)
            gaussians, info["appearance"] = balance_appearance(gaussians, scene, views, config, background)
    with timer.stage("assemble"):
        info.update(result_counts(parts, gaussians, carved))
    seconds = dict(timer.seconds)
    seconds["total"] = time.perf_counter() - t0
    return InitResult(gaussians=gaussians, seconds=seconds, info=info, config=config, preview=preview)


def reference_views(scene: Scene, config: InitConfig) -> list[int]:
    """Sec. 3.2: the reference views (scene view ids, ascending) among the training cameras
    (config.reference_selection)."""
    train = list(scene.train_ids)
    chosen = select_reference_views(scene.train_cameras, config.num_references, config.neighbour_distance,
                                    config.seed, config.reference_selection)
    return [train[i] for i in chosen]


def neighbour_views(scene: Scene, references: list[int], count: int, config: InitConfig) -> dict[int, list[int]]:
    """Sec. 3.2: for each reference view id, the `count` nearest other training views (closest first)."""
    train = list(scene.train_ids)
    nearest = nearest_neighbours(scene.train_cameras, [train.index(r) for r in references], count,
                                 config.neighbour_distance)
    return {train[r]: [train[j] for j in views] for r, views in nearest.items()}


def matched_gaussians(scene: Scene, config: InitConfig, progress: bool, timer: StageTimer,
                      background=None, matcher=None) -> tuple[list, dict, dict | None]:
    """The matched path: ReferencePoints of every reference view, an info dict and the preview of the
    first reference (InitResult.preview).

    Reference views and their neighbours (Sec. 3.2), then per reference its dense matches (Sec. 3.2) and
    process_reference (triangulation, sampling, colour and SH: Sec. 3.3-3.5), then hole filling, as tasks
    (edgs/init/tasks.py) in this process or on a Dask cluster (config.workers / config.cluster). Each
    reference draws from its own Generator, reference_rng(config.seed, view index), so where the tasks
    ran does not change the result. The stage seconds are summed over the tasks, wherever they ran.
    """
    with timer.stage("neighbours"):  # Sec. 3.2
        refs = reference_views(scene, config)
        nbs = neighbour_views(scene, refs, config.num_neighbours, config)
    plan = MatchPlan(refs, nbs)
    work = ReferenceWork(scene, plan, config, background)
    with open_executor(config, matcher) as executor:
        outputs = executor.run(work, progress)  # Sec. 3.2-3.5, reference by reference
        add_seconds(timer, executor.seconds, *(out.seconds for out in outputs))
        parts = [out.part for out in outputs]
        if config.free_space_fraction > 0:  # not in the paper
            with timer.stage("sampling"):
                drop_floaters(scene, parts, config)
        if config.fill_holes > 0:  # not in the paper
            gate_count = min(config.fill_gate_views, len(scene.train_ids) - 1)
            fill_holes(executor, work, parts, neighbour_views(scene, refs, gate_count, config), progress, timer)
            if config.fill_views > 0:
                with timer.stage("sampling"):
                    parts += fill_uncovered_views(
                        scene, parts, lambda v: neighbour_views(scene, [v], gate_count, config)[v], background, config)
        ran_on = dict(executor.description)
    info = {"references": refs, "neighbours": {str(k): v for k, v in nbs.items()},
            "pairs_matched": len(plan.pairs()), "ran_on": ran_on}
    return parts, info, outputs[0].preview


def drop_floaters(scene: Scene, parts: list[ReferencePoints], config: InitConfig) -> None:
    """Remove the matched points of `parts` (before hole filling: points only) that the free-space test
    condemns (consistency.free_space_floaters) in up to config.fill_gate_views training views, evenly spaced;
    with hole filling on, their pixels become hole candidates of their reference (`refill_candidates`), so
    that the hole gate may place them again at a depth the views agree on. Each part's stats gain
    "floaters" and keep "sampled" = the matched points left."""
    points = np.concatenate([p.points for p in parts])
    colours = np.concatenate([p.colors for p in parts]).astype(np.float64)
    owner = np.concatenate([np.full(len(p.points), i) for i, p in enumerate(parts)])
    views = evenly_spaced(scene.train_ids, config.fill_gate_views)
    bad = free_space_floaters(points, colours, owner, [scene.cameras[v] for v in views],
                              [scene.image(v) for v in views], config.consistency_tolerance,
                              config.free_space_fraction)
    for part, condemned in zip(parts, np.split(bad, np.cumsum([len(p.points) for p in parts])[:-1])):
        if config.fill_holes > 0 and condemned.any() and not condemned.all():
            part.holes = merged(part.holes, refill_candidates(scene, part, condemned, config))
        part.keep(~condemned)
        part.stats.update({"sampled": len(part.points), "floaters": int(condemned.sum())})


def refill_candidates(scene: Scene, part: ReferencePoints, condemned: np.ndarray, config: InitConfig):
    """holes.HoleCandidates of a reference's `condemned` (M,) matched samples: their pixels and colours, the
    depth of the nearest kept sample and the sweep over the kept samples' depths."""
    cam = scene.cameras[part.reference]
    covered = np.zeros(cam.width * cam.height, bool)
    depth = np.zeros(covered.size)
    covered[part.pixels[~condemned]] = True
    depth[part.pixels[~condemned]] = project(cam.projection, part.points[~condemned])[1]
    return candidates_at(cam, scene.image(part.reference), part.pixels[condemned], covered, depth,
                         part.colors[condemned], config.fill_flat_tolerance)


def open_executor(config: InitConfig, matcher=None):
    """Where the init's tasks run: a DaskExecutor when config.workers or config.cluster ask for a cluster
    (edgs/init/distributed.py), else a SerialExecutor (this process; `matcher` replaces the config's).
    Use it as a context manager."""
    if config.workers or config.cluster:
        from edgs.init.distributed import DaskExecutor

        if matcher is not None:
            from edgs.errors import EdgsError

            raise EdgsError("init: a matcher object runs in this process only; drop --workers / --cluster")

        return DaskExecutor(config.workers, config.cluster)
    return SerialExecutor(matcher)


def add_seconds(timer: StageTimer, *seconds: dict) -> None:
    """Add per-stage seconds (of tasks run elsewhere) to `timer`."""
    for part in seconds:
        for stage, value in part.items():
            timer.seconds[stage] = timer.seconds.get(stage, 0.0) + value


def fill_holes(executor, work: ReferenceWork, parts: list[ReferencePoints], gate_views: dict[int, list[int]],
               progress: bool, timer: StageTimer) -> None:
    """Gate each reference's unmatched samples (holes.gate_holes, one task per reference on `executor`)
    against its `gate_views` and the z-buffers of all matched points, and append the kept ones: DC
    colour, sigma = scale_k * depth / focal / sqrt(fill_holes), or no pixel-rule limit (inf: assemble's
    kNN cap alone) for the samples on flat colour when scale_knn is set. Its seconds count as "sampling"."""
    config = work.config
    holes = {}
    with timer.stage("sampling"):
        matched = np.concatenate([p.points for p in parts])
        for part in parts:
            candidates, part.holes = part.holes, None
            if candidates is not None and len(candidates.pixels):
                holes[part.reference] = candidates
    gates = executor.gate_holes(work, matched, holes, gate_views, progress)
    add_seconds(timer, {"sampling": sum(gate.seconds for gate in gates.values())})
    with timer.stage("sampling"):
        for part in parts:
            if part.reference not in holes:
                continue
            candidates, gate = holes[part.reference], gates[part.reference]
            z = project(work.scene.cameras[part.reference].projection, gate.points)[1]
            scales = hole_scales(z, candidates, gate.kept, config)
            part.append(candidates.pixels[gate.kept], gate.points, candidates.colours[gate.kept], scales)
            part.stats.update({"filled": int(gate.kept.sum()), "fill_rejected": int((~gate.kept).sum()),
                               "filled_flat": int(np.isinf(scales).sum())})


def outside_masks(scene: Scene, points: np.ndarray) -> np.ndarray:
    """(N,) bool: points that project onto the background (alpha <= 0.5) of a training
    view whose image they fall in (the visual hull test; all False without alpha)."""
    out = np.zeros(len(points), bool)
    for i in scene.train_ids:
        alpha = scene.alpha(i)
        if alpha is None:
            continue
        uv, w = project(scene.cameras[i].projection, points)
        with np.errstate(invalid="ignore"):
            x, y = np.floor(uv[:, 0]), np.floor(uv[:, 1])
            inside = (w > 0) & (x >= 0) & (y >= 0) & (x < alpha.shape[1]) & (y < alpha.shape[0])
        idx = np.flatnonzero(inside)
        out[idx] |= alpha[y[idx].astype(int), x[idx].astype(int)] <= 0.5
    return out


def carve_visual_hull(scene: Scene, parts: list[ReferencePoints]) -> int:
    """Drop every part's points outside the visual hull of the RGBA training views (`outside_masks`);
    returns how many were dropped."""
    carved = 0
    for part in parts:
        outside = outside_masks(scene, part.points)
        part.keep(~outside)
        carved += int(outside.sum())
    return carved


def result_counts(parts: list[ReferencePoints], gaussians: Gaussians, carved: int) -> dict:
    """The counts InitResult.info gains after the union: carved points, Gaussians, per-reference stats,
    multi-view refined points and the matching summary (report.matching_summary)."""
    per_reference = {str(p.reference): p.stats for p in parts}
    return {"outside_alpha_masks": carved, "num_gaussians": len(gaussians), "per_reference": per_reference,
            "multiview_refined": int(sum(p.stats.get("multiview_refined", 0) for p in parts)),
            "matching": matching_summary(per_reference)}
