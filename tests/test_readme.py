"""The README's commands, read from its ```bash blocks (so a changed README is what is tested) and run in a
shortened form: on a tiny generated scene and video, with few steps and small budgets.

Every `edgs ...` line is run through edgs.cli.main in README order (later lines use what earlier ones wrote,
e.g. runs/x); SHORTER says what is appended to each sub-command, so a new command in the README fails here
until it is given a short form. Set-up lines (venv, pip, pytest) are checked against pyproject.toml.
"""
from __future__ import annotations

import argparse
import re
import shlex
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

# appended to each README command of that sub-command (argparse: the last value of a flag wins)
TRAIN = ["--steps", "6", "--eval-steps", "6", "--init-refs", "3", "--init-samples", "300", "--quiet"]
SHORTER = {
    "demo": ["--steps", "4", "--views", "9", "--width", "64", "--height", "48", "--quiet"],
    "scene": [],
    "train": TRAIN,
    "init": ["--refs", "3", "--samples", "300", "--quiet"],
    "sfm": ["--frames", "10", "--threads", "2"],
    "run": ["--frames", "10", "--threads", "2", "--video-frames", "2", *TRAIN],
    "view": ["--seconds", "1", "--port", "0"],
    "render": ["--frames", "2"],
    "bench": ["--list", "--scenes", "generated", "--out", "bench_runs"],  # lists the jobs: no bench is run
}


def readme_commands(text: str) -> list[list[str]]:
    """Every command of the ```bash blocks, split at && and into words (comments dropped), in order."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            for part in line.split("&&"):
                words = shlex.split(part, comments=True)
                if words:
                    commands.append(words)
    return commands


def test_readme_commands_are_found():
    commands = readme_commands(README.read_text())
    edgs = [c for c in commands if Path(c[0]).name == "edgs"]
    assert len(edgs) >= 10 and {c[1] for c in edgs} >= {"demo", "train", "view", "render"}, edgs


def test_readme_setup_lines_match_the_project():
    """pip installs name extras that pyproject.toml defines and the torch the tests run with."""
    import torch

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    for words in readme_commands(README.read_text()):
        if Path(words[0]).name == "pip" and words[1] == "install":
            for spec in words[2:]:
                if spec.startswith("torch=="):
                    assert spec.split("==")[1] == torch.__version__.split("+")[0], spec
                for extra in re.findall(r"\[([^\]]*)\]", spec):
                    assert set(extra.split(",")) <= set(extras), spec
        elif Path(words[0]).name in ("python", "python3"):
            assert words[1] == "-m" and words[2] in ("venv", "pytest"), words


@pytest.fixture
def inputs(tmp_path):
    """What the README's placeholders stand for: a scene folder and a short video (12 frames, 256x192)."""
    import imageio.v2 as imageio

    from edgs.scene.synthetic import write_scene
    from test_app_sfm import _video_cameras, textured_world, to_uint8

    write_scene(tmp_path / "inputs", n_views=10, width=64, height=48, seed=0, formats=("colmap",))
    world = textured_world()
    video = tmp_path / "inputs" / "walk.mp4"
    writer = imageio.get_writer(str(video), format="FFMPEG", fps=10, codec="libx264", quality=10,
                                pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error")
    for camera in _video_cameras(12):
        writer.append_data(to_uint8(world.render(camera, supersample=1)[0]))
    writer.close()
    return {"path/to/scene": str(tmp_path / "inputs" / "colmap"), "photos_or_video.mp4": str(video)}


def _outputs(argv: list[str]) -> list[str]:
    """The files or folders a command names as its output (--out; none with --list)."""
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--out")
    parser.add_argument("--list", action="store_true")
    known, _ = parser.parse_known_args(argv)
    return [known.out] if known.out and not known.list else []


@pytest.mark.slow
def test_readme_commands_run(inputs, tmp_path, monkeypatch, capsys):
    from edgs.cli import main

    monkeypatch.chdir(tmp_path)
    ran = []
    for words in readme_commands(README.read_text()):
        if Path(words[0]).name != "edgs":
            continue
        command = words[1]
        assert command in SHORTER, f"README runs `edgs {command}`: give it a short form in SHORTER"
        argv = [inputs.get(w, w) for w in words[1:]] + SHORTER[command]
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse: a flag the README names does not exist
            code = exc.code
        captured = capsys.readouterr()
        assert code == 0, f"`{' '.join(words)}` (run as edgs {' '.join(argv)}) exited {code}:\n{captured.err[-2000:]}"
        for out in _outputs(argv):
            assert Path(out).exists(), f"`{' '.join(words)}` did not write {out}"
        ran.append(" ".join(words[1:3]))
    assert (tmp_path / "runs" / "x" / "point_cloud.ply").is_file() and (tmp_path / "orbit.mp4").is_file()
    assert len(ran) >= 10, ran
