"""The shared names the trainer used to hold, in their own homes: the device choice, the render background,
quaternion rotations, the run folder (metrics.json layout), the training state; and who may import the
trainer."""
from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from edgs.errors import EdgsError

PACKAGE = Path(__file__).resolve().parents[1] / "edgs"


def test_pick_device():
    from edgs.device import pick_device

    assert pick_device("cpu") == torch.device("cpu")
    assert pick_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert pick_device("") == pick_device("auto")
    if not torch.cuda.is_available():
        with pytest.raises(EdgsError, match="CUDA is not available"):
            pick_device("cuda:0")


def test_resolve_background():
    from edgs.scene.scene import Scene, resolve_background

    blender = Scene(cameras=[], train_ids=[], test_ids=[], format="blender", background=np.array([1.0, 1.0, 1.0]))
    colmap = Scene(cameras=[], train_ids=[], test_ids=[], format="colmap", background=np.array([0.2, 0.3, 0.4]))
    assert resolve_background("auto", blender).tolist() == [1.0, 1.0, 1.0]
    assert resolve_background("auto", colmap).tolist() == [0.0, 0.0, 0.0]
    assert resolve_background("", colmap).tolist() == [0.0, 0.0, 0.0]
    assert np.allclose(resolve_background("scene", colmap), [0.2, 0.3, 0.4])
    assert resolve_background(" White ", colmap).tolist() == [1.0, 1.0, 1.0]
    rgb = resolve_background("0.5,0.25,1", colmap)
    assert rgb.dtype == np.float32 and rgb.tolist() == [0.5, 0.25, 1.0]
    for bad in ("grey", "1,2,3", "0.5,0.5"):
        with pytest.raises(EdgsError, match="expected auto, scene, black, white or r,g,b"):
            resolve_background(bad, colmap)


def test_quat_to_rotmat_is_a_rotation_of_the_normalised_quaternion():
    from scipy.spatial.transform import Rotation

    from edgs.rotations import quat_to_rotmat

    q = torch.randn(64, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 3
    R = quat_to_rotmat(q)
    assert R.shape == (64, 3, 3) and R.dtype == torch.float64
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(64, 3, 3), atol=1e-12)
    wxyz = q.numpy()
    expected = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).as_matrix()  # scipy: xyzw
    assert np.allclose(R.numpy(), expected, atol=1e-12)
    assert torch.allclose(quat_to_rotmat(q * 7.0), R, atol=1e-12)  # any norm


def test_viewer_and_strategies_share_the_rotation():
    import edgs.app.viewer as viewer
    import edgs.train.strategies as strategies
    from edgs.rotations import quat_to_rotmat

    assert viewer.quat_to_rotmat is quat_to_rotmat and strategies.quat_to_rotmat is quat_to_rotmat


def test_metrics_layout_and_old_keys(tmp_path):
    from edgs.io import run_folder

    assert run_folder.read_metrics(tmp_path) == {}
    # a run folder evaluated by an older `edgs eval`: both key sets, the eval's values are the newer ones
    old = {"test": {"psnr": 20.0}, "num_test_views": 3, "num_views": 4, "reason": "scene has no test views"}
    (tmp_path / "metrics.json").write_text(json.dumps(old))
    metrics = run_folder.read_metrics(tmp_path)
    assert metrics == {"test": {"psnr": 20.0}, "num_test_views": 4, "test_reason": "scene has no test views"}
    run_folder.write_metrics(tmp_path, {"psnr": np.float32(1.5)})
    assert json.loads((tmp_path / "metrics.json").read_text()) == {"psnr": 1.5}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_run_folder_errors(tmp_path):
    from edgs.io import run_folder

    with pytest.raises(EdgsError, match="not a run folder"):
        run_folder.read_run_config(tmp_path)
    with pytest.raises(EdgsError, match="did not finish"):
        run_folder.read_run_gaussians(tmp_path)
    with pytest.raises(EdgsError, match="no scene given"):
        from edgs.train.config import TrainConfig

        run_folder.load_world_scene(TrainConfig())


def test_checkpoint_payload_keeps_its_keys_and_round_trips():
    """Checkpoints written before TrainState existed have these keys; they must still resume."""
    from edgs.train.config import OptimConfig
    from edgs.train.state import TrainState, build_optimizers

    params = torch.nn.ParameterDict({k: torch.nn.Parameter(torch.randn(5, *s)) for k, s in
                                     {"means": (3,), "quats": (4,), "scales": (3,), "opacities": (), "sh0": (1, 3),
                                      "shN": (15, 3)}.items()})
    state = TrainState(params=params, optimizers=build_optimizers(params, OptimConfig(), 2.0), strategy_state={"x": 1},
                       order_rng=np.random.default_rng(3), step=7, history=[{"step": 5}], loss_sum=1.5, loss_count=2)
    state.next_view(4)
    payload = state.payload({"steps": 9})
    assert set(payload) == {"step", "config", "params", "optimizers", "strategy_state", "rng", "order_rng",
                            "epoch_order", "train_seconds", "init_seconds", "initial_count", "history",
                            "loss_accumulator", "init_info"}
    back = TrainState.from_payload(payload, "cpu", OptimConfig(), 2.0)
    assert back.step == 7 and back.epoch_order == state.epoch_order and (back.loss_sum, back.loss_count) == (1.5, 2)
    assert all(torch.equal(back.params[k], params[k]) for k in params)
    assert back.next_view(4) == state.next_view(4)
    assert back.optimizers["means"].param_groups[0]["lr"] == pytest.approx(OptimConfig().means_lr * 2.0)


def _imports(path: Path) -> set[str]:
    """Modules `path` imports (module level and inside functions), absolute names."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_only_the_run_pipelines_import_the_trainer():
    allowed = {"train/commands.py", "train/trainer.py", "bench/trainer_runner.py", "app/run.py"}
    offenders = [str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")
                 if str(p.relative_to(PACKAGE)) not in allowed and "edgs.train.trainer" in _imports(p)]
    assert not offenders, offenders


def test_memory_guard_counts_gaussians_given_to_the_trainer():
    from edgs import memory
    from edgs.train.config import TrainConfig, merge

    assert memory.training_gaussians(TrainConfig(), None, initial_count=123) == (123, "fewer initial Gaussians")
    mcmc = merge(TrainConfig(), {"strategy": {"name": "mcmc", "mcmc": {"cap_max": 500}}})
    assert memory.training_gaussians(mcmc, None, initial_count=123)[0] == 500


def test_evaluation_of_a_scene_without_test_views_reports_it_with_the_usual_keys():
    from edgs.eval.protocol import evaluate_views

    result = evaluate_views({}, [], [], 0, (0.0, 0.0, 0.0), None)
    assert result["num_test_views"] == 0 and result["test_reason"] == "scene has no test views"
    assert result["seconds"] == 0.0  # evaluate_run_dir reads it (it raised KeyError before)
