"""Benchmark scenes: names -> paths and the per-dataset protocol.

Named scenes live in `<repo>/../shared/scenes` (development data, never shipped). Any other
argument is a scene path; "generated" is a synthetic scene written on the fly by
`edgs.scene.synthetic.write_scene` (analytic, so it needs no data).
"""
from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from edgs.errors import SceneError
from edgs.io.files import atomic_folder


@dataclass(frozen=True)
class SceneSpec:
    """How one scene is benchmarked.

    Attributes:
        name: short name used in file names and tables.
        path: scene folder ("" for a generated scene not yet written).
        data_factor: image downscale factor given to the loader.
        baseline_init: the 3DGS baseline's init, "sfm" or "random" (NeRF-synthetic has no SfM).
        random_points_scale: multiplies the budget's random-init size (lego: the paper's 100k
            is the baseline; other scenes use the budget size as is).
        generated: (n_views, width, height, seed) for a generated scene, else None.
        note: protocol remark shown in the report.
    """

    name: str
    path: str = ""
    data_factor: int = 1
    baseline_init: str = "sfm"
    random_points_scale: float = 1.0
    generated: tuple | None = None
    note: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


# Per-dataset protocol (docs: ../shared/scenes/README.md).
KNOWN_SCENES = {
    # the paper's 3DGS baseline on NeRF-synthetic starts from 100k random points: 5 x the full
    # budget's random_points (20k, what the other scenes' random-init configurations get)
    "lego": dict(data_factor=4, baseline_init="random", random_points_scale=5.0,
                 note="NeRF-synthetic, 800x800 / 4 = 200x200, white background, 3DGS from random init"),
    "fern": dict(data_factor=8, baseline_init="sfm", note="LLFF images_8 (504x378), every 8th view held out"),
    "dtu_scan24": dict(data_factor=1, baseline_init="sfm", note="DTU scan24, COLMAP, 384x384, every 8th view held out"),
}
GENERATED_DEFAULT = (24, 96, 72, 0)  # n_views, width, height, seed


def shared_scenes_dir(repo_root: str | Path | None = None) -> Path:
    """<repo>/../shared/scenes (EDGS_SHARED_SCENES overrides)."""
    if os.environ.get("EDGS_SHARED_SCENES"):
        return Path(os.environ["EDGS_SHARED_SCENES"])
    root = Path(repo_root) if repo_root else Path(__file__).resolve().parents[2]
    return (root / ".." / "shared" / "scenes").resolve()


def resolve_scene(arg: str, repo_root: str | Path | None = None,
                  generated: tuple = GENERATED_DEFAULT) -> SceneSpec:
    """A SceneSpec for a known name, "generated" or a path. Raises SceneError if absent."""
    if arg == "generated":
        n, w, h, seed = generated
        return SceneSpec(name="generated", generated=tuple(generated), baseline_init="sfm",
                         note=f"generated scene, {n} views {w}x{h}, seed {seed}")
    if arg in KNOWN_SCENES:
        path = shared_scenes_dir(repo_root) / arg
        if not path.is_dir():
            raise SceneError(f"{path}: scene '{arg}' not found (shared scenes are for development only)")
        return SceneSpec(name=arg, path=str(path), **KNOWN_SCENES[arg])
    path = Path(arg)
    if not path.exists():
        raise SceneError(f"{path}: no such scene (known names: generated, {', '.join(KNOWN_SCENES)})")
    return SceneSpec(name=path.resolve().name, path=str(path.resolve()), note=f"scene at {path}")


def parse_scene_list(values: list[str] | None) -> list[str]:
    """`--scenes a,b c` -> ["a", "b", "c"]."""
    out: list[str] = []
    for value in values or []:
        out += [v for v in value.split(",") if v]
    return out


def materialize(spec: SceneSpec, cache_dir: str | Path) -> SceneSpec:
    """The spec with a path on disk (writes a generated scene once, atomically, into `cache_dir`)."""
    if spec.generated is None or spec.path:
        return spec
    n, w, h, seed = spec.generated
    out = Path(cache_dir) / f"generated_{n}v_{w}x{h}_s{seed}"
    if not (out / ".complete").exists():
        from edgs.scene.synthetic import write_scene

        # a folder without the .complete mark is an interrupted earlier write of this cache entry
        with atomic_folder(out, may_replace=lambda _: True) as stage:
            write_scene(stage, n_views=n, width=w, height=h, seed=seed, formats=("colmap",))
            (stage / ".complete").write_text("ok\n")
    return replace(spec, path=str(out / "colmap"))
