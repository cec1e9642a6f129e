"""Dense matchers: `make_matcher(config)` builds the configured one."""
from __future__ import annotations

from edgs.init.matchers.base import Matcher


def make_matcher(config) -> Matcher:
    """The matcher an InitConfig asks for (not for matcher == "pointcloud")."""
    from edgs.errors import EdgsError

    if config.matcher == "pixelmap_dis":
        from edgs.init.matchers.pixelmap_dis import PixelmapDISMatcher

        return PixelmapDISMatcher(config.match_max_side, quality=config.pixelmap_quality, seed=config.seed,
                                  pixelmap_max_side=config.pixelmap_max_side)
    if config.matcher == "dis":
        from edgs.init.matchers.dis import DISMatcher

        return DISMatcher(config.match_max_side)
    if config.matcher == "roma":
        from edgs.init.matchers.roma import RomaMatcher

        return RomaMatcher(config.roma_weights, config.dinov2_weights, device=config.device,
                           coarse_res=config.roma_coarse_res, upsample_res=config.roma_upsample_res)
    raise EdgsError(f"init config: no dense matcher for {config.matcher!r}")


__all__ = ["Matcher", "make_matcher"]
