"""EDGS initialisation: dense correspondences -> triangulated, coloured Gaussians.

    from edgs.init.pipeline import initialize
    from edgs.init.config import InitConfig
    result = initialize(scene, InitConfig(), progress=True)   # result.gaussians, .seconds, .info

Modules, in the order of the paper's method: config (InitConfig), pipeline (initialize: the steps in
order), neighbours (reference views, nearest neighbours), matchers/ (pixelmap_dis default, dis, roma,
pointcloud), reference (the work on one reference view: triangulation, filtering, sampling, colour),
triangulation, sampling, sh_fit, splats (DC colour, SH rule, scale rule, the union into Gaussians),
holes (hole filling), coverage (filling what no reference covers), consistency (colour checks, the free-space
test), appearance (colours, footprints and floaters from what the training views see), pointcloud_path (Gaussians from
a user point cloud), pixels, report, commands (`edgs init`).
"""
