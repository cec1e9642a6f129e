"""Scene formats on disk, one module each holding its reader and its writer.

    colmap.py      COLMAP: images/ + sparse/0/{cameras,images,points3D}.{bin,txt}
    transforms.py  NeRF-synthetic ("blender": transforms_{train,test}.json) and nerfstudio /
                   instant-ngp ("transforms": transforms.json)
    llff.py        LLFF: poses_bounds.npy + images/

A reader is called as reader(root, config: SceneConfig) and returns (views: list[View], points
(P, 3) float64 or None, colours (P, 3) uint8 or None); edgs.scene.loaders turns that into a Scene.
"""
from __future__ import annotations

from edgs.scene.formats import colmap, llff, transforms

# The formats by name, in the order help texts list them: name -> reader.
READERS = {
    "colmap": colmap.read_colmap,
    "blender": transforms.read_blender,
    "transforms": transforms.read_transforms,
    "llff": llff.read_llff,
}
FORMATS = tuple(READERS)
