"""Bad scene input: the CLI exits non-zero with one message naming the file and the problem."""
import json
import shutil
import struct

import numpy as np
import pytest

from edgs.cli import main
from edgs.errors import SceneError
from edgs.scene import load_scene


def _copy(generated_scene_dir, fmt, tmp_path):
    root = tmp_path / fmt
    n = 0
    while root.exists():
        n += 1
        root = tmp_path / f"{fmt}{n}"
    shutil.copytree(generated_scene_dir.root / fmt, root)
    return root


def _fails(capsys, args, *expected):
    rc = main(["scene", "info", *map(str, args)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and err.startswith("edgs scene: error:")
    for text in expected:
        assert text in err, (text, err)
    return err


def test_info_json_is_one_object(generated_scene_dir, capsys):
    assert main(["scene", "info", str(generated_scene_dir.root / "colmap"), "--json", "--data-factor", "2"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "colmap" and (info["train"], info["test"]) == (21, 3)
    assert (info["width"], info["height"], info["points"]) == (64, 48, len(load_scene(generated_scene_dir.root / "colmap").points))


def test_missing_folder(tmp_path, capsys):
    _fails(capsys, [tmp_path / "nope"], "nope", "not found")
    (tmp_path / "empty").mkdir()
    _fails(capsys, [tmp_path / "empty"], "empty", "no scene found")


def test_missing_image_file(generated_scene_dir, tmp_path, capsys):
    root = _copy(generated_scene_dir, "blender", tmp_path)
    (root / "train" / "view_003.png").unlink()
    _fails(capsys, [root], "view_003", "not found")
    root = _copy(generated_scene_dir, "colmap", tmp_path)
    (root / "images" / "view_005.png").unlink()
    _fails(capsys, [root], "view_005.png", "not found")


def test_missing_model_file(generated_scene_dir, tmp_path, capsys):
    root = _copy(generated_scene_dir, "colmap", tmp_path)
    (root / "sparse" / "0" / "images.bin").unlink()
    _fails(capsys, [root, "--format", "colmap"], "sparse", "no complete COLMAP model")
    root = _copy(generated_scene_dir, "transforms", tmp_path)
    _fails(capsys, [root, "--format", "blender"], "transforms_train.json", "not found")


def test_corrupt_image(generated_scene_dir, tmp_path, capsys):
    root = _copy(generated_scene_dir, "colmap", tmp_path)
    (root / "images" / "view_004.png").write_bytes(b"this is not a png")
    _fails(capsys, [root], "view_004.png", "unreadable")
    # header intact, data truncated: found when decoding (--check decodes everything)
    root = _copy(generated_scene_dir, "transforms", tmp_path)
    path = root / "images" / "view_006.png"
    path.write_bytes(path.read_bytes()[:200])
    _fails(capsys, [root, "--check"], "view_006.png")
    scene = load_scene(root)
    with pytest.raises(SceneError, match="view_006.png"):
        scene.image([c.name for c in scene.cameras].index("images/view_006.png"))


def test_unknown_camera_model(generated_scene_dir, tmp_path, capsys):
    root = _copy(generated_scene_dir, "colmap", tmp_path)
    cameras = root / "sparse" / "0" / "cameras.bin"
    data = bytearray(cameras.read_bytes())
    data[12:16] = struct.pack("<i", 99)  # model id of the first camera
    cameras.write_bytes(bytes(data))
    _fails(capsys, [root], "cameras.bin", "unknown camera model")
    root = _copy(generated_scene_dir, "colmap", tmp_path)
    import pycolmap

    pycolmap.Reconstruction(str(root / "sparse" / "0")).write_text(str(root / "sparse" / "0"))
    for name in ("cameras", "images", "points3D", "rigs", "frames"):
        (root / "sparse" / "0" / f"{name}.bin").unlink(missing_ok=True)
    text = root / "sparse" / "0" / "cameras.txt"
    text.write_text(text.read_text().replace("PINHOLE", "PINHOLE_PLUS"))
    _fails(capsys, [root], "cameras.txt", "unknown camera model 'PINHOLE_PLUS'")
    root = _copy(generated_scene_dir, "transforms", tmp_path)
    meta = json.loads((root / "transforms.json").read_text())
    meta["camera_model"] = "EQUIRECTANGULAR"
    (root / "transforms.json").write_text(json.dumps(meta))
    _fails(capsys, [root], "transforms.json", "EQUIRECTANGULAR")


def test_image_count_not_matching_poses(generated_scene_dir, tmp_path, capsys):
    root = _copy(generated_scene_dir, "llff", tmp_path)
    (root / "images" / "view_010.png").unlink()
    _fails(capsys, [root], "images", "23 images", "24 poses")


def test_non_finite_poses_and_intrinsics(generated_scene_dir, tmp_path, capsys):
    root = _copy(generated_scene_dir, "blender", tmp_path)
    meta = json.loads((root / "transforms_train.json").read_text())
    meta["frames"][2]["transform_matrix"][0][3] = float("nan")
    (root / "transforms_train.json").write_text(json.dumps(meta))
    _fails(capsys, [root], "transforms_train.json", "non-finite")

    root = _copy(generated_scene_dir, "llff", tmp_path)
    poses = np.load(root / "poses_bounds.npy")
    poses[7, 3] = np.inf
    np.save(root / "poses_bounds.npy", poses)
    _fails(capsys, [root], "poses_bounds.npy", "view_007.png", "not finite")

    root = _copy(generated_scene_dir, "colmap", tmp_path)
    images = root / "sparse" / "0" / "images.bin"
    data = bytearray(images.read_bytes())
    data[12:20] = struct.pack("<d", float("nan"))  # qw of the first image
    images.write_bytes(bytes(data))
    _fails(capsys, [root], "view_000.png", "non-finite pose")

    root = _copy(generated_scene_dir, "colmap", tmp_path)
    cameras = root / "sparse" / "0" / "cameras.bin"
    data = bytearray(cameras.read_bytes())
    data[32:40] = struct.pack("<d", float("nan"))  # fx of the first camera
    cameras.write_bytes(bytes(data))
    _fails(capsys, [root], "non-finite intrinsics")

    root = _copy(generated_scene_dir, "transforms", tmp_path)
    meta = json.loads((root / "transforms.json").read_text())
    meta["fl_x"] = float("inf")
    (root / "transforms.json").write_text(json.dumps(meta))
    _fails(capsys, [root], "transforms.json", "non-finite intrinsics")


def test_empty_split(generated_scene_dir, tmp_path, capsys):
    root = _copy(generated_scene_dir, "blender", tmp_path)
    meta = json.loads((root / "transforms_test.json").read_text())
    meta["frames"] = []
    (root / "transforms_test.json").write_text(json.dumps(meta))
    _fails(capsys, [root], "test split is empty")
    root = _copy(generated_scene_dir, "transforms", tmp_path)
    meta = json.loads((root / "transforms.json").read_text())
    meta["frames"] = meta["frames"][:1]
    (root / "transforms.json").write_text(json.dumps(meta))
    _fails(capsys, [root], "training split is empty")


def test_bad_json(generated_scene_dir, tmp_path, capsys):
    root = _copy(generated_scene_dir, "transforms", tmp_path)
    (root / "transforms.json").write_text("{ not json")
    _fails(capsys, [root], "transforms.json", "invalid JSON")
