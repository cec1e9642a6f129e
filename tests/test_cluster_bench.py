"""The bench on a Dask cluster (issue 15): 2 local workers give the serial bench's result files; a run whose
worker dies is rescheduled and recorded once, from the attempt that finished; equal recipes are copied as in
a serial bench."""
from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from edgs.bench.runner import ResultStore, run_suite
from edgs.bench.scenes import SceneSpec
from edgs.bench.suites import BUDGETS, SUITES, select_configs
from edgs.cli import main

pytestmark = pytest.mark.slow

# what differs between two runs of the same job: when, where, how long (and paths under different --out)
NOT_RESULTS = {"created", "elapsed", "machine", "seconds", "run_dir", "train_dir", "scene_spec", "command"}


@pytest.fixture(scope="module")
def client():
    from distributed import Client

    from edgs.cluster import kept_environment, local_cluster

    # kept_environment: the nannies would leave OMP_NUM_THREADS=1 in this process (and in later tests)
    with kept_environment(), local_cluster(2) as cluster, Client(cluster) as client:
        yield client


def _results(record: dict) -> dict:
    """A record without its timings and paths; curve points without their wall seconds."""
    out = {k: v for k, v in record.items() if k not in NOT_RESULTS}
    out["curve"] = [{k: v for k, v in point.items() if k != "seconds"} for point in record.get("curve", [])]
    return out


def test_two_workers_give_the_serial_result_files(tmp_path):
    """`edgs bench main --configs edgs,3dgs --budget tiny` on the generated scene, serial and --workers 2."""
    records = {}
    for name, extra in (("serial", []), ("workers", ["--workers", "2"])):
        out = tmp_path / name
        assert main(["bench", "main", "--scenes", "generated", "--configs", "edgs,3dgs", "--budget", "tiny",
                     "--out", str(out), "--report", str(out / "report.md"), "--no-progress", *extra]) == 0
        records[name] = {p.stem: json.loads(p.read_text()) for p in sorted((out / "main" / "generated").glob("*.json"))}
    assert sorted(records["serial"]) == ["3dgs", "edgs"]
    for config, serial in records["serial"].items():
        cluster = records["workers"][config]
        assert serial["status"] == cluster["status"] == "ok"
        assert list(cluster) == list(serial)  # the same record, key for key
        assert _results(cluster) == _results(serial)
        assert cluster["metrics"]["psnr"] == serial["metrics"]["psnr"] and cluster["num_gaussians"] > 0


class DiesOnce:
    """A runner whose first attempt at `victim` leaves half a run folder and kills its worker process;
    every other attempt returns a result at once. Counts attempts in files under `marks`."""

    def __init__(self, marks: Path, victim: str) -> None:
        self.marks, self.victim = marks, victim

    def __call__(self, job) -> dict:
        mark = self.marks / f"{job.scene.name}-{job.config.name}"
        attempts = int(mark.read_text()) if mark.exists() else 0
        mark.write_text(str(attempts + 1))
        if job.config.name == self.victim and attempts == 0:
            job.run_dir.mkdir(parents=True, exist_ok=True)
            (job.run_dir / "metrics.json").write_text('{"half')
            os.kill(os.getpid(), signal.SIGKILL)
        psnr = 20.0 + int(job.fingerprint()[:4], 16) / 65536.0
        return {"metrics": {"psnr": psnr, "ssim": 0.5, "lpips": 0.2}, "num_gaussians": 100, "steps": job.budget.steps,
                "seconds": {"init": 0.0, "train": 0.0, "total": 0.0}, "curve": []}


def test_a_run_whose_worker_dies_is_rescheduled_and_recorded_once(tmp_path, client):
    from edgs.bench.distributed import DaskRuns

    marks = tmp_path / "marks"
    marks.mkdir()
    store = ResultStore(tmp_path / "results")
    suite = select_configs(SUITES["main"], ["edgs", "3dgs", "mcmc"])
    summary = run_suite(suite, [SceneSpec(name="alpha", path="/nonexistent")], BUDGETS["tiny"], store,
                        DiesOnce(marks, "edgs"), progress=False, runs=DaskRuns(client))
    assert (summary.ran, summary.failed) == (3, 0)
    assert (marks / "alpha-edgs").read_text() == "2"  # the killed attempt and the one that finished
    records = store.records("main")
    assert len(records) == 3 and {r["status"] for r in records} == {"ok"}
    import torch

    assert store.load("main", "alpha", "edgs")["machine"]["torch_threads"] == torch.get_num_threads()


def test_equal_recipes_wait_for_the_running_one_and_are_copied(tmp_path, client):
    """The sweeps suite has three configurations with the default recipe: as in a serial bench, one runs and
    the other two copy its result, even though the cluster could run them at once."""
    from edgs.bench.distributed import DaskRuns

    marks = {name: tmp_path / name / "marks" for name in ("serial", "cluster")}
    outcomes = {}
    for name, runs in (("serial", None), ("cluster", DaskRuns(client))):
        marks[name].mkdir(parents=True)
        store = ResultStore(tmp_path / name / "results")
        summary = run_suite(SUITES["sweeps"], [SceneSpec(name="alpha", path="/nonexistent")], BUDGETS["tiny"], store,
                            DiesOnce(marks[name], victim=""), progress=False, runs=runs)
        outcomes[name] = (summary, {(r["config"], r["status"], r.get("reused_from"), r["metrics"]["psnr"])
                                    for r in store.records("sweeps")})
    assert outcomes["cluster"] == outcomes["serial"]
    summary, records = outcomes["serial"]
    assert summary.reused == 2 and sum(1 for r in records if r[2]) == 2
    assert sorted(p.name for p in marks["cluster"].iterdir()) == sorted(p.name for p in marks["serial"].iterdir())


def test_runs_on_workers_train_on_the_serial_thread_count(generated_scene_dir, tmp_path, client):
    """With more than 32768 Gaussians torch splits a reduction over them by thread, so a run's last digits
    depend on its thread count (the generated scene at 1000 steps: EDGS 18.545626765618422 dB on 2 threads,
    18.54460928997058 on 1): a run on a worker (1 thread from Dask's nanny) must train on a serial bench's."""
    import dataclasses

    from edgs.bench.distributed import DaskRuns
    from edgs.bench.trainer_runner import TrainerRunner

    budget = dataclasses.replace(BUDGETS["tiny"], steps=20, eval_every=20, num_refs=12, matches_per_ref=4000)
    scene = SceneSpec(name="generated", path=str(generated_scene_dir.root / "colmap"))
    suite = select_configs(SUITES["main"], ["edgs"])
    psnr = {}
    for name, runs in (("serial", None), ("cluster", DaskRuns(client))):
        store = ResultStore(tmp_path / name)
        run_suite(suite, [scene], budget, store, TrainerRunner(), progress=False, runs=runs)
        record = store.load("main", "generated", "edgs")
        assert record["status"] == "ok" and record["num_init_gaussians"] > 32768
        psnr[name] = (record["metrics"]["psnr"], record["machine"]["torch_threads"])
    assert psnr["cluster"] == psnr["serial"]
