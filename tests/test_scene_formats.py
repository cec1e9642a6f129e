"""The scene formats as modules: one FORMATS table, atomic writes only, the SfM output rule."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from edgs.errors import SceneError
from edgs.scene import load_scene


def _hidden_files(root):
    """Files or folders under root whose name starts with "." (what a temporary name looks like)."""
    return sorted(p.relative_to(root).as_posix() for p in root.rglob(".*"))


def test_one_formats_table_for_loaders_writers_and_the_cli(generated_scene_dir, tmp_path, capsys):
    from edgs.cli import main
    from edgs.scene import FORMATS
    from edgs.scene.formats import READERS
    from edgs.scene.synthetic import write_scene

    assert FORMATS == tuple(READERS) == ("colmap", "blender", "transforms", "llff")
    with pytest.raises(SceneError, match="choose from colmap, blender, transforms, llff"):
        load_scene(generated_scene_dir.root / "colmap", format="ply")
    with pytest.raises(SceneError, match=r"choose from \['colmap', 'blender', 'transforms', 'llff'\]"):
        write_scene(tmp_path / "x", n_views=2, width=16, height=12, formats=("ply",))
    with pytest.raises(SystemExit):
        main(["scene", "info", "--format", "ply", str(generated_scene_dir.root / "colmap")])
    message = capsys.readouterr().err
    assert "invalid choice: 'ply'" in message and all(f"'{name}'" in message for name in FORMATS)


def test_writers_leave_no_temporary_files(generated_scene_dir):
    assert _hidden_files(generated_scene_dir.root) == []


def test_opengl_axes_round_trip_exactly(generated_scene_dir):
    """transforms_matrix written from a camera reads back as the same world-to-camera."""
    from edgs.scene.formats.transforms import _opengl_pose, opengl_camera_to_world

    for cam in generated_scene_dir.cameras[:4]:
        c2w_gl = opengl_camera_to_world(cam)
        np.testing.assert_array_equal(c2w_gl[:3, 0], cam.camera_to_world[:3, 0])  # x right in both
        np.testing.assert_array_equal(c2w_gl[:3, 1:3], -cam.camera_to_world[:3, 1:3])  # y, z flipped
        np.testing.assert_allclose(_opengl_pose(c2w_gl.tolist(), "test", 0), cam.world_to_camera, atol=1e-12)


@pytest.fixture(scope="module")
def distorted_colmap(tmp_path_factory):
    from edgs.scene.synthetic import write_scene

    root = tmp_path_factory.mktemp("distorted_formats")
    write_scene(root, n_views=3, width=48, height=36, formats=("colmap",), distortion=(-0.1, 0.02, 0.001, 0.0))
    return root / "colmap"


def test_undistortion_cache_is_written_atomically_and_read_back(distorted_colmap, tmp_path):
    cache = tmp_path / "cache"
    first = load_scene(distorted_colmap, cache_dir=cache, test_every=0)
    images = [first.image(i) for i in range(len(first.cameras))]
    cached = sorted(p.name for p in cache.iterdir())
    assert len(cached) == len(images) and all(name.endswith(".png") for name in cached)
    assert _hidden_files(cache) == []
    again = load_scene(distorted_colmap, cache_dir=cache, test_every=0)
    for i, img in enumerate(images):
        np.testing.assert_allclose(again.image(i), img, atol=1 / 65535 + 1e-7)  # 16-bit cache


def test_an_unwritable_undistortion_cache_only_costs_time(distorted_colmap, tmp_path):
    blocked = tmp_path / "not_a_folder"
    blocked.write_text("a file where the cache folder would be")
    scene = load_scene(distorted_colmap, cache_dir=blocked, test_every=0)
    reference = load_scene(distorted_colmap, cache_dir=tmp_path / "cache", test_every=0)
    np.testing.assert_array_equal(scene.image(0), reference.image(0))
    assert blocked.read_text().startswith("a file")


def test_sfm_output_replaces_only_an_earlier_sfm_scene(generated_scene_dir, tmp_path):
    pytest.importorskip("pycolmap")
    from edgs.scene.sfm import triangulate_known_poses

    scene = load_scene(generated_scene_dir.root / "colmap")
    user = tmp_path / "user"
    user.mkdir()
    (user / "keep.txt").write_text("mine")
    with pytest.raises(SceneError, match="user: output folder exists and is not an edgs SfM scene; choose another --out"):
        triangulate_known_poses(scene, user)
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(SceneError, match="afile: output exists and is not a folder"):
        triangulate_known_poses(scene, afile)
    assert (user / "keep.txt").read_text() == "mine" and afile.read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "user"]  # no staging folder left


def test_sfm_output_folder_is_staged_and_swapped(tmp_path):
    from edgs.scene.sfm import _output_folder

    target = tmp_path / "scene"
    with _output_folder(target) as stage:
        (stage / "sfm_report.json").write_text("{}")
        assert not target.exists()
    assert (target / "sfm_report.json").is_file()
    with _output_folder(target) as stage:  # an earlier edgs SfM output: replaced
        (stage / "sfm_report.json").write_text('{"second": 1}')
    assert (target / "sfm_report.json").read_text() == '{"second": 1}'
    with pytest.raises(RuntimeError), _output_folder(target) as stage:  # a failure keeps the old output
        (stage / "half").write_text("")
        raise RuntimeError("failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]
    assert sorted(p.name for p in target.iterdir()) == ["sfm_report.json"]
    shutil.rmtree(target)
