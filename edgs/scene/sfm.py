"""Structure from motion with pycolmap: photos or a video in, a COLMAP scene out.

The output folder is the layout `edgs.scene.load_scene` reads as a COLMAP scene:

    SCENE/images/<name>        undistorted images (pinhole cameras)
    SCENE/sparse/0/*.bin       cameras, images, points3D (+ rigs, frames in COLMAP 4)
    SCENE/sfm_report.json      what was registered and how well

Everything heavy is pycolmap's: SIFT extraction, matching (exhaustive or sequential),
incremental mapping, undistortion and, for scenes with known poses, triangulation with
the poses held fixed. This module only picks options, maps ids by image name, checks the
inputs, writes atomically and reports.

Pixel conventions: COLMAP and edgs both put the centre of the top-left pixel at (0.5, 0.5),
so intrinsics pass through unchanged.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from edgs.errors import SceneError
from edgs.io.files import atomic_folder, write_text
from edgs.scene.sfm_pycolmap import (
    choose_matcher,
    extract_features,
    extraction_options,
    mapping,
    known_reconstruction,
    match,
    pipeline_options,
    progress,
    quiet_pycolmap,
    reconstruction_stats,
)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")  # what SfM reads (any case)


@dataclass
class SfmConfig:
    """Options of the SfM stage (defaults suit photos of a few hundred pixels to a few thousand).

    Attributes:
        max_image_size: longest side (pixels) SIFT sees; larger images are downscaled for
            extraction only (keypoints are mapped back to full resolution by COLMAP).
        max_num_features: SIFT features per image.
        domain_size_pooling: DSP-SIFT (better on low texture, ~3x slower extraction).
        peak_threshold: SIFT contrast threshold (lower -> more features on weak texture).
        matcher: "auto" (exhaustive for photos; for video frames exhaustive up to
            `exhaustive_max_images` frames, sequential above), "exhaustive" or "sequential".
        mapper: "incremental" (COLMAP) or "global" (GLOMAP, pycolmap.global_mapping).
        sequential_overlap: neighbours matched per frame by the sequential matcher.
        exhaustive_max_images: "auto" matches more video frames than this sequentially.
        camera_model: COLMAP model fitted during mapping (SIMPLE_RADIAL, OPENCV, PINHOLE...).
        camera_params: known intrinsics in that model's COLMAP order, comma separated
            (e.g. "fx,fy,cx,cy" for PINHOLE); empty: estimated from the images.
        refine_principal_point: let bundle adjustment move the principal point (COLMAP
            keeps it at the image centre by default; refine it when it is known to be off
            and the views are many and well spread).
        refine_intrinsics: refine focal length and distortion in bundle adjustment.
        single_camera: share one camera among all images (a video, one phone) when
            they all have the same size.
        min_registered: fewer registered images than this is an error.
        num_threads: threads for pycolmap (-1: all cores).
        seed: random seed for RANSAC and mapping (reproducible runs).
    """

    max_image_size: int = 1600
    max_num_features: int = 8192
    domain_size_pooling: bool = False
    peak_threshold: float = 0.0066667
    matcher: str = "auto"
    mapper: str = "incremental"
    sequential_overlap: int = 10
    exhaustive_max_images: int = 40
    camera_model: str = "SIMPLE_RADIAL"
    camera_params: str = ""
    refine_principal_point: bool = False
    refine_intrinsics: bool = True
    single_camera: bool = True
    min_registered: int = 3
    num_threads: int = -1
    seed: int = 0


@dataclass
class SfmReport:
    """What the SfM stage did; written to SCENE/sfm_report.json."""

    input: str
    mode: str  # "images" | "video" | "known_poses"
    matcher: str
    num_images: int
    num_registered: int
    registered_fraction: float
    mean_reprojection_error_px: float
    num_points3d: int
    mean_track_length: float
    seconds: float
    unregistered: list[str] = field(default_factory=list)
    video: dict | None = None

    def summary(self) -> str:
        lines = [
            f"SfM ({self.mode}, {self.matcher} matching) on {self.input}",
            f"  registered images : {self.num_registered} / {self.num_images} ({100 * self.registered_fraction:.0f} %)",
            f"  3D points         : {self.num_points3d} (mean track length {self.mean_track_length:.2f})",
            f"  mean reproj. error: {self.mean_reprojection_error_px:.3f} px",
            f"  time              : {self.seconds:.1f} s",
        ]
        if self.video:
            lines.insert(1, f"  video frames      : {self.video['selected']} sharpest picked from {self.video['num_frames']}")
        if self.mode == "known_poses":
            lines[1] = f"  posed images      : {self.num_images} (poses and intrinsics held fixed)"
        if self.unregistered:
            shown = ", ".join(self.unregistered[:8]) + (" ..." if len(self.unregistered) > 8 else "")
            label = "no points seen    " if self.mode == "known_poses" else "not registered    "
            lines.append(f"  {label}: {shown}")
        return "\n".join(lines)

    def write(self, path: Path) -> None:
        write_text(path, json.dumps(asdict(self), indent=2))


# ----------------------------------------------------------------------------- inputs
def list_images(folder: str | Path) -> list[str]:
    """Image file names (relative, sorted) in `folder`, searched recursively.

    Raises SceneError when the folder does not exist or holds no images.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SceneError(f"{folder}: not a folder of images")
    names = sorted(
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")
    )
    if not names:
        raise SceneError(f"{folder}: no images found (looked for {', '.join(IMAGE_EXTENSIONS)})")
    return names


def check_images(folder: Path, names: list[str]) -> list[tuple[int, int]]:
    """Decode every image once; return their (width, height). SceneError names a bad file."""
    import cv2

    sizes = []
    for name in names:
        path = folder / name
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.size == 0:
            raise SceneError(f"{path}: cannot read this image (corrupt or not an image)")
        sizes.append((int(img.shape[1]), int(img.shape[0])))
    return sizes


# ----------------------------------------------------------------------------- SfM from images
def run_sfm(
    image_dir: str | Path,
    out_dir: str | Path,
    config: SfmConfig | None = None,
    *,
    ordered: bool = False,
    mode: str = "images",
    source: str | Path | None = None,
    video_info: dict | None = None,
) -> SfmReport:
    """Full SfM on a folder of images; writes a COLMAP scene to `out_dir` (atomically).

    Args:
        image_dir: folder with the photos (searched recursively).
        out_dir: output scene folder (created; an earlier SfM output there is replaced).
        config: SfmConfig (defaults if None).
        ordered: the images are frames of one sequence (enables sequential matching).
        mode, source, video_info: recorded in the report.

    Raises:
        SceneError: no/unreadable images, fewer than `config.min_registered` registered.
    """
    import pycolmap

    config = config or SfmConfig()
    image_dir, out_dir = Path(image_dir), Path(out_dir)
    start = time.perf_counter()
    where = source or image_dir
    names = list_images(image_dir)
    sizes = check_images(image_dir, names)
    if len(names) < max(2, config.min_registered):
        raise SceneError(
            f"{where}: {len(names)} image(s); SfM needs at least {max(2, config.min_registered)} overlapping photos"
        )
    matcher = choose_matcher(config, len(names), ordered)
    quiet_pycolmap()
    with _output_folder(out_dir) as stage:
        work = stage / "_work"
        work.mkdir()
        database = work / "database.db"
        extract_features(database, image_dir, names, sizes, config)
        progress(f"{matcher} matching")
        match(database, config, matcher)
        best = mapping(database, image_dir, work / "sparse", config, where, len(names))
        n_reg = best.num_reg_images()
        model_dir = work / "model"
        model_dir.mkdir()
        best.write(model_dir)
        stats = reconstruction_stats(best)
        progress("undistorting images")
        pycolmap.undistort_images(stage, model_dir, image_dir, output_type="COLMAP")
        _arrange_undistorted(stage)
        shutil.rmtree(work)
        report = SfmReport(
            input=str(source or image_dir), mode=mode, matcher=matcher, num_images=len(names),
            num_registered=n_reg, registered_fraction=n_reg / len(names),
            mean_reprojection_error_px=stats["mean_reprojection_error_px"], num_points3d=stats["num_points3d"],
            mean_track_length=stats["mean_track_length"], seconds=time.perf_counter() - start,
            unregistered=sorted(set(names) - set(stats["registered"])), video=None if video_info is None else {k: v for k, v in video_info.items() if k not in ("scores", "motion")},
        )
        report.write(stage / "sfm_report.json")
        if video_info is not None:
            write_text(stage / "video_frames.json", json.dumps(video_info))
    return report


def _arrange_undistorted(stage: Path) -> None:
    """COLMAP's undistorter writes stage/sparse/*.bin; edgs reads stage/sparse/0/*.bin."""
    sparse = stage / "sparse"
    target = sparse / "0"
    target.mkdir(parents=True, exist_ok=True)
    for item in list(sparse.iterdir()):
        if item.is_file():
            os.replace(item, target / item.name)
    for extra in ("stereo",):
        shutil.rmtree(stage / extra, ignore_errors=True)
    for script in stage.glob("run-colmap-*.sh"):
        script.unlink()


# ----------------------------------------------------------------------------- known poses
def triangulate_known_poses(
    scene, out_dir: str | Path, config: SfmConfig | None = None, *, source: str | Path | None = None
) -> SfmReport:
    """Sparse points for a scene whose cameras are known (COLMAP point_triangulator).

    The scene's images (as the Scene decodes them: undistorted, RGBA composited) are written
    to out_dir/images as PNG, SIFT features are extracted and matched into a database, a
    pycolmap Reconstruction is built from the known intrinsics and poses under the
    database's image ids (mapped by name) and pycolmap.triangulate_points adds the points
    with every pose and intrinsic held fixed. The result is a COLMAP scene in `out_dir`.

    Args:
        scene: an edgs Scene (any format load_scene reads), in its own world frame.
    """
    import pycolmap

    config = config or SfmConfig()
    out_dir = Path(out_dir)
    start = time.perf_counter()
    cameras = scene.cameras
    if len(cameras) < 2:
        raise SceneError(f"{scene.root}: {len(cameras)} camera(s); triangulation needs at least 2")
    names = [_png_name(c.name) for c in cameras]
    if len(set(names)) != len(names):
        raise SceneError(f"{scene.root}: image names are not unique after conversion to .png")
    matcher = choose_matcher(config, len(names), ordered=False)
    quiet_pycolmap()
    with _output_folder(out_dir) as stage:
        image_dir = stage / "images"
        _write_scene_images(scene, names, image_dir)
        work = stage / "_work"
        work.mkdir()
        database = work / "database.db"
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "PINHOLE"
        pycolmap.set_random_seed(int(config.seed))
        progress(f"SIFT features on {len(names)} images")
        pycolmap.extract_features(
            database, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.PER_IMAGE,
            reader_options=reader, extraction_options=extraction_options(config), device=pycolmap.Device.cpu,
        )
        reconstruction = known_reconstruction(database, cameras, names)
        progress(f"{matcher} matching")
        match(database, config, matcher)
        progress("triangulating with fixed poses")
        options = pipeline_options(config)
        result = pycolmap.triangulate_points(
            reconstruction, database, image_dir, work / "triangulated", clear_points=True,
            options=options, refine_intrinsics=False,
        )
        if result.num_points3D() == 0:
            raise SceneError(f"{scene.root}: no points could be triangulated (images do not match each other)")
        sparse = stage / "sparse" / "0"
        sparse.mkdir(parents=True)
        result.write(sparse)
        shutil.rmtree(work)
        stats = reconstruction_stats(result)
        seen = {image.name for image in result.images.values() if image.num_points3D > 0}
        report = SfmReport(
            input=str(source or scene.root), mode="known_poses", matcher=matcher, num_images=len(names),
            num_registered=len(names), registered_fraction=1.0,
            mean_reprojection_error_px=stats["mean_reprojection_error_px"], num_points3d=stats["num_points3d"],
            mean_track_length=stats["mean_track_length"], seconds=time.perf_counter() - start,
            unregistered=sorted(set(names) - seen),
        )
        report.write(stage / "sfm_report.json")
        write_text(stage / "split.json", json.dumps(
            {"train": [names[i] for i in scene.train_ids], "test": [names[i] for i in scene.test_ids]}, indent=1))
    return report


def _write_scene_images(scene, names: list[str], image_dir: Path) -> None:
    """Every camera's image as the Scene decodes it, as 8-bit PNG image_dir/<name>; distorted cameras are an error."""
    import imageio.v2 as imageio

    for index, (camera, name) in enumerate(zip(scene.cameras, names)):
        if camera.distortion_model != "none":
            raise SceneError(f"{camera.image_path}: camera '{camera.name}' is distorted; undistort it first")
        rgb = np.clip(scene.image(index) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        (image_dir / name).parent.mkdir(parents=True, exist_ok=True)
        imageio.imwrite(image_dir / name, rgb)


def _png_name(name: str) -> str:
    """The image name with its image extension (any case) replaced by .png."""
    stem = name[: -len(Path(name).suffix)] if Path(name).suffix.lower() in IMAGE_EXTENSIONS else name
    return stem + ".png"


# ----------------------------------------------------------------------------- files
def _earlier_sfm_output(folder: Path) -> bool:
    """A folder edgs SfM wrote (it holds sfm_report.json): safe to replace."""
    return (folder / "sfm_report.json").exists()


@contextmanager
def _output_folder(target: Path) -> Iterator[Path]:
    """A staging folder that becomes `target` when the block succeeds (edgs.io.files.atomic_folder).

    An existing target is replaced only when it is an earlier edgs SfM output or empty; anything
    else is a SceneError before any work, so user data is never deleted.
    """
    target = Path(target)
    if target.exists():
        if not target.is_dir():
            raise SceneError(f"{target}: output exists and is not a folder")
        if any(target.iterdir()) and not _earlier_sfm_output(target):
            raise SceneError(f"{target}: output folder exists and is not an edgs SfM scene; choose another --out")
    with atomic_folder(target, may_replace=_earlier_sfm_output) as stage:
        yield stage


def _temp_parent(out_dir: str | Path) -> str:
    """The (created) parent folder of out_dir, for temporary files next to the output (edgs.app.video)."""
    parent = Path(out_dir).absolute().parent
    parent.mkdir(parents=True, exist_ok=True)
    return str(parent)


# ----------------------------------------------------------------------------- evaluation
def umeyama(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (scale s, rotation R, translation t) with target ~ s R source + t.

    Umeyama (1991) on (N, 3) point sets, N >= 3 and not collinear. Used to compare SfM
    camera centres with ground truth, whose frame differs by a similarity.
    """
    source, target = np.asarray(source, np.float64), np.asarray(target, np.float64)
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    cov = xt.T @ xs / len(source)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var_s = (xs**2).sum() / len(source)
    scale = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_t - scale * R @ mu_s
    return scale, R, t
