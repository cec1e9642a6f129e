"""Standard 3DGS .ply files (the Inria layout that gsplat, SuperSplat and viewers read).

Properties per vertex: x y z nx ny nz f_dc_0..2 f_rest_0..(3*(K-1)-1) opacity scale_0..2 rot_0..3,
with logit opacity, log scales, wxyz quaternions and f_rest stored channel-major
(all red coefficients, then green, then blue).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from edgs.gaussians import Gaussians
from edgs.io.files import atomic_path


def write_ply(path: str | Path, gaussians: Gaussians) -> None:
    """Write a binary little-endian .ply of float32 properties, atomically (edgs.io.files)."""
    g = gaussians.detach().to("cpu")
    n = len(g)
    k = g.shN.shape[1]
    f_rest = g.shN.permute(0, 2, 1).reshape(n, 3 * k).numpy()
    columns = [("x", g.means[:, 0]), ("y", g.means[:, 1]), ("z", g.means[:, 2])]
    columns += [(name, torch.zeros(n)) for name in ("nx", "ny", "nz")]
    columns += [(f"f_dc_{i}", g.sh0[:, 0, i]) for i in range(3)]
    columns += [(f"f_rest_{i}", torch.from_numpy(f_rest[:, i])) for i in range(3 * k)]
    columns += [("opacity", g.opacity_logits)]
    columns += [(f"scale_{i}", g.log_scales[:, i]) for i in range(3)]
    columns += [(f"rot_{i}", g.quats[:, i]) for i in range(4)]
    data = np.empty(n, dtype=[(name, "f4") for name, _ in columns])
    for name, values in columns:
        data[name] = np.asarray(values, dtype=np.float32)
    with atomic_path(path) as tmp:
        PlyData([PlyElement.describe(data, "vertex")], text=False).write(str(tmp))


def read_ply(path: str | Path) -> Gaussians:
    """Read a 3DGS .ply. Raises ValueError naming the file when it is not one."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        vertex = PlyData.read(str(path))["vertex"]
    except Exception as exc:  # plyfile raises several types
        raise ValueError(f"{path}: not a readable .ply file ({exc})") from exc
    names = set(vertex.data.dtype.names)
    required = {"x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "rot_0"}
    missing = sorted(required - names)
    if missing:
        raise ValueError(f"{path}: not a 3DGS .ply (missing properties {', '.join(missing)})")

    def cols(*keys: str) -> torch.Tensor:
        return torch.from_numpy(np.stack([np.asarray(vertex[k], dtype=np.float32) for k in keys], axis=1))

    n = len(vertex.data)
    rest = sorted((k for k in names if k.startswith("f_rest_")), key=lambda s: int(s.split("_")[-1]))
    k = len(rest) // 3
    shN = cols(*rest).reshape(n, 3, k).permute(0, 2, 1).contiguous() if k else torch.zeros(n, 0, 3)
    return Gaussians(
        means=cols("x", "y", "z"),
        quats=cols("rot_0", "rot_1", "rot_2", "rot_3"),
        log_scales=cols("scale_0", "scale_1", "scale_2"),
        opacity_logits=cols("opacity")[:, 0].contiguous(),
        sh0=cols("f_dc_0", "f_dc_1", "f_dc_2")[:, None, :].contiguous(),
        shN=shN,
    )
