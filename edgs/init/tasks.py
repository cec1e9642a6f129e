"""The matched init's per-reference work as tasks, which give the same result wherever they run: in this
process (`SerialExecutor`, the default) or on the workers of a Dask cluster (edgs/init/distributed.py).

* `MatchPlan`: the view pairs that are matched, and which direction of which pair each reference takes.
  The matcher computes both directions of a pair at once, so a pair is matched once, by the first
  reference (in reference order) that needs it; a later reference that is one of its neighbours takes
  the reverse direction.
* `match_pair`: the dense matches of one pair (Sec. 3.2).
* `reference_task`: process_reference (Sec. 3.3-3.5) with the reference's own Generator
  (reference.reference_rng) and its own StageTimer.
* `gate_task`: hole filling's gate of one reference's candidates (holes.gate_holes), once every
  reference is done (it needs the z-buffers of all matched points).

An executor's `run(work, progress)` returns one ReferenceOutput per reference, in reference order, and
its `gate_holes(...)` one HoleGate per reference with hole candidates. Since
every task is a pure function of the scene, the plan and the config, the result never depends on where
or in which order the tasks ran.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from edgs.init.config import InitConfig
from edgs.init.holes import HoleCandidates, MatchedDepth, gate_holes
from edgs.init.reference import process_reference, reference_rng
from edgs.init.splats import ReferencePoints
from edgs.scene.scene import Scene
from edgs.timing import StageTimer

# (warp (H, W, 2) float32: a pixel's continuous coordinates in the other view, confidence (H, W) in [0, 1])
Match = tuple[np.ndarray, np.ndarray]
Pair = tuple[int, int]


@dataclass
class MatchPlan:
    """references: reference view ids, in order; neighbours: {reference: its neighbour view ids, closest
    first}. All ids index scene.cameras."""

    references: list[int]
    neighbours: dict[int, list[int]]
    _order: dict[int, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._order = {r: i for i, r in enumerate(self.references)}

    def source(self, ref: int, neighbour: int) -> tuple[Pair, int]:
        """The matched pair that gives `ref`'s pixels in `neighbour`, and which direction of it: 0 for
        (ref, neighbour) itself, 1 for the reverse of (neighbour, ref) when `neighbour` is an earlier
        reference that has `ref` among its neighbours."""
        earlier = self._order.get(neighbour, len(self.references)) < self._order[ref]
        if earlier and ref in self.neighbours[neighbour]:
            return (neighbour, ref), 1
        return (ref, neighbour), 0

    def sources(self, ref: int) -> list[tuple[Pair, int]]:
        """`source` of each neighbour of `ref`, in the order of its neighbours."""
        return [self.source(ref, j) for j in self.neighbours[ref]]

    def pairs(self) -> list[Pair]:
        """Every matched pair (a, b) once, in the order the references first need them."""
        return [pair for r in self.references for pair, direction in self.sources(r) if direction == 0]

    def uses(self) -> dict[Pair, int]:
        """How many references take each matched pair (1, or 2 for a pair of mutual neighbours)."""
        count: dict[Pair, int] = {}
        for r in self.references:
            for pair, _ in self.sources(r):
                count[pair] = count.get(pair, 0) + 1
        return count


@dataclass
class PairMatch:
    """Both directions of one matched pair (a, b): a's pixels in b (forward), b's pixels in a (backward),
    and the seconds it took (loading the images included)."""

    forward: Match
    backward: Match
    seconds: float

    def direction(self, which: int) -> Match:
        return self.forward if which == 0 else self.backward


@dataclass
class ReferenceOutput:
    """What one reference task gives back: its points, its seconds per init stage (its own matching
    included) and, for the first reference only, the preview (see match_preview)."""

    part: ReferencePoints
    seconds: dict
    preview: dict | None = None


@dataclass
class ReferenceWork:
    """Everything the reference tasks read: the scene (in the frame the init runs in), the plan, the
    config and the background ((3,) RGB or None, for hole filling)."""

    scene: Scene
    plan: MatchPlan
    config: InitConfig
    background: np.ndarray | None = None


def match_pair(matcher, scene: Scene, a: int, b: int) -> PairMatch:
    """Dense matches of views a and b in both directions (Sec. 3.2). A matcher with a
    `match_views(scene, a, b)` method (one that needs the cameras, or a known geometry) gets the scene and
    the view ids; the others get the two images (`match_both`)."""
    t0 = time.perf_counter()
    if hasattr(matcher, "match_views"):
        forward, backward = matcher.match_views(scene, a, b)
    else:
        forward, backward = matcher.match_both(scene.image(a), scene.image(b))
    return PairMatch(forward, backward, time.perf_counter() - t0)


def reference_task(scene: Scene, ref: int, neighbours: list[int], sources: list[tuple[PairMatch, int]],
                   config: InitConfig, background, keep_preview: bool) -> ReferenceOutput:
    """process_reference of `ref` with its matches (`sources`: per neighbour, the PairMatch and which of its
    directions, from MatchPlan.source) and its own Generator. Its "matching" seconds are those of the
    pairs it matched itself (direction 0)."""
    timer = StageTimer()
    matches = [pair.direction(which) for pair, which in sources]
    part = process_reference(scene, ref, neighbours, matches, config, reference_rng(config.seed, ref), timer,
                             background)  # Sec. 3.3-3.5
    covered, part.covered = part.covered, None  # (H*W,) bool, only the preview keeps it
    seconds = dict(timer.seconds)
    seconds["matching"] = seconds.get("matching", 0.0) + sum(p.seconds for p, which in sources if which == 0)
    preview = match_preview(part, neighbours, matches, covered) if keep_preview else None
    return ReferenceOutput(part, seconds, preview)


@dataclass
class HoleGate:
    """What gating one reference's hole candidates gives: kept (F,) bool, the kept points (F_kept, 3) and
    the seconds it took (the z-buffers it built included)."""

    kept: np.ndarray
    points: np.ndarray
    seconds: float


def gate_task(scene: Scene, holes: HoleCandidates, views: list[int], depth, config: InitConfig) -> HoleGate:
    """holes.gate_holes of one reference's candidates against `views`; depth: view -> z-buffer (H, W) of
    all matched points (holes.MatchedDepth)."""
    t0 = time.perf_counter()
    kept, points = gate_holes(holes, views, scene.cameras, scene.image, depth, config.fill_colour_tolerance)
    return HoleGate(kept, points, time.perf_counter() - t0)


def match_preview(part: ReferencePoints, neighbours: list[int], matches: list, covered: np.ndarray) -> dict:
    """InitResult.preview of one reference: its neighbours, their warps (H, W, 2) and confidences (H, W),
    the sampled pixels, the covered pixels (H*W,) bool and the reference's stats."""
    return {"reference": part.reference, "neighbours": neighbours, "warps": [m[0] for m in matches],
            "confidences": [m[1] for m in matches], "sampled_pixels": part.pixels, "covered": covered,
            "stats": part.stats}


class SerialExecutor:
    """Runs the tasks one after another in this process, in reference order; a pair's matches are kept
    only until the references that take them are done. `seconds`: its own time per stage (the matcher's
    construction). matcher: a matcher object to use instead of the one the config names."""

    description = {"executor": "serial"}

    def __init__(self, matcher=None) -> None:
        self.seconds: dict[str, float] = {}
        self.matcher = matcher

    def run(self, work: ReferenceWork, progress: bool) -> list[ReferenceOutput]:
        from tqdm.auto import tqdm

        from edgs.init.matchers import make_matcher

        t0 = time.perf_counter()
        matcher = self.matcher if self.matcher is not None else make_matcher(work.config)
        self.seconds["matching"] = time.perf_counter() - t0
        plan, uses_left, held = work.plan, work.plan.uses(), {}
        outputs = []
        for r in tqdm(plan.references, desc="edgs init: match+triangulate per reference", disable=not progress,
                      unit="ref"):
            sources = []
            for (a, b), which in plan.sources(r):
                if (a, b) not in held:
                    held[a, b] = match_pair(matcher, work.scene, a, b)
                sources.append((held[a, b], which))
                uses_left[a, b] -= 1
                if uses_left[a, b] == 0:
                    del held[a, b]
            outputs.append(reference_task(work.scene, r, plan.neighbours[r], sources, work.config, work.background,
                                          keep_preview=not outputs))
        return outputs

    def gate_holes(self, work: ReferenceWork, matched: np.ndarray, holes: dict[int, HoleCandidates],
                   gate_views: dict[int, list[int]], progress: bool) -> dict[int, HoleGate]:
        """gate_task of each reference in `holes` against its gate_views, with the z-buffers of the
        matched points (N, 3) built once per view."""
        depth = MatchedDepth(work.scene.cameras, matched)
        return {r: gate_task(work.scene, candidates, gate_views[r], depth, work.config)
                for r, candidates in holes.items()}

    def close(self) -> None:
        pass

    def __enter__(self) -> "SerialExecutor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
