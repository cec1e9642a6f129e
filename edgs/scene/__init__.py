"""Scenes: cameras, loaders (COLMAP, NeRF-synthetic, transforms.json, LLFF), generated scenes, SfM.

    cameras.py       Camera, Normalization, look_at (the data model: OpenCV axes, pixels)
    scene.py         Scene (cameras, split, sparse points, cached images)
    loaders.py       load_scene / load_scene_config, detect_format, scene_summary
    config.py        SceneConfig (load options) and View (what a format reader returns)
    formats/         one module per format, reader and writer: colmap.py, transforms.py, llff.py
    images.py        image files, data factors (images_N/), the undistortion cache
    undistortion.py  distorted lenses (pycolmap models) to pinholes
    distortion.py    OpenCV distortion in numpy (renders distorted generated cameras)
    writers.py       what the format writers share: 8-bit images, arrays, camera records
    synthetic.py     the generated scene (make_world, make_cameras, generate_scene, write_scene)
    shapes.py        its texture and primitives;  raycast.py  its numba ray caster
    sfm.py           SfM with pycolmap (sfm_pycolmap.py: the pycolmap calls);  commands.py  `edgs scene`
"""
from edgs.scene.cameras import Camera, Normalization
from edgs.scene.scene import Scene

# The rest imports cv2 / pycolmap / numba on the way: load it on first use.
_FROM_LOADERS = ("SceneConfig", "load_scene", "load_scene_config", "detect_format", "scene_summary")
_FROM_FORMATS = ("FORMATS",)
_FROM_SYNTHETIC = ("generate_scene", "write_scene", "load_world", "load_true_cameras")
_FROM_WRITERS = ("camera_to_dict", "camera_from_dict")
_FROM_SFM = ("SfmConfig", "run_sfm", "triangulate_known_poses")

__all__ = ["Camera", "Normalization", "Scene", *_FROM_LOADERS, *_FROM_FORMATS, *_FROM_SYNTHETIC, *_FROM_WRITERS,
           *_FROM_SFM]


def __getattr__(name):
    if name in _FROM_LOADERS:
        from edgs.scene import loaders as module
    elif name in _FROM_FORMATS:
        from edgs.scene import formats as module
    elif name in _FROM_SYNTHETIC:
        from edgs.scene import synthetic as module
    elif name in _FROM_WRITERS:
        from edgs.scene import writers as module
    elif name in _FROM_SFM:
        from edgs.scene import sfm as module
    else:
        raise AttributeError(f"module 'edgs.scene' has no attribute {name!r}")
    return getattr(module, name)
