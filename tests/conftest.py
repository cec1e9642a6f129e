"""Shared fixtures: a small generated scene on disk (all formats) and the ../shared scenes."""
from __future__ import annotations

import edgs  # noqa: F401  (sets OMP_WAIT_POLICY=PASSIVE before any test module imports torch)

from dataclasses import dataclass
from pathlib import Path

import pytest

SHARED_SCENES = Path(__file__).resolve().parents[1].parent / "shared" / "scenes"


@dataclass
class GeneratedSceneDir:
    """A scene written by edgs.scene.synthetic.write_scene.

    root: the folder (colmap/, blender/, transforms/, llff/, depth/, cameras.json, world.json);
    world: the SyntheticWorld (analytic truth); cameras: the true pinhole cameras (sorted by name);
    n_views, width, height, seed, test_every: what it was generated with.
    """

    root: Path
    world: object
    cameras: list
    n_views: int
    width: int
    height: int
    seed: int
    test_every: int = 8


@pytest.fixture(scope="session")
def generated_scene_dir(tmp_path_factory) -> GeneratedSceneDir:
    """24 views of 128x96, written once per test session in every format."""
    from edgs.scene.synthetic import load_true_cameras, load_world, write_scene

    root = tmp_path_factory.mktemp("generated_scene")
    write_scene(root, n_views=24, width=128, height=96, seed=0, formats=("colmap", "blender", "transforms", "llff"))
    return GeneratedSceneDir(root, load_world(root), load_true_cameras(root), 24, 128, 96, 0)


@pytest.fixture(scope="session")
def shared_scenes() -> Path:
    """/work/shared/scenes (../shared/scenes next to the repository); skips when absent."""
    if not SHARED_SCENES.is_dir():
        pytest.skip("../shared/scenes not present")
    return SHARED_SCENES


@pytest.fixture(scope="module")
def chromium() -> str:
    """The chromium executable; skips the test when there is none (.ci/run installs it with apt-get)."""
    from _browser import find_chromium

    path = find_chromium()
    if path is None:
        pytest.skip("chromium is not installed (apt-get install chromium; .ci/run does it where apt-get works)")
    return path


@pytest.fixture(scope="session")
def tiny_scene():
    """A 12-view 64x48 generated Scene (1000 sparse points) with its images rendered once: the training
    tests' scene (tests/test_train_run.py, test_train_batch.py, test_train_budget_run.py)."""
    from edgs.scene.synthetic import generate_scene

    scene, _ = generate_scene(n_views=12, width=64, height=48, seed=0, n_points=1000)
    for i in range(len(scene.cameras)):
        scene.image(i)
    return scene
