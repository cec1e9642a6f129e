"""The Gaussian parameter set shared by init, training, io and rendering."""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

SH_C0 = 0.28209479177387814  # Y_0^0


def num_sh_bases(degree: int) -> int:
    return (degree + 1) ** 2


def rgb_to_sh0(rgb: torch.Tensor) -> torch.Tensor:
    """Colour in [0, 1] to the DC coefficient (colour = SH_C0 * c + 0.5)."""
    return (rgb - 0.5) / SH_C0


def sh0_to_rgb(sh0: torch.Tensor) -> torch.Tensor:
    return sh0 * SH_C0 + 0.5


def knn_scales(points, k: int = 3):
    """The 3DGS initial scale of (N, 3) float points: (N,) numpy RMS distance to the k nearest
    other points, floored at 1e-7 of the cloud's extent so duplicates keep a positive scale
    (0.01 for a single point)."""
    import numpy as np
    from scipy.spatial import cKDTree

    points = np.asarray(points)
    if len(points) < 2:
        return np.full(len(points), 0.01)
    k = min(k, len(points) - 1)
    dist, _ = cKDTree(points).query(points, k=k + 1, workers=-1)
    rms = np.sqrt((dist[:, 1:] ** 2).mean(axis=1))
    extent = float(np.ptp(points, axis=0).max())
    return np.maximum(rms, 1e-7 * extent if extent > 0 else 1e-7)


@dataclass
class Gaussians:
    """N Gaussians in the trainer's parametrisation (the 3DGS .ply one).

    Attributes:
        means: (N, 3) world positions.
        quats: (N, 4) rotations, wxyz, not necessarily normalised.
        log_scales: (N, 3) natural log of the per-axis standard deviations (world units).
        opacity_logits: (N,) logit of opacity.
        sh0: (N, 1, 3) DC spherical-harmonics coefficients.
        shN: (N, K - 1, 3) higher coefficients, K = (degree + 1) ** 2 (15 for degree 3).
    """

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh0: torch.Tensor
    shN: torch.Tensor

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def sh_degree(self) -> int:
        return int(round((self.shN.shape[1] + 1) ** 0.5)) - 1

    @property
    def colors(self) -> torch.Tensor:
        """(N, K, 3) all SH coefficients, the layout `rasterize` takes."""
        return torch.cat([self.sh0, self.shN], dim=1)

    def as_dict(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def to(self, device) -> "Gaussians":
        return Gaussians(**{k: v.to(device) for k, v in self.as_dict().items()})

    def detach(self) -> "Gaussians":
        return Gaussians(**{k: v.detach().clone() for k, v in self.as_dict().items()})

    def subset(self, mask: torch.Tensor) -> "Gaussians":
        return Gaussians(**{k: v[mask] for k, v in self.as_dict().items()})

    @staticmethod
    def cat(parts: list["Gaussians"]) -> "Gaussians":
        return Gaussians(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(Gaussians)})

    @staticmethod
    def create(
        means: torch.Tensor,
        rgb: torch.Tensor,
        scales: torch.Tensor,
        opacity: float = 0.5,
        sh_degree: int = 3,
        shN: torch.Tensor | None = None,
    ) -> "Gaussians":
        """Isotropic, axis-aligned Gaussians from positions (N,3), colours (N,3) in [0,1]
        and scales (N,) or (N,3) in world units."""
        n = means.shape[0]
        means = means.float()
        if scales.ndim == 1:
            scales = scales[:, None].expand(n, 3)
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1.0
        k = num_sh_bases(sh_degree) - 1
        if shN is None:
            shN = torch.zeros(n, k, 3)
        return Gaussians(
            means=means.contiguous(),
            quats=quats,
            log_scales=torch.log(scales.float().clamp_min(1e-12)).contiguous(),
            opacity_logits=torch.full((n,), float(torch.logit(torch.tensor(opacity)))),
            sh0=rgb_to_sh0(rgb.float())[:, None, :].contiguous(),
            shN=shN.float().contiguous(),
        )
