""".ply and checkpoint files: lossless round trips, and writes that leave no temporary and never replace a good
file with a broken one."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from edgs.gaussians import Gaussians
from edgs.io.checkpoint import load_checkpoint, save_checkpoint
from edgs.io.ply import read_ply, write_ply


def random_gaussians(n=50, rest=15, seed=0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians(means=torch.randn(n, 3, generator=g), quats=torch.randn(n, 4, generator=g),
                     log_scales=torch.randn(n, 3, generator=g) - 3, opacity_logits=torch.randn(n, generator=g),
                     sh0=torch.randn(n, 1, 3, generator=g), shN=torch.randn(n, rest, 3, generator=g))


def hidden_or_temporary(folder) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name.startswith(".") or ".tmp" in p.name]


@pytest.mark.parametrize("rest", [15, 0])
def test_ply_round_trip_is_exact_in_float32(tmp_path, rest):
    gaussians = random_gaussians(rest=rest)
    write_ply(tmp_path / "sub" / "point_cloud.ply", gaussians)  # the folder is created
    back = read_ply(tmp_path / "sub" / "point_cloud.ply")
    for field in ("means", "quats", "log_scales", "opacity_logits", "sh0", "shN"):
        assert torch.equal(getattr(back, field), getattr(gaussians, field)), field
    assert hidden_or_temporary(tmp_path / "sub") == []


def test_ply_f_rest_is_channel_major(tmp_path):
    """f_rest_i holds all red coefficients, then green, then blue (the Inria layout)."""
    from plyfile import PlyData

    gaussians = random_gaussians(n=3, rest=3)
    write_ply(tmp_path / "a.ply", gaussians)
    vertex = PlyData.read(str(tmp_path / "a.ply"))["vertex"]
    f_rest = np.stack([np.asarray(vertex[f"f_rest_{i}"]) for i in range(9)], axis=1)
    np.testing.assert_array_equal(f_rest[:, :3], gaussians.shN[:, :, 0].numpy())  # red of bands 1..3
    np.testing.assert_array_equal(f_rest[:, 6:], gaussians.shN[:, :, 2].numpy())


def test_a_failed_write_keeps_the_earlier_ply(tmp_path, monkeypatch):
    import plyfile

    path = tmp_path / "point_cloud.ply"
    write_ply(path, random_gaussians(seed=1))
    before = path.read_bytes()

    def broken_write(self, target):
        with open(target, "wb") as fh:
            fh.write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(plyfile.PlyData, "write", broken_write)
    with pytest.raises(OSError, match="disk full"):
        write_ply(path, random_gaussians(seed=2))
    assert path.read_bytes() == before and hidden_or_temporary(tmp_path) == []


def test_checkpoint_round_trip_and_failed_write(tmp_path, monkeypatch):
    payload = {"step": 7, "params": {"means": torch.randn(4, 3)}, "rng": np.random.get_state(), "note": [1, 2.5]}
    path = save_checkpoint(tmp_path / "ckpt_7.pt", payload)
    data = load_checkpoint(path)
    assert data["step"] == 7 and data["note"] == [1, 2.5] and data["checkpoint_version"] == 1
    assert torch.equal(data["params"]["means"], payload["params"]["means"])
    before = path.read_bytes()

    def broken_save(obj, fh):
        fh.write(b"partial")
        raise RuntimeError("interrupted")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(RuntimeError, match="interrupted"):
        save_checkpoint(path, {"step": 8})
    assert path.read_bytes() == before and hidden_or_temporary(tmp_path) == []
