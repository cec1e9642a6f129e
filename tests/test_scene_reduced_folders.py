"""Scenes shared with only downscaled image folders (images_2/, images_4/, no images/).

Without a data factor the loader takes the images_N/ with the largest images, scales the intrinsics from
the real size of its files and says so; checked against the analytic cameras of the generated scene.
"""
import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from edgs.errors import SceneError
from edgs.scene import load_scene


def _reduce(root: Path, sizes: dict[int, tuple[int, int]]) -> None:
    """Write images_N/ (N -> (w, h)) from root/images/ by area filtering, then remove images/."""
    for factor, size in sizes.items():
        (root / f"images_{factor}").mkdir()
        for path in sorted((root / "images").iterdir()):
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(root / f"images_{factor}" / path.name), cv2.resize(img, size, interpolation=cv2.INTER_AREA))
    shutil.rmtree(root / "images")


def _truth(gen, name):
    return {Path(c.name).stem: c for c in gen.cameras}[Path(name).stem]


def _max_projection_error(scene, gen, offset, scale_xy) -> float:
    """Largest pixel distance between each loaded camera's projections of surface points and the true
    camera's, shifted by `offset` (a crop) and scaled per axis by `scale_xy`."""
    points = gen.world.sample_surface(300, seed=3, objects_only=True)[0]
    worst = 0.0
    for cam in scene.cameras:
        uv = cam.project(points)[0]
        expected = (_truth(gen, cam.name).project(points)[0] - np.asarray(offset)) * np.asarray(scale_xy)
        worst = max(worst, float(np.abs(uv - expected).max()))
    return worst


@pytest.fixture
def llff_reduced(generated_scene_dir, tmp_path):
    """The generated LLFF scene with images_2/ (61x46: not exactly half) and images_4/ only."""
    root = tmp_path / "llff"
    shutil.copytree(generated_scene_dir.root / "llff", root)
    crop = json.loads((root / "crop.json").read_text())
    full = (128 - crop["left"] - crop["right"], 96 - crop["top"] - crop["bottom"])
    _reduce(root, {2: (61, 46), 4: (30, 23)})
    return root, crop, full


def test_llff_without_images_uses_the_largest_reduced_folder(llff_reduced, generated_scene_dir, caplog):
    root, crop, (w_full, h_full) = llff_reduced
    with caplog.at_level(logging.WARNING, logger="edgs.scene"):
        scene = load_scene(root)
    assert scene.data_factor == 2 and "images_2/" in scene.image_note and "images_4/" in scene.image_note
    assert any("images_2/" in r.getMessage() for r in caplog.records)  # the user is told
    cam = scene.cameras[0]
    assert (cam.width, cam.height) == (61, 46) and cam.image_path.parent.name == "images_2"
    # intrinsics from the files' real size: 61 / w_full, not 1 / 2
    err = _max_projection_error(scene, generated_scene_dir, (crop["left"], crop["top"]), (61 / w_full, 46 / h_full))
    assert err < 1e-3, err
    assert scene.image(3).shape == (46, 61, 3)
    np.testing.assert_allclose(scene.image(3), cv2.imread(str(root / "images_2" / scene.cameras[3].name))[..., ::-1] / 255.0,
                               atol=1e-6)  # read as it is, not downscaled again

    four = load_scene(root, data_factor=4)
    assert four.data_factor == 4 and four.image_note == "" and (four.cameras[0].width, four.cameras[0].height) == (30, 23)
    err = _max_projection_error(four, generated_scene_dir, (crop["left"], crop["top"]), (30 / w_full, 23 / h_full))
    assert err < 1e-3, err


@pytest.mark.parametrize("factor, missing", [(1, "images:"), (3, "images_3:")])
def test_a_factor_that_cannot_be_loaded_names_what_was_found(llff_reduced, factor, missing):
    root = llff_reduced[0]
    with pytest.raises(SceneError) as info:
        load_scene(root, data_factor=factor)
    message = str(info.value)
    assert missing in message and "images_2/, images_4/" in message and "data factor of 2" in message


def test_colmap_without_images_uses_the_largest_reduced_folder(generated_scene_dir, tmp_path):
    root = tmp_path / "colmap"
    shutil.copytree(generated_scene_dir.root / "colmap", root)
    _reduce(root, {4: (32, 24), 2: (64, 48)})
    scene = load_scene(root)
    assert scene.format == "colmap" and scene.data_factor == 2 and "images_2/" in scene.image_note
    assert {(c.width, c.height) for c in scene.cameras} == {(64, 48)}
    assert _max_projection_error(scene, generated_scene_dir, (0, 0), (0.5, 0.5)) < 1e-3
    four = load_scene(root, data_factor=4)
    assert four.cameras[0].image_path.parent.name == "images_4"
    assert _max_projection_error(four, generated_scene_dir, (0, 0), (0.25, 0.25)) < 1e-3
    with pytest.raises(SceneError, match="full-size image folder not found.*images_2/, images_4/"):
        load_scene(root, data_factor=1)


def test_scenes_with_full_size_images_still_load_at_factor_one(generated_scene_dir, tmp_path):
    root = tmp_path / "llff"
    shutil.copytree(generated_scene_dir.root / "llff", root)
    shutil.copytree(root / "images", root / "images_2")  # a reduced folder next to images/: not chosen
    scene = load_scene(root)
    assert scene.data_factor == 1 and scene.image_note == "" and scene.cameras[0].image_path.parent.name == "images"
    for fmt in ("colmap", "blender", "transforms"):
        assert load_scene(generated_scene_dir.root / fmt).data_factor == 1


def test_scene_info_train_and_init_load_a_reduced_only_scene(llff_reduced, tmp_path, capsys):
    from edgs.cli import main
    from edgs.train.config import TrainConfig
    from edgs.io.run_folder import load_world_scene

    root = llff_reduced[0]
    assert main(["scene", "info", str(root), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["data_factor"], summary["image_folder"], summary["width"]) == (2, "images_2", 61)
    assert main(["scene", "info", str(root), "--data-factor", "4", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["width"] == 30
    assert main(["scene", "info", str(root), "--data-factor", "1"]) == 2
    assert "data factor of 2" in capsys.readouterr().err
    # the trainer's default (data_factor None) and `edgs init` without --data-factor take images_2/ too
    assert TrainConfig().data_factor is None
    assert load_world_scene(TrainConfig(scene=str(root))).cameras[0].width == 61
    assert main(["init", str(root), "--out", str(tmp_path / "init"), "--refs", "2", "--samples", "300", "--quiet"]) == 0
    assert json.loads((tmp_path / "init" / "init.json").read_text())["num_gaussians"] > 0


@pytest.mark.shared
def test_fern_without_data_factor_is_images_4(shared_scenes, capsys):
    """../shared/scenes/fern ships only images_4/ and images_8/: `edgs scene info fern` works and agrees
    with --data-factor 4 (focal 3260.53 px of the 4032 px originals, / 4)."""
    from edgs.cli import main

    fern = str(shared_scenes / "fern")
    assert main(["scene", "info", fern, "--json"]) == 0
    auto = json.loads(capsys.readouterr().out)
    assert main(["scene", "info", fern, "--data-factor", "4", "--json"]) == 0
    four = json.loads(capsys.readouterr().out)
    for key in ("width", "height", "fx", "fy", "cx", "cy", "train", "test", "data_factor"):
        assert auto[key] == four[key], key
    assert (auto["width"], auto["height"], auto["image_folder"]) == (1008, 756, "images_4")
    np.testing.assert_allclose(auto["fx"], 3260.52633288 * 1008 / 4032, rtol=1e-9)
