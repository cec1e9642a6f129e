"""The pycolmap side of the SfM stage (edgs.scene.sfm): options, matching, statistics, known poses.

Everything runs on the CPU with this run's thread count and seed (SfmConfig). Pixel coordinates
and intrinsics are COLMAP's, which are edgs's (pixel centres at +0.5).
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from edgs.errors import SceneError

if TYPE_CHECKING:
    from edgs.scene.sfm import SfmConfig


def extraction_options(config: SfmConfig):
    """SIFT extraction options: image size, features per image, DSP, contrast threshold, threads."""
    import pycolmap

    options = pycolmap.FeatureExtractionOptions()
    options.max_image_size = int(config.max_image_size)
    options.num_threads = int(config.num_threads)
    options.use_gpu = False
    options.sift.max_num_features = int(config.max_num_features)
    options.sift.domain_size_pooling = bool(config.domain_size_pooling)
    options.sift.peak_threshold = float(config.peak_threshold)
    if config.domain_size_pooling:  # COLMAP: DSP needs the upright, non-affine detector
        options.sift.estimate_affine_shape = False
    return options


def _matching_options(config: SfmConfig):
    """(matching options, two-view verification options with this run's RANSAC seed)."""
    import pycolmap

    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = int(config.num_threads)
    options.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(config.seed)
    return options, verification


def match(database: Path, config: SfmConfig, matcher: str) -> None:
    """Match the features in `database`: every pair ("exhaustive") or each frame with its neighbours ("sequential")."""
    import pycolmap

    matching, verification = _matching_options(config)
    if matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = int(config.sequential_overlap)
        pairing.loop_detection = False  # needs a vocabulary tree file
        pycolmap.match_sequential(
            database, matching_options=matching, pairing_options=pairing,
            verification_options=verification, device=pycolmap.Device.cpu,
        )
    else:
        pycolmap.match_exhaustive(
            database, matching_options=matching, verification_options=verification, device=pycolmap.Device.cpu
        )


def choose_matcher(config: SfmConfig, n_images: int, ordered: bool) -> str:
    """The matcher for `n_images` images (ordered: frames of one sequence); SceneError for an unknown name."""
    if config.matcher in ("exhaustive", "sequential"):
        return config.matcher
    if config.matcher != "auto":
        raise SceneError(f"unknown matcher '{config.matcher}' (auto, exhaustive, sequential)")
    # unordered photos need every pair (COLMAP's vocabulary-tree matcher needs a tree file);
    # frames of one video only overlap their neighbours
    return "sequential" if ordered and n_images > config.exhaustive_max_images else "exhaustive"


def quiet_pycolmap() -> None:
    """pycolmap logs every step at INFO through glog; keep warnings and errors only."""
    import pycolmap

    try:
        pycolmap.logging.minloglevel = 1  # WARNING
    except Exception:  # older/newer bindings without the attribute: keep their default
        pass


def extract_features(database: Path, image_dir: Path, names: list[str], sizes, config: SfmConfig) -> None:
    """SIFT features of every image into `database`; one shared camera when config.single_camera and
    all sizes (width, height) agree."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = config.camera_model
    reader.camera_params = config.camera_params
    same_size = len(set(sizes)) == 1
    camera_mode = pycolmap.CameraMode.SINGLE if (config.single_camera and same_size) else pycolmap.CameraMode.AUTO
    pycolmap.set_random_seed(int(config.seed))
    progress(f"SIFT features on {len(names)} images")
    pycolmap.extract_features(
        database, image_dir, image_names=names, camera_mode=camera_mode, reader_options=reader,
        extraction_options=extraction_options(config), device=pycolmap.Device.cpu,
    )


def mapping(database: Path, image_dir: Path, sparse: Path, config: SfmConfig, where, n_images: int):
    """The reconstruction with the most registered images, by config.mapper: "incremental" (COLMAP's
    incremental mapper) or "global" (GLOMAP's global positioning + bundle adjustment, usually faster on
    many frames); SceneError when it has fewer than config.min_registered images."""
    import pycolmap

    if config.mapper not in ("incremental", "global"):
        raise SceneError(f"unknown mapper '{config.mapper}' (incremental, global)")
    progress(f"{config.mapper} mapping")
    if config.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = int(config.num_threads)
        options.random_seed = int(config.seed)
        options.min_model_size = min(options.min_model_size, max(2, config.min_registered))
        models = pycolmap.global_mapping(database, image_dir, sparse, options=options)
    else:
        options = pipeline_options(config)
        options.min_model_size = min(options.min_model_size, max(2, config.min_registered))
        options.ba_refine_principal_point = bool(config.refine_principal_point)
        options.ba_refine_focal_length = bool(config.refine_intrinsics)
        options.ba_refine_extra_params = bool(config.refine_intrinsics)
        models = pycolmap.incremental_mapping(database, image_dir, sparse, options=options)
    best = max(models.values(), key=lambda r: r.num_reg_images(), default=None)
    n_reg = 0 if best is None else best.num_reg_images()
    if n_reg < config.min_registered:
        raise SceneError(
            f"{where}: SfM registered {n_reg} of {n_images} images (need {config.min_registered}); "
            "the photos may overlap too little, lack texture, or be too few"
        )
    return best


def reconstruction_stats(reconstruction) -> dict:
    """Registered image names, mean reprojection error (px), points and track length."""
    names = sorted(reconstruction.images[i].name for i in reconstruction.reg_image_ids())
    n_points = reconstruction.num_points3D()
    return {
        "registered": names,
        "mean_reprojection_error_px": float(reconstruction.compute_mean_reprojection_error()) if n_points else float("nan"),
        "num_points3d": int(n_points),
        "mean_track_length": float(reconstruction.compute_mean_track_length()) if n_points else 0.0,
    }


def pipeline_options(config: SfmConfig):
    """pycolmap incremental-pipeline options with this run's threads and seed."""
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = int(config.num_threads)
    options.random_seed = int(config.seed)
    return options


def known_reconstruction(database: Path, cameras, names: list[str]):
    """A Reconstruction with the known cameras (pinholes, intrinsics in pixels) and poses (OpenCV
    world-to-camera) under the database's camera and image ids, matched by image name."""
    import pycolmap

    db = pycolmap.Database.open(str(database)) if hasattr(pycolmap.Database, "open") else pycolmap.Database(str(database))
    try:
        by_name = {image.name: image for image in db.read_all_images()}
        reconstruction = pycolmap.Reconstruction()
        for camera, name in zip(cameras, names):
            if name not in by_name:
                raise SceneError(f"{camera.image_path}: pycolmap did not import this image")
            db_image = by_name[name]
            db_camera = db.read_camera(db_image.camera_id)
            db_camera.width, db_camera.height = camera.width, camera.height
            db_camera.params = [camera.fx, camera.fy, camera.cx, camera.cy]
            db_camera.has_prior_focal_length = True
            db.update_camera(db_camera)
            reconstruction.add_camera_with_trivial_rig(db_camera)
            image = pycolmap.Image(name=name, camera_id=db_image.camera_id, image_id=db_image.image_id)
            w2c = camera.world_to_camera
            pose = pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:3, :3]), w2c[:3, 3])
            reconstruction.add_image_with_trivial_frame(image, pose)
    finally:
        db.close()
    return reconstruction


def progress(message: str) -> None:
    """One line of progress on stdout ("[sfm] ...")."""
    print(f"[sfm] {message}", flush=True)
