"""edgs.io.files: a write either lands whole under its name or leaves the target as it was."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from edgs.io.files import atomic_folder, atomic_path, write_image, write_json, write_text


def _leftovers(folder: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "metrics.json"
    write_json(target, {"psnr": np.float32(25.5), "steps": np.int64(3), "views": np.arange(2)})
    assert json.loads(target.read_text()) == {"psnr": 25.5, "steps": 3, "views": [0, 1]}
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.parent == target.parent and tmp.suffix == ".json" and tmp.name.startswith(".")
            tmp.write_text('{"psnr": ')  # half a file
            raise RuntimeError("crash mid-write")
    assert json.loads(target.read_text())["psnr"] == 25.5
    assert _leftovers(tmp_path, {"metrics.json"}) == []


def test_images_keep_their_format_from_the_suffix(tmp_path):
    import imageio.v3 as iio

    image = (np.arange(12 * 10 * 3) % 256).astype(np.uint8).reshape(12, 10, 3)
    path = write_image(tmp_path / "sub" / "view.png", image)
    np.testing.assert_array_equal(iio.imread(path), image)
    write_text(tmp_path / "sub" / "note.txt", "x")
    assert _leftovers(tmp_path / "sub", {"view.png", "note.txt"}) == []


def test_a_folder_is_replaced_whole_and_user_folders_are_never_deleted(tmp_path):
    out = tmp_path / "scene"
    with atomic_folder(out) as stage:
        (stage / "a.txt").write_text("1")
    assert (out / "a.txt").read_text() == "1"
    with pytest.raises(ValueError):
        with atomic_folder(out, may_replace=lambda p: True) as stage:
            (stage / "b.txt").write_text("2")
            raise ValueError("crash")
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"]  # the old folder, untouched
    with pytest.raises(FileExistsError):
        with atomic_folder(out):  # not empty and not ours to replace
            pass
    with atomic_folder(out, may_replace=lambda p: (p / "a.txt").exists()) as stage:
        (stage / "c.txt").write_text("3")
    assert sorted(p.name for p in out.iterdir()) == ["c.txt"]
    assert _leftovers(tmp_path, {"scene"}) == []
