"""Configuration of the EDGS initialisation (one dataclass, defaults = the paper's).

Thresholds are in pixels of the training images. The paper's reprojection threshold
tau_proj = 0.01 is an L1 error in NDC units ([-1, 1] across the image). One NDC unit is
width / 2 pixels, so 0.01 NDC ~ 0.005 * width px (2 px at 400 px, 6.2 px at 1237 px).
We apply it to the Euclidean pixel error in each view (L2 <= L1, so it is never looser
than the paper's): ``tau_proj_px = tau_proj_ndc * max(width, height) / 2`` of the
reference view unless `tau_proj_px` is given explicitly.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from edgs.errors import EdgsError

MATCHERS = ("pixelmap_dis", "dis", "roma", "pointcloud")
NEIGHBOUR_DISTANCES = ("frobenius", "scale_aware")
REFERENCE_SELECTIONS = ("farthest", "kmeans")
SAMPLING_MODES = ("uniform", "confidence")
SH_REST_MODES = ("residual", "paper")
ALPHA_BOOSTS = ("opacity", "scale")


@dataclass
class InitConfig:
    """EDGS initialisation settings.

    Reference views and neighbours:
        num_references: reference-view budget (paper: up to 180); every training view
            is a reference when there are fewer.
        num_neighbours: J nearest neighbours matched per reference (paper: 2).
        neighbour_distance: "scale_aware" (viewing-direction angle in radians plus
            camera-centre distance / scene radius; invariant to the world's scale and
            measured to cover more of the surface, see docs/performance.md) or
            "frobenius" (the paper's: Euclidean distance of flattened world-to-camera
            matrices, whose behaviour changes with the units of the scene).
        reference_selection: how a budget below the training views picks them, in that
            distance's descriptor space: "kmeans" (the camera nearest each k-means centroid)
            or "farthest" (farthest-point sampling: the ends of a capture first; a better
            step 0 and a worse end on dtu_scan24, docs/results.md "References by
            farthest-point sampling").
    Matching:
        matcher: "pixelmap_dis" (offline default), "dis", "roma" or "pointcloud".
        match_max_side: working resolution of the matcher (longest side, px);
            None = the training resolution.
        pixelmap_max_side: "pixelmap_dis" only: run pixelmap on the images reduced to this longest
            side (px) and scale its flow up; the DIS refinement stays at the working resolution. pixelmap's
            time hardly follows the pixels, and it loses matches: at the bench budget 256 px gave dtu_scan24 (384 px) matching 23.1 -> 16.7 s,
            coverage 0.51 -> 0.44, step 0 18.24 -> 18.17 dB, fern (504 px) 19.8 -> 11.7 s, coverage
            0.54 -> 0.51, step 0 19.49 -> 19.04 dB (docs/results.md). None (default) = the working size.
        roma_weights, dinov2_weights: weight files for RoMa (or EDGS_ROMA_WEIGHTS /
            EDGS_DINOV2_WEIGHTS, or the torch hub cache).
        point_cloud: .ply with colours used instead of matching ("pointcloud").
    Sampling (paper Sec. 3.4):
        tau_corr: confidence threshold (paper 0.05).
        tau_proj_ndc / tau_proj_px: reprojection threshold, see the module docstring.
        tau_epipolar_px: a match must also lie within this distance (px) of its
            epipolar line in the neighbour (the known poses). Default 0.5: on fern and
            dtu_scan24 the accepted matches had a median of 0.13-0.46 px but a 90th
            percentile of 0.7-2.3 px under the reprojection test alone (the two-view DLT
            error is about half the epipolar distance, so tau_proj admits ~4-5 px); the
            tail is what blurred the init. None = off (the paper).
        use_confidence_filter, use_reprojection_filter, sampling: ablation switches
            ("uniform" = the paper, "confidence" = proportional to confidence).
        samples_per_reference: M (paper 20k).
        use_alpha_mask: sample only pixels with alpha > 0.5 when the scene's images have
            an alpha channel (NeRF-synthetic): the background is not a surface, and its
            flat colour matches anywhere, so its triangulated points land in front of the
            object. Points that then project onto the background of any training view
            (outside the visual hull) are dropped too. Not in the paper.
        consistency_views: check every passing match in this many of the reference's nearest
            other training views (edgs/init/consistency.py): its point must land on a colour
            within `consistency_tolerance` (mean |RGB|, 3x3 box-blurred) of the reference's in
            at least `consistency_fraction` of the views that see it (within
            `consistency_max_angle` degrees of the reference's ray: farther views see other
            sides and occluders); rejected pixels count as
            unmatched (hole filling may fill them). Default 16 views, tolerance 0.1, fraction
            0.5: step-0 PSNR of the test views at the bench budget dtu_scan24 14.52 -> 15.14 dB,
            fern 18.93 -> 19.42 (docs/results.md). 0 = off (the paper).
        fill_holes: density (relative to the matched samples) of extra samples drawn
            from the reference's pixels that no neighbour matched (textureless walls,
            sky, backdrops). Each gets a few candidate depths (the nearest matched
            pixel's, x0.8 and x1.25, quantiles of the matched depths); the candidate that
            the reference's `fill_gate_views` nearest training views see in the most
            similar colour (mean |RGB| difference below `fill_colour_tolerance`), without
            hiding matched surface in any of them, wins; samples that no candidate
            explains are dropped (edgs/init/holes.py). Kept samples get the reference
            colour (DC only) and a sigma 1/sqrt(fill_holes) times larger. Default 0.25
            (with tau_epipolar_px 0.5: dtu_scan24 25.44 -> 25.78 dB, fern 25.49 -> 25.71 dB
            at the bench budget, docs/results.md). 0 = the paper (unmatched pixels get
            nothing).
        fill_flat_tolerance: hole samples on flat colour (RGB standard deviation over the
            9 x 9 px box around the pixel, averaged over channels, below this) keep only the
            kNN limit on their sigma (scale_knn x the RMS distance to the 3 nearest initial
            points) instead of min(pixel rule, kNN): a uniform region can take splats as
            wide as the samples are apart without blurring anything, and a sparse speckle of
            small splats leaves it half transparent (the white backdrop of dtu_scan24).
            Default 0.05 (bench budget, seed-matched, 2000 steps: dtu_scan24 27.16 -> 27.26 dB
            and 27.14 -> 27.55 with a second view order, reaching the 3DGS final at step ~396
            instead of ~449; fern 25.99 -> 25.99 with its first steps ~20 % costlier, lego unchanged;
            docs/results.md). None = the
            pixel rule on every hole sample.
        fill_views: after the references' hole filling, up to this many other training views
            get hole samples on the pixels no initial point covers, the view with the most
            uncovered pixels first, while one has >= 2 % of its pixels uncovered
            (edgs/init/coverage.py): the capture's ends that the references miss. Default 16
            (bench budget, dtu_scan24: step-0 test PSNR 14.21 -> 15.53 dB with 15 views filled;
            fern and lego unchanged; docs/results.md). 0 = off.
        free_space_fraction: once every reference is matched, drop the matched points that at
            least 2 and this share of the training views (up to fill_gate_views of them) condemn:
            there the point would hide a surface that other references matched farther away
            (by > 5 % of its depth) and the view sees another colour (> consistency_tolerance)
            (edgs/init/consistency.py); their pixels go to the hole gate. Default 0.25 (bench
            budget, dtu_scan24: step 0 15.53 -> 16.17 dB, the 3DGS final reached 8-24 steps
            earlier, final -0.15 / +0.01 dB over two view orders; fern step 0 +0.15; lego
            unchanged; docs/results.md). 0 = off (the paper).
        colour_views: after the union, render the init into up to this many training views (evenly
            spaced) and give every Gaussian seen in >= 2 of them the mean colour those images show at its
            centre as its DC colour, instead of its reference pixel's (edgs/init/appearance.py). 0 = off
            (the paper: DC from the reference). Default 24 (bench budget, step-0 test PSNR with the
            alpha boost below, before the two steps after it, at 48 views: dtu_scan24 16.17 -> 17.86 dB,
            fern 19.13 -> 19.28, lego 22.35 -> 22.48; with all steps, 24 instead of 48 views: dtu_scan24
            18.24 -> 18.20 dB in half the time of the stage, fern (17 training views) unchanged;
            docs/results.md).
        alpha_target, alpha_max_boost, alpha_boost: with colour_views, where the init's rendered alpha at
            a Gaussian's centre (in the views that see it) is below alpha_target, its footprint grows e
            times in area ("scale"), e = log(1 - alpha_target) / log(1 - alpha) clipped to
            [1, alpha_max_boost] per view and averaged, or its opacity o becomes 1 - (1 - o)^e
            ("opacity"). Default 0.99, 4, "scale". None = off.
        max_colour_spread: with colour_views, drop the Gaussians whose colours in the views that see them
            have a standard deviation (per channel, mean over RGB) above this: floaters, seen in front of
            one thing in some views and of another in the rest. Default 0.2 (step 0 at the bench budget,
            without the refinement below: dtu_scan24 17.86 -> 17.92 dB, fern 19.28 -> 19.32, lego 22.48 ->
            22.53; docs/results.md). None = off.
        colour_refine_passes: with colour_views, then this many times render the init into the same views
            and move each DC colour by the mean residual (image - render) at its centre over the views that
            see it (clipped to [0, 1]): the blend of neighbours, transparency and background corrected
            towards the images. Default 1 (step 0 at the bench budget, both steps: dtu_scan24 17.86 ->
            18.24 dB, fern 19.28 -> 19.49, lego 22.48 -> 22.56; the curve from step 100 on within 0.15 dB,
            the finals within 0.03 dB; docs/results.md). 0 = off.
        multiview_refine: re-solve points that pass in several neighbours over all their
            views (DLT + Gauss-Newton on the pixel error). Off by default: on generated
            scenes it did not improve accuracy (94.5 % vs 94.7 % of points within 0.5 %
            of the extent) and cost ~20 % more time (docs/performance.md).
    Per-point parameters:
        fit_sh: least-squares SH fit of the higher bands to the reference's and its neighbours'
            colours (the paper). Off by default (DC only): EDGS runs train every band from step 0
            (strategy.edgs.sh_degree_interval), and there the bands fitted from 2-3 views mislead the
            held-out views (step 0 at the bench budget: dtu_scan24 18.20 -> 18.04 dB, fern 19.49 ->
            19.22, lego 22.49 -> 22.26) and slowed fern and lego over the first 300 steps (by up to 0.2
            dB), while they sped up dtu_scan24 (+0.1 to +0.3 dB); docs/results.md. sh_degree: 3.
        sh_rest_mode: "residual" (DC from the reference pixel, higher bands fitted by
            min-norm least squares to what DC leaves unexplained) or "paper" (the
            supplement: full pseudo-inverse fit, index 0 then replaced by the reference
            colour).
        dc_from_reference: DC from the reference pixel (else from the fit).
        scale_k: isotropic sigma = scale_k * depth / focal_px (world units), i.e. k
            pixels at the reference view. Default 2: about the spacing of the samples of
            one reference (sqrt(passing pixels / M) ~ 1.6-2.5 px at the paper's density),
            the 3DGS rule of sigma ~ neighbour distance; best of k = 0.5/1/2/4 in a short
            training (docs/performance.md, "Initialisation").
        scale_knn: when set, sigma = min(the k-pixel rule, scale_knn x the RMS distance
            to the 3 nearest initial points): many references' samples overlap, and the
            pixel rule alone blurs the dense union (lego: init 15.3 dB at k = 2, 22.0 dB
            with scale_knn = 0.5; neutral on fern and the generated scene). None = the
            pixel rule alone.
        opacity: initial opacity (0.5).
        seed: random seed of sampling and of k-means reference selection (each reference samples from its own
            stream, derived from the seed and the reference's view index).
    Scale-out (docs/scaling.md; the result is the same, bit for bit, wherever it runs):
        workers: run the per-reference matching and triangulation on a local Dask cluster
            of this many worker processes (1 thread each); 0 = in this process.
        cluster: address of an existing Dask scheduler ("tcp://host:8786") to run them on
            instead ("" = none); with workers > 0 too, wait until it has that many workers.
    """

    num_references: int = 180
    num_neighbours: int = 2
    neighbour_distance: str = "scale_aware"
    reference_selection: str = "kmeans"
    matcher: str = "pixelmap_dis"
    match_max_side: int | None = None
    pixelmap_quality: str = "low"
    pixelmap_max_side: int | None = None
    roma_weights: str | None = None
    dinov2_weights: str | None = None
    roma_coarse_res: int = 560
    roma_upsample_res: int = 864
    point_cloud: str | None = None
    point_cloud_max_points: int | None = None
    tau_corr: float = 0.05
    tau_proj_ndc: float = 0.01
    tau_proj_px: float | None = None
    tau_epipolar_px: float | None = 0.5
    use_confidence_filter: bool = True
    use_reprojection_filter: bool = True
    sampling: str = "uniform"
    samples_per_reference: int = 20_000
    use_alpha_mask: bool = True
    consistency_views: int = 0
    consistency_tolerance: float = 0.1
    consistency_fraction: float = 0.5
    consistency_max_angle: float = 45.0
    fill_holes: float = 0.25
    fill_colour_tolerance: float = 0.1
    fill_gate_views: int = 48
    fill_flat_tolerance: float | None = 0.05
    fill_views: int = 16
    free_space_fraction: float = 0.25
    colour_views: int = 24
    alpha_target: float | None = 0.99
    alpha_max_boost: float = 4.0
    alpha_boost: str = "scale"
    max_colour_spread: float | None = 0.2
    colour_refine_passes: int = 1
    multiview_refine: bool = False
    fit_sh: bool = False
    sh_degree: int = 3
    sh_rest_mode: str = "residual"
    dc_from_reference: bool = True
    scale_k: float = 2.0
    scale_knn: float | None = 0.5
    opacity: float = 0.5
    seed: int = 0
    device: str = "cpu"
    workers: int = 0
    cluster: str = ""

    def validate(self) -> None:
        """Raise EdgsError for settings that cannot work."""
        checks = [
            (self.matcher in MATCHERS, f"matcher must be one of {MATCHERS}, got {self.matcher!r}"),
            (self.neighbour_distance in NEIGHBOUR_DISTANCES,
             f"neighbour_distance must be one of {NEIGHBOUR_DISTANCES}, got {self.neighbour_distance!r}"),
            (self.reference_selection in REFERENCE_SELECTIONS,
             f"reference_selection must be one of {REFERENCE_SELECTIONS}, got {self.reference_selection!r}"),
            (self.sampling in SAMPLING_MODES, f"sampling must be one of {SAMPLING_MODES}, got {self.sampling!r}"),
            (self.sh_rest_mode in SH_REST_MODES, f"sh_rest_mode must be one of {SH_REST_MODES}"),
            (self.scale_knn is None or self.scale_knn > 0, "scale_knn must be > 0"),
            (self.num_references >= 1, "num_references must be >= 1"),
            (self.num_neighbours >= 1, "num_neighbours must be >= 1"),
            (self.samples_per_reference >= 1, "samples_per_reference must be >= 1"),
            (0 <= self.sh_degree <= 3, "sh_degree must be 0..3"),
            (0.0 < self.opacity < 1.0, "opacity must be in (0, 1)"),
            (self.scale_k > 0, "scale_k must be > 0"),
            (0.0 <= self.fill_holes <= 1.0, "fill_holes must be in [0, 1]"),
            (self.tau_epipolar_px is None or self.tau_epipolar_px > 0, "tau_epipolar_px must be > 0"),
            (self.fill_colour_tolerance > 0, "fill_colour_tolerance must be > 0"),
            (self.fill_gate_views >= 1, "fill_gate_views must be >= 1"),
            (self.fill_views >= 0, "fill_views must be >= 0"),
            (0.0 <= self.free_space_fraction <= 1.0, "free_space_fraction must be in [0, 1]"),
            (self.colour_views >= 0, "colour_views must be >= 0"),
            (self.alpha_target is None or 0.0 < self.alpha_target < 1.0, "alpha_target must be in (0, 1) or None"),
            (self.alpha_max_boost >= 1.0, "alpha_max_boost must be >= 1"),
            (self.colour_refine_passes >= 0, "colour_refine_passes must be >= 0"),
            (self.max_colour_spread is None or self.max_colour_spread > 0, "max_colour_spread must be > 0 or None"),
            (self.alpha_boost in ALPHA_BOOSTS, f"alpha_boost must be one of {ALPHA_BOOSTS}, got {self.alpha_boost!r}"),
            (self.fill_flat_tolerance is None or self.fill_flat_tolerance > 0, "fill_flat_tolerance must be > 0"),
            (self.consistency_views >= 0, "consistency_views must be >= 0"),
            (self.consistency_tolerance > 0, "consistency_tolerance must be > 0"),
            (0.0 < self.consistency_fraction <= 1.0, "consistency_fraction must be in (0, 1]"),
            (0.0 < self.consistency_max_angle <= 180.0, "consistency_max_angle must be in (0, 180]"),
            (self.match_max_side is None or self.match_max_side >= 32, "match_max_side must be >= 32"),
            (self.pixelmap_max_side is None or self.pixelmap_max_side >= 32, "pixelmap_max_side must be >= 32"),
            (self.workers >= 0, "workers must be >= 0"),
            (self.matcher != "pointcloud" or bool(self.point_cloud), "matcher 'pointcloud' needs point_cloud=PATH"),
        ]
        for ok, message in checks:
            if not ok:
                raise EdgsError(f"init config: {message}")
        if self.point_cloud and not Path(self.point_cloud).is_file():
            raise EdgsError(f"{self.point_cloud}: point cloud file not found")

    def reprojection_threshold_px(self, width: int, height: int) -> float:
        """tau_proj in pixels for an image of this size (see the module docstring)."""
        if self.tau_proj_px is not None:
            return float(self.tau_proj_px)
        return float(self.tau_proj_ndc) * max(width, height) / 2.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
