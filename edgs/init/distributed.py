"""The matched init's tasks (edgs/init/tasks.py) on a Dask cluster (edgs/cluster.py): the same result
as in one process, bit for bit.

The task graph of one init:
* the scene goes to every worker once, scattered as a `SceneOnWorkers`: cameras, split and image
  loaders, not pixels. Each worker process loads the images its tasks read from the scene's files (which
  must be at the same path on every worker) and keeps them: images are read once per worker, and never
  sent through the client (a JPEG read is ~30x fewer bytes than the float32 image; docs/scaling.md);
* one task per matched pair (MatchPlan.pairs): load both images, match both directions;
* one task per reference: reference_task on the PairMatches of its neighbours, which the scheduler
  brings from the workers that computed them, and runs where most of them already are.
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
from edgs.init.tasks import MatchPlan, PairMatch, ReferenceOutput, ReferenceWork, match_pair, reference_task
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

    @classmethod
    def connect(cls, workers: int = 0, address: str = "") -> "DaskExecutor":
        return cls(workers, address)

    def __enter__(self) -> "DaskExecutor":
        self.client = self._stack.enter_context(dask_client(self.workers, self.address))
        self.description = describe(self.client, self.address)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stack.close()
        self.client = None

    def run(self, work: ReferenceWork, progress: bool) -> list[ReferenceOutput]:
        """The ReferenceOutputs of every reference of work.plan, in reference order."""
        from distributed import as_completed
        from tqdm.auto import tqdm

        scene = self.client.scatter(SceneOnWorkers(work.scene), broadcast=True, hash=False)
        futures = self._submit(scene, work)
        reference_of = {future.key: r for r, future in futures.items()}
        outputs = {}
        bar = tqdm(total=len(futures), desc="edgs init: references done across the cluster", unit="ref",
                   disable=not progress)
        for future in as_completed(list(futures.values())):
            ref = reference_of[future.key]
            outputs[ref] = future.result()
            del futures[ref]  # releases its matches on the workers once no other reference needs them
            bar.update()
        bar.close()
        return [outputs[r] for r in work.plan.references]

    def _submit(self, scene, work: ReferenceWork) -> dict:
        """Submit the pair tasks and the reference tasks; {reference: its future}. The pair futures are
        not kept here: the scheduler holds each pair's matches until the references that take them ran."""
        plan: MatchPlan = work.plan
        run = uuid.uuid4().hex[:8]
        pairs = {(a, b): self.client.submit(match_on_worker, scene, work.config, a, b, retries=TASK_RETRIES,
                                            key=f"edgs-init-match-{a}-{b}-{run}")
                 for a, b in plan.pairs()}
        return {r: self.client.submit(reference_on_worker, scene, r, plan.neighbours[r],
                                      [(pairs[pair], which) for pair, which in plan.sources(r)], work.config,
                                      work.background, i == 0, retries=TASK_RETRIES,
                                      key=f"edgs-init-reference-{r}-{run}")
                for i, r in enumerate(plan.references)}
