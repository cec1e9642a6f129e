"""Bad inputs to sfm / view / render: one clear message naming the file, a non-zero exit."""
from __future__ import annotations

import json

import numpy as np
import pytest

from edgs.cli import main


def run_cli(capsys, *argv) -> tuple[int, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.err


def write_png(path, image) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, image)


def test_sfm_on_an_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    code, err = run_cli(capsys, "sfm", tmp_path / "empty", "--out", tmp_path / "scene")
    assert code != 0
    assert str(tmp_path / "empty") in err and "no images" in err
    assert not (tmp_path / "scene").exists()


def test_sfm_on_a_missing_input(tmp_path, capsys):
    code, err = run_cli(capsys, "sfm", tmp_path / "nothing_here", "--out", tmp_path / "scene")
    assert code != 0 and str(tmp_path / "nothing_here") in err


def test_sfm_names_the_unreadable_image(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for i in range(3):
        write_png(tmp_path / "photos" / f"ok_{i}.png", rng.integers(0, 255, (40, 50, 3), dtype=np.uint8))
    (tmp_path / "photos" / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 this is not really a jpeg")
    code, err = run_cli(capsys, "sfm", tmp_path / "photos", "--out", tmp_path / "scene")
    assert code != 0
    assert str(tmp_path / "photos" / "broken.jpg") in err and "cannot read" in err


def test_sfm_names_the_undecodable_video(tmp_path, capsys):
    video = tmp_path / "clip.mp4"
    video.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 20)
    code, err = run_cli(capsys, "sfm", video, "--out", tmp_path / "scene", "--frames", "10")
    assert code != 0
    assert str(video) in err and "decode" in err
    assert not (tmp_path / "scene").exists()
    assert not list(tmp_path.glob("edgs_frames_*"))  # temporary frames cleaned up


def test_sfm_rejects_a_file_that_is_neither_photos_nor_video(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    code, err = run_cli(capsys, "sfm", tmp_path / "notes.txt", "--out", tmp_path / "scene")
    assert code != 0 and str(tmp_path / "notes.txt") in err


def test_sfm_reports_too_few_registered_images(tmp_path, capsys):
    # unrelated noise images: features, but nothing matches between them
    rng = np.random.default_rng(1)
    for i in range(4):
        write_png(tmp_path / "photos" / f"p{i}.png", rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    code, err = run_cli(capsys, "sfm", tmp_path / "photos", "--out", tmp_path / "scene", "--threads", "2")
    assert code != 0
    assert str(tmp_path / "photos") in err and "registered 0 of 4" in err
    assert not (tmp_path / "scene").exists() and not list(tmp_path.glob(".scene.tmp-*"))


def test_sfm_with_a_single_photo(tmp_path, capsys):
    write_png(tmp_path / "photos" / "only.png", np.zeros((20, 20, 3), np.uint8))
    code, err = run_cli(capsys, "sfm", tmp_path / "photos", "--out", tmp_path / "scene")
    assert code != 0 and "1 image" in err


def test_sfm_never_overwrites_a_foreign_folder(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for i in range(3):
        write_png(tmp_path / "photos" / f"p{i}.png", rng.integers(0, 255, (40, 50, 3), dtype=np.uint8))
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("precious")
    code, err = run_cli(capsys, "sfm", tmp_path / "photos", "--out", tmp_path / "mine")
    assert code != 0 and str(tmp_path / "mine") in err
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "precious"


def test_view_and_render_name_the_missing_run(tmp_path, capsys):
    code, err = run_cli(capsys, "view", tmp_path / "no_run", "--port", "0", "--seconds", "0")
    assert code != 0 and str(tmp_path / "no_run") in err
    code, err = run_cli(capsys, "render", tmp_path / "no_run", "--out", tmp_path / "v.mp4")
    assert code != 0 and str(tmp_path / "no_run") in err


def test_render_needs_cameras_and_a_real_ply(tmp_path, capsys):
    import torch

    from edgs.gaussians import Gaussians
    from edgs.io.ply import write_ply

    run = tmp_path / "run"
    write_ply(run / "point_cloud.ply", Gaussians.create(torch.zeros(1, 3), torch.ones(1, 3), torch.ones(1)))
    code, err = run_cli(capsys, "render", run, "--out", tmp_path / "v.mp4")
    assert code != 0 and str(run) in err and "cameras" in err
    assert not (tmp_path / "v.mp4").exists()

    (run / "point_cloud.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n")
    (run / "cameras.json").write_text(json.dumps({"cameras": []}))
    code, err = run_cli(capsys, "render", run, "--out", tmp_path / "v.mp4")
    assert code != 0 and str(run / "point_cloud.ply") in err


@pytest.mark.parametrize("argv", [["--frames", "0"], ["--fps", "0"], ["--width", "1"]])
def test_render_rejects_bad_numbers(tmp_path, capsys, argv):
    code, err = run_cli(capsys, "render", tmp_path, "--out", tmp_path / "v.mp4", *argv)
    assert code != 0 and "must be" in err
