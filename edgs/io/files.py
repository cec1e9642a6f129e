"""Atomic output: every file and folder edgs writes appears whole or not at all.

A write goes to a hidden temporary name next to the target (same folder, so the rename is atomic on
every POSIX file system; same suffix, so writers that pick a format from the name still work) and is
renamed onto the target only when it finished; a failure removes the temporary and leaves any earlier
target untouched.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

__all__ = ["temporary_name", "atomic_path", "atomic_folder", "write_text", "write_bytes", "write_json",
           "write_image", "save_figure", "json_default"]


def temporary_name(path: str | Path) -> Path:
    """The hidden temporary name for `path`: `.NAME.tmp-PID.SUFFIX` in the same folder."""
    path = Path(path)
    return path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yields a temporary path to write; it is renamed onto `path` when the block ends without error and
    removed when it raises. The parent folder is created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_folder(path: str | Path, may_replace: Callable[[Path], bool] | None = None) -> Iterator[Path]:
    """Yields an empty staging folder that replaces the folder `path` when the block ends without error.

    An existing `path` is replaced only when it is empty or `may_replace(path)` says so (so user data is
    never deleted); otherwise FileExistsError is raised before anything is written. The old folder is
    removed after the new one is in place."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise FileExistsError(f"{path}: exists and is not a folder")
        if any(path.iterdir()) and not (may_replace is not None and may_replace(path)):
            raise FileExistsError(f"{path}: folder exists and holds other files")
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if path.exists():
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.replace(path, old)
        os.replace(stage, path)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(stage, path)


def write_text(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def json_default(value):
    """json.dumps `default` for numpy scalars and arrays, paths and tensors."""
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):  # torch tensors
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_json(path: str | Path, data, indent: int = 2) -> Path:
    return write_text(path, json.dumps(data, indent=indent, default=json_default) + "\n")


def write_image(path: str | Path, image_uint8: np.ndarray) -> Path:
    """An 8-bit image (H, W) or (H, W, 3|4); the format follows the suffix (.png, .jpg)."""
    import imageio.v3 as iio

    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.asarray(image_uint8))
    return Path(path)


def save_figure(fig, path: str | Path, close: bool = True, **savefig_kwargs) -> Path:
    """A matplotlib figure; closed afterwards unless close=False."""
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, **savefig_kwargs)
    finally:
        if close:
            import matplotlib.pyplot as plt

            plt.close(fig)
    return Path(path)
