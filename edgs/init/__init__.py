"""EDGS initialisation: dense correspondences -> triangulated, coloured Gaussians.

    from edgs.init.pipeline import initialize
    from edgs.init.config import InitConfig
    result = initialize(scene, InitConfig(), progress=True)   # result.gaussians, .seconds, .info

Modules: config (InitConfig), neighbours (reference views, nearest neighbours), matchers/
(pixelmap_dis default, dis, roma, pointcloud), triangulation, sampling, sh_fit, pipeline,
commands (`edgs init`).
"""
