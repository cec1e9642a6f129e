"""The matched init's tasks (edgs/init/tasks.py) on a Dask cluster (edgs/cluster.py): the same result
as in one process, bit for bit.

The task graph of one init:
* the scene goes to every worker once, scattered as a `SceneOnWorkers`: cameras, split and image
  loaders, not pixels. Each worker process loads the images its tasks read from the scene's files (which
  must be at the same path on every worker) and keeps them: images are read once per worker, and never
  sent through the client (a PNG is 5-8x fewer bytes than the float32 image: docs/scaling.md);
* one task per matched pair (MatchPlan.pairs): load both images, match both directions;
* one task per reference: reference_task on the PairMatches of its neighbours, which the scheduler
  brings from the workers that computed them, and runs where most of them already are;
* hole filling: the matched points of all references go to every worker once; one task per gate view
  builds its z-buffer, one task per reference gates its hole candidates against them.
Results come back per reference as they finish (the progress bar counts the references done across the
cluster) and are put in reference order. A task that raises is tried again (TASK_RETRIES); the tasks of
a worker that dies are rescheduled and the matches it held are recomputed, so the result is unchanged.
"""
from __future__ import annotations

import dataclasses
import time
import uuid
from contextlib import ExitStack

from edgs.cluster import TASK_RETRIES, dask_client, describe
from edgs.init.config import InitConfig
from edgs.init.holes import MatchedDepth
from edgs.init.tasks import (
    HoleGate, MatchPlan, PairMatch, ReferenceOutput, ReferenceWork, gate_task, match_pair, reference_task,
)
from edgs.scene.scene import Scene


class SceneOnWorkers:
    """A Scene as it travels to the workers: pickled without the images it has cached when it can load
    them itself (an image_loader / alpha_loader), so that a worker's copy fills its own cache."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene

    def __getstate__(self) -> dict:
        s = self.scene
        images = {} if s.image_loader is not None else s._cache
        alphas = {} if s.alpha_loader is not None else s._alpha_cache
        return {"scene": dataclasses.replace(s, _cache=images, _alpha_cache=alphas)}


# this worker process's matcher: (the repr of the InitConfig it was made from, the matcher)
_MATCHER: list = [None, None]


def worker_matcher(config: InitConfig) -> tuple[object, float]:
    """The matcher of `config`, made once per worker process (RoMa loads its weights once); returns it
    and the seconds spent making it now (0 when it was there)."""
    from edgs.init.matchers import make_matcher

    key = repr(config)
    if _MATCHER[0] == key:
        return _MATCHER[1], 0.0
    t0 = time.perf_counter()
    _MATCHER[:] = [key, make_matcher(config)]
    return _MATCHER[1], time.perf_counter() - t0


def match_on_worker(scene: SceneOnWorkers, config: InitConfig, a: int, b: int) -> PairMatch:
    """The pair task: match_pair of views a and b (its seconds include making the matcher, if it did)."""
    matcher, made = worker_matcher(config)
    pair = match_pair(matcher, scene.scene, a, b)
    pair.seconds += made
    return pair


def reference_on_worker(scene: SceneOnWorkers, ref: int, neighbours: list[int], sources: list, config: InitConfig,
                        background, keep_preview: bool) -> ReferenceOutput:
    """The reference task: reference_task on the worker's copy of the scene."""
    return reference_task(scene.scene, ref, neighbours, sources, config, background, keep_preview)


def depth_on_worker(scene: SceneOnWorkers, points, view: int) -> tuple:
    """The z-buffer task: (view's z-buffer (H, W) of the matched points (N, 3), seconds)."""
    t0 = time.perf_counter()
    zbuf = MatchedDepth(scene.scene.cameras, points)(view)
    return zbuf, time.perf_counter() - t0


def gate_on_worker(scene: SceneOnWorkers, holes, views: list[int], zbufs: dict, counted: list[int],
                   config: InitConfig) -> HoleGate:
    """The gate task: gate_task on the z-buffers of its views ({view: (z-buffer, seconds)}); the seconds
    of the `counted` z-buffers (those it is the first reference to use) are added to its own."""
    gate = gate_task(scene.scene, holes, views, {v: z for v, (z, _) in zbufs.items()}.__getitem__, config)
    gate.seconds += sum(zbufs[v][1] for v in counted)
    return gate


class DaskExecutor:
    """Runs the init's tasks on a Dask cluster: a LocalCluster of `workers` processes, or the scheduler at
    `address`. A context manager: the client (and a local cluster) live between enter and exit.
    `description`: what init.json records about the cluster; `seconds`: its own stage seconds (none:
    every second is spent in tasks, whose seconds come back with their outputs)."""

    def __init__(self, workers: int = 0, address: str = "") -> None:
        self.workers, self.address = workers, address
        self.client = None
        self.description: dict = {"executor": "dask"}
        self.seconds: dict[str, float] = {}
        self._stack = ExitStack()
        self._scene = None  # the scattered SceneOnWorkers of the current init
        self._run = uuid.uuid4().hex[:8]

    def __enter__(self) -> "DaskExecutor":
        self.client = self._stack.enter_context(dask_client(self.workers, self.address))
        self.description = describe(self.client, self.address)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._scene = None
        self._stack.close()
        self.client = None

    def run(self, work: ReferenceWork, progress: bool) -> list[ReferenceOutput]:
        """The ReferenceOutputs of every reference of work.plan, in reference order."""
        self._run = uuid.uuid4().hex[:8]
        self._scene = self.client.scatter(SceneOnWorkers(work.scene), broadcast=True, hash=False)
        outputs = self._gather(self._submit_references(work), "edgs init: references done across the cluster",
                               progress)
        return [outputs[r] for r in work.plan.references]

    def gate_holes(self, work: ReferenceWork, matched, holes: dict, gate_views: dict[int, list[int]],
                   progress: bool) -> dict[int, HoleGate]:
        """The HoleGate of each reference in `holes`: the matched points (N, 3) go to every worker once, one
        task per gate view builds its z-buffer, one task per reference gates its candidates."""
        if not holes:
            return {}
        points = self.client.scatter(matched, broadcast=True, hash=False)
        first_user: dict[int, int] = {}  # view -> the first reference (in order) that gates against it
        for r in holes:
            for v in gate_views[r]:
                first_user.setdefault(v, r)
        zbufs = {v: self._task(depth_on_worker, self._scene, points, v, key=f"depth-{v}") for v in first_user}
        futures = {r: self._task(gate_on_worker, self._scene, candidates, gate_views[r],
                                 {v: zbufs[v] for v in gate_views[r]}, [v for v in gate_views[r] if first_user[v] == r],
                                 work.config, key=f"gate-{r}")
                   for r, candidates in holes.items()}
        del zbufs  # held by the scheduler while a gate task needs them
        return self._gather(futures, "edgs init: hole filling across the cluster", progress)

    def _task(self, function, *args, key: str):
        """Submit one init task, retried TASK_RETRIES times, with a readable key unique to this init."""
        return self.client.submit(function, *args, retries=TASK_RETRIES, key=f"edgs-init-{key}-{self._run}")

    def _gather(self, futures: dict, description: str, progress: bool) -> dict:
        """{name: result} of {name: future}, as the futures finish; a finished future is let go at once,
        so that the scheduler can release what only it needed."""
        from distributed import as_completed
        from tqdm.auto import tqdm

        name_of = {future.key: name for name, future in futures.items()}
        results = {}
        with tqdm(total=len(futures), desc=description, unit="ref", disable=not progress) as bar:
            for future in as_completed(list(futures.values())):
                name = name_of[future.key]
                results[name] = future.result()
                del futures[name]
                bar.update()
        return results

    def _submit_references(self, work: ReferenceWork) -> dict:
        """Submit the pair tasks and the reference tasks; {reference: its future}. The pair futures are
        not kept here: the scheduler holds each pair's matches until the references that take them ran."""
        plan: MatchPlan = work.plan
        pairs = {(a, b): self._task(match_on_worker, self._scene, work.config, a, b, key=f"match-{a}-{b}")
                 for a, b in plan.pairs()}
        return {r: self._task(reference_on_worker, self._scene, r, plan.neighbours[r],
                              [(pairs[pair], which) for pair, which in plan.sources(r)], work.config,
                              work.background, i == 0, key=f"reference-{r}")
                for i, r in enumerate(plan.references)}
