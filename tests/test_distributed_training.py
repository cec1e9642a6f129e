"""Data-parallel training under `torchrun --nproc_per_node 2` on the CPU (gloo): after 50 steps the parameters
equal those of one process with the whole batch and the same seed, bit for bit (EDGS schedule; 3DGS with
densification inside the 50 steps; MCMC with its regularisers, relocation, growth and noise inside them), the
ranks stay identical (checked every step), rank 0 alone writes, and the time budget, resume and every
exchange of edgs.train.distributed work across ranks."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

W, H = 64, 48
STEPS = 50
COMMON = ["--init", "sfm", "--steps", str(STEPS), "--batch-size", "2", "--checkpoint-every", "0", "--eval-every", "25",
          "--quiet"]
# 3DGS refines every 10 steps from step 10: densification (and pruning) happens inside the 50 steps
REFINE_3DGS = {"scale_schedule": False, "strategy": {"name": "3dgs", "default": {
    "refine_start_iter": 10, "refine_every": 10, "reset_every": 30}}}
# MCMC relocates and grows every 10 steps from step 10 (and its regularisers and noise act every step)
REFINE_MCMC = {"scale_schedule": False, "strategy": {"name": "mcmc", "mcmc": {
    "refine_start_iter": 10, "refine_every": 10}}}
STRATEGY_CONFIGS = {"3dgs": REFINE_3DGS, "mcmc": REFINE_MCMC}
TIMEOUT = 300  # seconds: a hung rank fails the test instead of the suite

pytestmark = pytest.mark.slow


def _env(**extra) -> dict:
    # one thread per process (torchrun's default), so the single process computes what each rank computes
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "EDGS_DDP_CHECK_EVERY": "1"}
    return {**env, **extra}


def _run(args: list[str], ranks: int = 0, **env) -> subprocess.CompletedProcess:
    """`python -m edgs train ARGS` (ranks 0) or `python -m torch.distributed.run --nproc_per_node RANKS -m edgs
    train ARGS`; fails the test with the output when the command fails."""
    launcher = ["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks)] if ranks else []
    cmd = [sys.executable, *launcher, "-m", "edgs", "train", *args]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT, env=_env(**env))
    assert done.returncode == 0, f"{' '.join(cmd)}\n{done.stdout[-3000:]}\n{done.stderr[-5000:]}"
    return done


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    from edgs.scene.synthetic import write_scene

    root = tmp_path_factory.mktemp("ddp_scene")
    write_scene(root, n_views=12, width=W, height=H, seed=0, formats=("colmap",))
    return root / "colmap"


def _gaussians(run: Path) -> dict[str, torch.Tensor]:
    from edgs.io.ply import read_ply

    return read_ply(run / "point_cloud.ply").as_dict()


def _metrics(run: Path) -> dict:
    return json.loads((run / "metrics.json").read_text())


@pytest.mark.parametrize("strategy", ["edgs", "3dgs", "mcmc"])
def test_two_ranks_equal_one_process_with_the_whole_batch(scene_dir, tmp_path, strategy):
    args = [str(scene_dir), *COMMON]
    if strategy in STRATEGY_CONFIGS:
        config = tmp_path / f"{strategy}.json"
        config.write_text(json.dumps(STRATEGY_CONFIGS[strategy]))
        args += ["--config", str(config)]
    else:
        args += ["--strategy", "edgs"]
    if strategy == "mcmc":
        args += ["--random-background"]  # one random colour per view of the global batch, drawn alike
    ddp = _run([*args, "--out", str(tmp_path / "ddp")], ranks=2)
    _run([*args, "--out", str(tmp_path / "one")])
    together, alone = _gaussians(tmp_path / "ddp"), _gaussians(tmp_path / "one")
    for name, value in alone.items():
        assert together[name].shape == value.shape, name
        gap = float((together[name] - value).abs().max())
        assert torch.equal(together[name], value), (name, gap)
    m_ddp, m_one = _metrics(tmp_path / "ddp"), _metrics(tmp_path / "one")
    assert m_ddp["data_parallel"] == {"processes": 2, "batch_size": 2} and "data_parallel" not in m_one
    assert m_ddp["num_gaussians"] == m_one["num_gaussians"] and m_ddp["steps"] == STEPS
    if strategy == "3dgs":
        assert m_one["num_gaussians"] > 1.3 * m_one["initial_gaussians"]  # densified inside the 50 steps
    if strategy == "mcmc":
        assert m_one["num_gaussians"] > 1.15 * m_one["initial_gaussians"]  # grew by 5 % at 20, 30, 40
    assert m_ddp["test"] == m_one["test"]
    assert ddp.stdout.count("run folder:") == 1  # rank 0 alone prints the summary


def test_ranks_share_the_budget_and_resume_and_rank_zero_writes(scene_dir, tmp_path):
    """MCMC (relocation and noise from the shared RNG streams), random backgrounds and coarse-to-fine under a
    time budget: every rank takes rank 0's plan and the ranks stay identical; then a run interrupted at a
    checkpoint resumes to the very model the uninterrupted run gave."""
    out = tmp_path / "budget"
    mcmc = ["--strategy", "mcmc", "--random-background", "--coarse-to-fine", "0.3", "--no-scale-schedule"]
    _run([str(scene_dir), "--out", str(out), "--init", "sfm", "--batch-size", "2", "--steps", "100000",
          "--time-budget", "10s", "--checkpoint-every", "0", "--quiet", *mcmc], ranks=2)
    plan = _metrics(out)["time_budget"]
    assert plan["limited_by"] == "budget" and _metrics(out)["steps"] in (plan["steps"], plan["stopped_early_at"])
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "convergence.csv", "metrics.json",
                                                     "point_cloud.ply", "psnr_over_time.png", "test"]
    # 30 steps with a checkpoint at 15: the newest checkpoint is step 15; resuming there retrains 15..30
    run = tmp_path / "resume"
    args = [str(scene_dir), "--out", str(run), "--init", "sfm", "--batch-size", "2", "--steps", "30", "--quiet", *mcmc]
    _run([*args, "--checkpoint-every", "15"], ranks=2)
    first = _gaussians(run)
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["ckpt_0000015.pt"]
    resumed = _run([*args, "--resume"], ranks=2)
    assert "resumed from" in resumed.stdout + resumed.stderr
    for name, value in _gaussians(run).items():
        assert torch.equal(value, first[name]), name


def test_every_exchange_between_two_ranks(tmp_path):
    worker = Path(__file__).with_name("_distributed_worker.py")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(worker),
           str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT, env=_env(EDGS_DDP_CHECK_EVERY="0"))
    assert done.returncode == 0, done.stderr[-5000:]
    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    for rank, seen in enumerate(ranks):
        assert seen["rank"] == rank and seen["world_size"] == 2 and seen["active"]
        assert seen["scalars"] == {"loss": 1.5, "mse": 2.0}
        assert seen["grads"] == [1.5] and seen["shN_grad_none"]  # (1 + 2) / 2 everywhere
        assert seen["sums"] == [3.0, 6.0] and seen["maxima"] == [1.0, 5.0]
        assert seen["broadcast"] == {"from": 0} and seen["any_of"] == [True, False]
        assert seen["share"] == [[0, 1, 2], [3, 4, 5]][rank]
        assert seen["state_step"] == 3
        assert "diverged at step 4: opacities differ between ranks" in seen["diverged"]
    for key in ("state_means", "next_views", "torch_draw", "numpy_draw"):  # rank 0's state and random streams
        assert ranks[0][key] == ranks[1][key], key
