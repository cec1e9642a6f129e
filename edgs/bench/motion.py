"""How far Gaussians move during training (paper Sec. 4.5, Fig. colorcoor_adjustment).

For a Gaussian g_i with colour g^c and position g^x at step t:
    displacement      = || g(0) - g(T) ||_2
    trajectory length = sum_t || g(t) - g(t+1) ||_2
for colour and position separately.

`MotionTracker` follows a fixed random subset of the initial Gaussians through training from
snapshots (every `every` steps; a coarser period shortens the measured trajectory).
Identity across a change in the number of Gaussians relies on what the trainer's strategies
do: pruning keeps the survivors in order, densification appends new Gaussians at the end
(gsplat ops, edgs.train.strategies). Survivors are found by an order-preserving alignment
of the previous and the new state (two pointers; a pair matches when it moved less than
`align_tolerance`). A tracked Gaussian that did not survive but has an appended Gaussian
within `lost_distance` of its last state (a split or clone child) is followed to that
child, as the paper follows children back to their parents; otherwise it was pruned and is
dropped: only Gaussians with a descendant in the final set are measured.
"""
from __future__ import annotations

import numpy as np
import torch

from edgs.gaussians import sh0_to_rgb


class MotionTracker:
    """Accumulates displacement and trajectory length for a subset of Gaussians.

    Args:
        subset: how many initial Gaussians to follow (all if fewer exist).
        every: take a snapshot every this many steps (step 0 and the last step always count
            when `update` is called for them).
        lost_distance: how far a split/clone child may be from its parent (units of the means).
        align_tolerance: how far a surviving Gaussian may move between two snapshots
            (distance in (position, color_weight * RGB) space).
        color_weight: weight of the RGB distance against the position distance.
        seed: picks the subset.
    """

    def __init__(self, subset: int = 2000, every: int = 1, lost_distance: float = 0.05,
                 align_tolerance: float = 0.01, color_weight: float = 0.1, seed: int = 0) -> None:
        self.subset = int(subset)
        self.every = max(1, int(every))
        self.lost_distance = float(lost_distance)
        self.color_weight = float(color_weight)
        self.align_tolerance = float(align_tolerance)
        self.seed = int(seed)
        self.started = False
        self.snapshots = 0
        self.reidentifications = 0

    # -- recording --------------------------------------------------------------
    def start(self, means: torch.Tensor | np.ndarray, colors: torch.Tensor | np.ndarray) -> None:
        """Initial state: means (N, 3), colours (N, 3) RGB."""
        means, colors = _np(means), _np(colors)
        n = means.shape[0]
        rng = np.random.default_rng(self.seed)
        k = min(self.subset, n)
        self.index = np.sort(rng.choice(n, size=k, replace=False)) if k < n else np.arange(n)
        self.first_pos = means[self.index].copy()
        self.first_col = colors[self.index].copy()
        self.last_pos, self.last_col = self.first_pos.copy(), self.first_col.copy()
        self.path_pos = np.zeros(k)
        self.path_col = np.zeros(k)
        self.alive = np.ones(k, dtype=bool)
        self.count = n
        self.prev_pos, self.prev_col = means, colors
        self.started = True
        self.snapshots = 1

    def update(self, step: int, means, colors, force: bool = False) -> None:
        """Record the state after `step` (ignored between snapshot periods unless `force`)."""
        if not self.started:
            self.start(means, colors)
            return
        if not force and step % self.every != 0:
            return
        means, colors = _np(means), _np(colors)
        if means.shape[0] != self.count:
            self._reidentify(means, colors)
            self.count = means.shape[0]
        live = self.alive
        pos = means[self.index[live]]
        col = colors[self.index[live]]
        self.path_pos[live] += np.linalg.norm(pos - self.last_pos[live], axis=1)
        self.path_col[live] += np.linalg.norm(col - self.last_col[live], axis=1)
        self.last_pos[live], self.last_col[live] = pos, col
        self.prev_pos, self.prev_col = means, colors
        self.snapshots += 1

    def update_gaussians(self, step: int, gaussians, force: bool = False) -> None:
        """`update` from an object with .means (N, 3) and .sh0 (N, 1, 3)."""
        with torch.no_grad():
            means = gaussians.means.detach()
            colors = sh0_to_rgb(gaussians.sh0.detach().reshape(-1, 3))
        self.update(step, means, colors, force=force)

    def _reidentify(self, means: np.ndarray, colors: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        self.reidentifications += 1
        w = self.color_weight
        old = np.concatenate([self.prev_pos, w * self.prev_col], axis=1)
        new = np.concatenate([means, w * colors], axis=1)
        mapping, tail = align_in_order(old, new, self.align_tolerance)
        live = np.flatnonzero(self.alive)
        mapped = mapping[self.index[live]]
        found = mapped >= 0
        self.index[live[found]] = mapped[found]
        orphans = live[~found]
        if orphans.size:
            if tail < len(new):
                dist, nearest = cKDTree(new[tail:, :3]).query(self.last_pos[orphans], k=1)
                child = dist <= self.lost_distance
                self.index[orphans[child]] = tail + nearest[child]
                self.alive[orphans[~child]] = False
            else:
                self.alive[orphans] = False

    # -- results ----------------------------------------------------------------
    def result(self) -> dict:
        """Per-Gaussian values for the Gaussians still alive (lists, JSON-ready) and summaries."""
        live = self.alive
        values = {
            "displacement_position": np.linalg.norm(self.last_pos[live] - self.first_pos[live], axis=1),
            "displacement_color": np.linalg.norm(self.last_col[live] - self.first_col[live], axis=1),
            "trajectory_position": self.path_pos[live],
            "trajectory_color": self.path_col[live],
        }
        out = {
            "tracked": int(live.size),
            "alive": int(live.sum()),
            "snapshots": int(self.snapshots),
            "every": self.every,
            "reidentifications": int(self.reidentifications),
            "values": {k: [float(x) for x in v] for k, v in values.items()},
            "median": {k: float(np.median(v)) if v.size else None for k, v in values.items()},
            "mean": {k: float(np.mean(v)) if v.size else None for k, v in values.items()},
        }
        return out


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def align_in_order(old: np.ndarray, new: np.ndarray, tolerance: float) -> tuple[np.ndarray, int]:
    """Order-preserving alignment of two states (rows = Gaussians, columns = features).

    Returns (mapping, tail): mapping[i] = index in `new` of old row i, or -1 if it was
    removed; tail = first index of `new` after the last aligned row (the appended ones).
    """
    return _align(np.ascontiguousarray(old, dtype=np.float64), np.ascontiguousarray(new, dtype=np.float64),
                  float(tolerance) ** 2)


def _align_python(old, new, tol2):
    mapping = np.full(old.shape[0], -1, dtype=np.int64)
    i = j = 0
    last = -1
    while i < old.shape[0] and j < new.shape[0]:
        d2 = 0.0
        for k in range(old.shape[1]):
            diff = old[i, k] - new[j, k]
            d2 += diff * diff
        if d2 <= tol2:
            mapping[i] = j
            last = j
            j += 1
        i += 1
    return mapping, last + 1


try:
    from numba import njit

    _align = njit(cache=True)(_align_python)
except ImportError:  # numba is a dependency; keep working without it, slowly
    _align = _align_python
