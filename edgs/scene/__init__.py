"""Scenes: cameras, loaders (COLMAP, NeRF-synthetic, transforms.json, LLFF), generated scenes, SfM."""
from edgs.scene.cameras import Camera, Normalization
from edgs.scene.scene import Scene

__all__ = ["Camera", "Normalization", "Scene", "SceneConfig", "load_scene", "load_scene_config", "detect_format"]


def __getattr__(name):
    # Loaders import cv2 / pycolmap: load them on first use.
    if name in ("SceneConfig", "load_scene", "load_scene_config", "detect_format", "scene_summary"):
        from edgs.scene import loaders

        return getattr(loaders, name)
    raise AttributeError(f"module 'edgs.scene' has no attribute {name!r}")
