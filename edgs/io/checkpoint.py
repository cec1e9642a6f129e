"""Training checkpoints: parameters, optimiser and strategy state, RNG states, progress.

A checkpoint is one `torch.save` file written atomically (edgs.io.files: temporary name, fsync,
rename), so an interrupted write never replaces the last good checkpoint.
"""
from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from edgs.errors import EdgsError
from edgs.io.files import atomic_path

CHECKPOINT_VERSION = 1


def rng_state() -> dict[str, Any]:
    """torch (CPU and, if present, CUDA), numpy global and python `random` states."""
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write `payload` (tensors, dicts, numbers) to `path` atomically; returns the path."""
    path = Path(path)
    data = dict(payload, checkpoint_version=CHECKPOINT_VERSION)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        torch.save(data, fh)
        fh.flush()
        os.fsync(fh.fileno())  # on disk before the rename makes it the checkpoint
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by `save_checkpoint`; EdgsError naming the file when unusable."""
    path = Path(path)
    if not path.is_file():
        raise EdgsError(f"{path}: checkpoint not found")
    try:
        data = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # truncated / foreign file
        raise EdgsError(f"{path}: not a readable checkpoint ({exc})") from exc
    if not isinstance(data, dict) or data.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise EdgsError(f"{path}: not an edgs checkpoint (version {getattr(data, 'get', lambda k: None)('checkpoint_version')})")
    return data


def latest_checkpoint(directory: str | Path) -> Path | None:
    """The newest `ckpt_*.pt` in `directory` (by step in the name), or None."""
    directory = Path(directory)
    found = []
    for p in directory.glob("ckpt_*.pt"):
        try:
            found.append((int(p.stem.split("_")[1]), p))
        except (IndexError, ValueError):
            continue
    return max(found)[1] if found else None
