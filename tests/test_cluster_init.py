"""The init on a Dask cluster (issue 15): a local 2-worker cluster gives the serial init bit for bit, also
when a worker process is killed while references are in flight; the per-reference random streams make a
reference's samples independent of the others."""
from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

pytest.importorskip("distributed")

from edgs.cli import main
from edgs.init.reference import reference_rng
from edgs.init.tasks import MatchPlan

pytestmark = pytest.mark.slow

SMALL = dict(num_references=4, num_neighbours=2, samples_per_reference=300)
SMALL_ARGS = ["--refs", "4", "--neighbours", "2", "--samples", "300", "--quality-views", "2", "--quiet"]


@pytest.fixture(scope="module")
def serial_cli(generated_scene_dir, tmp_path_factory):
    """`edgs init` of the generated scene in this process: its output folder."""
    out = tmp_path_factory.mktemp("serial_init")
    assert main(["init", str(generated_scene_dir.root / "colmap"), "--out", str(out), *SMALL_ARGS]) == 0
    return out


def test_two_local_workers_give_the_serial_init_bit_for_bit(generated_scene_dir, serial_cli, tmp_path):
    out = tmp_path / "two_workers"
    assert main(["init", str(generated_scene_dir.root / "colmap"), "--out", str(out), "--workers", "2",
                 *SMALL_ARGS]) == 0
    assert (out / "init.ply").read_bytes() == (serial_cli / "init.ply").read_bytes()
    serial, cluster = (json.loads((d / "init.json").read_text()) for d in (serial_cli, out))
    assert cluster["step0_train"] == serial["step0_train"]
    assert cluster["info"]["per_reference"] == serial["info"]["per_reference"]
    assert cluster["info"]["pairs_matched"] == serial["info"]["pairs_matched"]
    assert cluster["config"]["workers"] == 2 and serial["config"]["workers"] == 0
    ran_on = cluster["info"]["ran_on"]
    assert ran_on["executor"] == "dask" and ran_on["workers"] == 2 and ran_on["local"]
    assert serial["info"]["ran_on"] == {"executor": "serial"}


def _kill_a_worker_in_flight(client, killed: list, stop: threading.Event) -> None:
    """Once a match has finished, SIGKILL the worker process that runs an init task (not its nanny)."""
    pids = client.run(os.getpid)
    while not stop.is_set():
        busy = {w: keys for w, keys in client.processing().items() if any("edgs-init" in str(k) for k in keys)}
        done = any("edgs-init-match" in str(k) for k in client.who_has())
        if busy and done:
            worker = sorted(busy)[0]
            os.kill(pids[worker], signal.SIGKILL)
            killed.append((worker, busy[worker]))
            return
        time.sleep(0.02)


def test_a_worker_killed_mid_run_changes_nothing(generated_scene_dir, serial_cli, tmp_path):
    """`edgs init --cluster ADDRESS` on a 2-worker LocalCluster, one worker process killed mid-run (its nanny
    starts a new one): its tasks are rescheduled, its matches recomputed, the init is the same."""
    from distributed import Client

    from edgs.cluster import kept_environment, local_cluster

    out = tmp_path / "killed"
    # kept_environment: the nanny that restarts the killed worker would leave OMP_NUM_THREADS=1 in this process
    with kept_environment(), local_cluster(2) as cluster, Client(cluster) as client:
        killed, stop = [], threading.Event()
        killer = threading.Thread(target=_kill_a_worker_in_flight, args=(client, killed, stop), daemon=True)
        killer.start()
        try:
            assert main(["init", str(generated_scene_dir.root / "colmap"), "--out", str(out),
                         "--cluster", cluster.scheduler_address, *SMALL_ARGS]) == 0
        finally:
            stop.set()
            killer.join(timeout=10)
    assert killed, "no init task was seen in flight: nothing was killed"
    assert (out / "init.ply").read_bytes() == (serial_cli / "init.ply").read_bytes()
    summary = json.loads((out / "init.json").read_text())
    assert summary["info"]["ran_on"]["local"] is False and summary["config"]["cluster"] == cluster.scheduler_address


def test_match_plan_matches_each_pair_once_and_hands_out_reverses():
    plan = MatchPlan([3, 5, 9], {3: [5, 7], 5: [3, 9], 9: [5, 3]})
    assert plan.pairs() == [(3, 5), (3, 7), (5, 9), (9, 3)]
    assert plan.sources(5) == [((3, 5), 1), ((5, 9), 0)]
    assert plan.sources(9) == [((5, 9), 1), ((9, 3), 0)]  # 3 is earlier but has no 9 among its neighbours
    assert plan.uses() == {(3, 5): 2, (3, 7): 1, (5, 9): 2, (9, 3): 1}


def test_reference_streams_depend_on_the_view_index_only():
    a = reference_rng(0, 7).random(4)
    assert np.array_equal(a, reference_rng(0, 7).random(4))
    assert not np.array_equal(a, reference_rng(0, 8).random(4))
    assert not np.array_equal(a, reference_rng(1, 7).random(4))
    assert np.array_equal(a, np.random.default_rng(np.random.SeedSequence(0).spawn(8)[7]).random(4))


def test_a_local_cluster_leaves_this_process_environment_as_it_was(generated_scene_dir, tmp_path):
    """Dask's nannies write OMP_NUM_THREADS=1 (and more) into the environment of the process that starts
    them; `edgs init --workers` must not leave it there for what runs after it (a torch imported later, a
    child process: their thread counts change results and peaks)."""
    before = dict(os.environ)
    assert main(["init", str(generated_scene_dir.root / "colmap"), "--out", str(tmp_path), "--workers", "1",
                 "--refs", "2", "--samples", "100", "--quality-views", "1", "--quiet"]) == 0
    assert dict(os.environ) == before


def test_train_init_workers_gives_the_serial_init(generated_scene_dir, tmp_path):
    """`edgs train --init-workers 2` runs its EDGS init on a 2-worker local cluster and trains from the very
    Gaussians of the serial init: the same model after 2 steps, byte for byte, and the cluster recorded."""
    scene = str(generated_scene_dir.root / "colmap")
    common = ["--init", "edgs", "--init-refs", "4", "--init-samples", "300", "--steps", "2", "--eval-every", "0",
              "--checkpoint-every", "0", "--quiet"]
    runs = {"serial": [], "workers": ["--init-workers", "2"]}
    for name, flags in runs.items():
        assert main(["train", scene, "--out", str(tmp_path / name), *common, *flags]) == 0
    serial, cluster = tmp_path / "serial", tmp_path / "workers"
    assert (cluster / "point_cloud.ply").read_bytes() == (serial / "point_cloud.ply").read_bytes()
    m_serial, m_cluster = (json.loads((d / "metrics.json").read_text()) for d in (serial, cluster))
    assert m_cluster["initial_gaussians"] == m_serial["initial_gaussians"] > 0
    assert m_cluster["init_quality"]["step0_train"] == m_serial["init_quality"]["step0_train"]
    assert m_serial["init_quality"]["ran_on"] == {"executor": "serial"}
    ran_on = m_cluster["init_quality"]["ran_on"]
    assert ran_on["executor"] == "dask" and ran_on["workers"] == 2 and ran_on["local"]
    from edgs.train.config import load_config

    assert load_config(cluster / "config.yaml").init.edgs["workers"] == 2  # what --resume runs it with again
    assert "workers" not in load_config(serial / "config.yaml").init.edgs
