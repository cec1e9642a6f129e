"""`edgs init SCENE --out DIR`: EDGS initialisation of a scene folder.

Writes DIR/init.ply (3DGS .ply, the scene's world frame), DIR/init.json
({"num_gaussians", "seconds", "config", "matching" (coverage and epipolar distance over the
references), "step0_train" (PSNR and mean alpha of the init rendered at SH degree 0 on
training views), "info" (with "per_reference" stats and "ran_on": serial, or the Dask cluster of
--workers N / --cluster ADDRESS)}) and DIR/init_matches.png (the matches, confidences and coverage of
the first reference view). All writes are atomic.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def add_parser(subparsers) -> None:
    from edgs.init.config import (MATCHERS, NEIGHBOUR_DISTANCES, REFERENCE_SELECTIONS, SAMPLING_MODES, SH_REST_MODES,
                                  ALPHA_BOOSTS, InitConfig)

    d = InitConfig()
    p = subparsers.add_parser("init", help="EDGS dense initialisation: scene folder -> init.ply")
    p.add_argument("scene", help="scene folder (COLMAP, NeRF-synthetic, transforms.json, LLFF)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--format", default=None, help="force the scene format (default: detect it)")
    p.add_argument("--data-factor", type=int, default=None,
                   help="image downscale factor (default: 1, or the largest images_N/ of a COLMAP / LLFF scene "
                        "without images/)")
    p.add_argument("--test-every", type=int, default=8, help="hold out every N-th view (not used for init)")
    p.add_argument("--matcher", choices=MATCHERS, default=d.matcher, help="dense matcher")
    p.add_argument("--refs", type=int, default=d.num_references, help="reference-view budget")
    p.add_argument("--neighbours", type=int, default=d.num_neighbours, help="nearest neighbours per reference")
    p.add_argument("--distance", choices=NEIGHBOUR_DISTANCES, default=d.neighbour_distance, help="camera distance")
    p.add_argument("--reference-selection", choices=REFERENCE_SELECTIONS, default=d.reference_selection,
                   help="how a reference budget below the training views picks them")
    p.add_argument("--samples", type=int, default=d.samples_per_reference, help="points sampled per reference")
    p.add_argument("--match-max-side", type=int, default=None, help="matcher working resolution (longest side, px; default: the training resolution)")
    p.add_argument("--pixelmap-max-side", type=int, default=None,
                   help="pixelmap_dis: pixelmap on images reduced to this longest side (px), its flow scaled up "
                        "for the DIS refinement; faster, fewer matches (default: the working resolution)")
    p.add_argument("--tau-corr", type=float, default=d.tau_corr, help="confidence threshold")
    p.add_argument("--tau-proj-ndc", type=float, default=d.tau_proj_ndc, help="reprojection threshold (NDC units)")
    p.add_argument("--tau-proj-px", type=float, default=None, help="reprojection threshold in pixels (default: from --tau-proj-ndc)")
    p.add_argument("--no-confidence-filter", action="store_true", help="ablation: keep matches below --tau-corr")
    p.add_argument("--no-reprojection-filter", action="store_true", help="ablation: keep points beyond tau_proj")
    p.add_argument("--sampling", choices=SAMPLING_MODES, default=d.sampling,
                   help="uniform over passing pixels (the paper) or proportional to confidence")
    p.add_argument("--multiview", action="store_true", help="multi-view refinement of points matched in several neighbours")
    p.add_argument("--sh", dest="fit_sh", action=argparse.BooleanOptionalAction, default=d.fit_sh,
                   help="fit the higher SH bands to the reference's and its neighbours' colours (the paper; "
                        "default: off, DC colour only)")
    p.add_argument("--sh-rest-mode", choices=SH_REST_MODES, default=d.sh_rest_mode,
                   help="residual: higher SH bands fitted to what the reference colour leaves; paper: the supplement's")
    p.add_argument("--scale-k", type=float, default=d.scale_k, help="sigma <= k * depth / focal_px")
    p.add_argument("--scale-knn", type=float, default=d.scale_knn,
                   help="sigma = min(pixel rule, this x RMS distance to the 3 nearest points); 0 = pixel rule only")
    p.add_argument("--no-alpha-mask", action="store_true",
                   help="also sample the background of RGBA images and keep points outside the visual hull")
    p.add_argument("--fill-holes", type=float, default=d.fill_holes,
                   help="relative density of samples on unmatched pixels, depth chosen by the colours of the "
                        "nearest views (0 = the paper: none)")
    p.add_argument("--fill-colour-tolerance", type=float, default=d.fill_colour_tolerance,
                   help="mean |RGB| difference under which a view agrees with a hole sample")
    p.add_argument("--fill-flat-tolerance", type=float, default=d.fill_flat_tolerance,
                   help="hole samples on colour flatter than this (RGB std over 9x9 px) get splats as wide as "
                        "the samples are apart (the kNN cap alone); 0 = the pixel rule on every hole sample")
    p.add_argument("--fill-views", type=int, default=d.fill_views,
                   help="then fill the pixels no initial point covers in up to N other training views, the least "
                        "covered first (0 = off)")
    p.add_argument("--free-space-fraction", type=float, default=d.free_space_fraction,
                   help="drop matched points that this share (and >= 2) of the training views see in front of "
                        "other references' surface in another colour (0 = off, the paper)")
    p.add_argument("--colour-views", type=int, default=d.colour_views,
                   help="render the init into up to N training views and give each Gaussian the mean colour they "
                        "show at its centre, instead of its reference pixel's (0 = off, the paper)")
    p.add_argument("--alpha-target", type=float, default=d.alpha_target,
                   help="with --colour-views: widen the Gaussians where the rendered alpha at their centre is below "
                        "this (or make them more opaque, --alpha-boost opacity), by at most --alpha-max-boost (0 = off)")
    p.add_argument("--alpha-max-boost", type=float, default=d.alpha_max_boost,
                   help="the most the alpha boost multiplies a Gaussian's layers (opacity) or area (scale) by")
    p.add_argument("--alpha-boost", choices=ALPHA_BOOSTS, default=d.alpha_boost,
                   help="what the alpha boost raises")
    p.add_argument("--max-colour-spread", type=float, default=d.max_colour_spread,
                   help="with --colour-views: drop the Gaussians whose colours in the views that see them spread "
                        "more than this (standard deviation, RGB in [0, 1]): floaters (0 = off)")
    p.add_argument("--colour-refine-passes", type=int, default=d.colour_refine_passes,
                   help="with --colour-views: then move each colour N times by the mean residual (image - render) "
                        "at its centre in those views (0 = off)")
    p.add_argument("--tau-epipolar-px", type=float, default=d.tau_epipolar_px,
                   help="also reject matches farther than this from their epipolar line (px); 0 = off (the paper)")
    p.add_argument("--consistency-views", type=int, default=d.consistency_views,
                   help="reject matches whose points the N nearest other training views see in another colour "
                        "(0 = off, the paper)")
    p.add_argument("--consistency-tolerance", type=float, default=d.consistency_tolerance,
                   help="mean |RGB| difference (3x3 blurred) under which a check view agrees with a match")
    p.add_argument("--consistency-fraction", type=float, default=d.consistency_fraction,
                   help="share of the check views that see a match and must agree with it")
    p.add_argument("--consistency-max-angle", type=float, default=d.consistency_max_angle,
                   help="a check view votes only where its ray to the point is within this angle (degrees) of "
                        "the reference's")
    p.add_argument("--quality-views", type=int, default=8,
                   help="training views rendered from the init for its step-0 PSNR and mean alpha in init.json")
    p.add_argument("--roma-weights", default=None, help="roma_outdoor.pth (default: $EDGS_ROMA_WEIGHTS or the torch hub cache)")
    p.add_argument("--dinov2-weights", default=None, help="dinov2_vitl14_pretrain.pth (default: $EDGS_DINOV2_WEIGHTS or the torch hub cache)")
    p.add_argument("--point-cloud", default=None, help=".ply with colours used instead of matching (default: none, dense matching)")
    p.add_argument("--device", default=d.device, help="torch device of the matcher (RoMa)")
    p.add_argument("--seed", type=int, default=d.seed, help="random seed of sampling (and of k-means reference selection)")
    p.add_argument("--workers", type=int, default=d.workers,
                   help="match and triangulate the references on a local Dask cluster of N worker processes "
                        "(same result; needs pip install 'edgs[cluster]'; default: in this process)")
    p.add_argument("--cluster", default=d.cluster, metavar="ADDRESS",
                   help="run them on an existing Dask scheduler instead, e.g. tcp://host:8786 (the scene must "
                        "be at the same path on every worker; docs/scaling.md)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run_init)


def config_from_args(args: argparse.Namespace):
    from edgs.init.config import InitConfig

    matcher = "pointcloud" if args.point_cloud and args.matcher == InitConfig().matcher else args.matcher
    return InitConfig(
        num_references=args.refs, num_neighbours=args.neighbours, neighbour_distance=args.distance,
        reference_selection=args.reference_selection,
        matcher=matcher, match_max_side=args.match_max_side, pixelmap_max_side=args.pixelmap_max_side,
        roma_weights=args.roma_weights, dinov2_weights=args.dinov2_weights, point_cloud=args.point_cloud,
        tau_corr=args.tau_corr, tau_proj_ndc=args.tau_proj_ndc, tau_proj_px=args.tau_proj_px,
        use_confidence_filter=not args.no_confidence_filter, use_reprojection_filter=not args.no_reprojection_filter,
        sampling=args.sampling, samples_per_reference=args.samples, multiview_refine=args.multiview,
        fit_sh=args.fit_sh, sh_rest_mode=args.sh_rest_mode, scale_k=args.scale_k,
        scale_knn=args.scale_knn if args.scale_knn else None, use_alpha_mask=not args.no_alpha_mask,
        fill_holes=args.fill_holes, fill_colour_tolerance=args.fill_colour_tolerance,
        fill_flat_tolerance=args.fill_flat_tolerance or None, fill_views=args.fill_views,
        free_space_fraction=args.free_space_fraction, colour_views=args.colour_views,
        alpha_target=args.alpha_target or None, alpha_max_boost=args.alpha_max_boost, alpha_boost=args.alpha_boost,
        max_colour_spread=args.max_colour_spread or None, colour_refine_passes=args.colour_refine_passes,
        tau_epipolar_px=args.tau_epipolar_px or None, consistency_views=args.consistency_views,
        consistency_tolerance=args.consistency_tolerance, consistency_fraction=args.consistency_fraction,
        consistency_max_angle=args.consistency_max_angle,
        device=args.device, seed=args.seed,
        workers=args.workers, cluster=args.cluster,
    )


def save_match_plot(path: Path, scene, preview: dict) -> None:
    """PNG (atomic): reference image with the sampled pixels, each neighbour, its confidence and warp
    (preview: InitResult.preview)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from edgs.io.files import save_figure

    nbs = preview["neighbours"]
    fig, axes = plt.subplots(1 + len(nbs), 3, figsize=(12, 3.2 * (1 + len(nbs))), squeeze=False)
    _plot_reference_row(axes[0], scene, preview)
    for row, (j, warp, conf) in enumerate(zip(nbs, preview["warps"], preview["confidences"]), start=1):
        _plot_neighbour_row(axes[row], scene.cameras[j], scene.image(j), warp, conf)
    for ax in axes.ravel():
        ax.set_xticks([]), ax.set_yticks([])
    fig.tight_layout()
    save_figure(fig, path, dpi=80)


def _plot_reference_row(axes, scene, preview: dict) -> None:
    """The reference with its samples, the best confidence over neighbours (H, W) and the matched pixels."""
    ref = preview["reference"]
    cam = scene.cameras[ref]
    axes[0].imshow(scene.image(ref))
    pix = preview["sampled_pixels"]
    axes[0].scatter(pix % cam.width + 0.5, pix // cam.width + 0.5, s=0.2, c="w", alpha=0.5)
    axes[0].set_title(f"reference {cam.name} + {len(pix)} samples")
    best = np.max(np.stack(preview["confidences"]), axis=0)
    axes[1].imshow(best, vmin=0, vmax=1, cmap="viridis")
    axes[1].set_title("max confidence over neighbours")
    covered = preview.get("covered")
    if covered is None:
        axes[2].axis("off")
        return
    shade = scene.image(ref)[..., :3] * 0.35
    shade[covered.reshape(cam.height, cam.width)] = (0.2, 0.9, 0.3)
    axes[2].imshow(shade)
    st = preview.get("stats", {})
    axes[2].set_title(f"matched (green): {100 * st.get('coverage', covered.mean()):.0f} %, epipolar "
                      f"{st.get('epipolar_median_px', float('nan')):.2f} / {st.get('epipolar_p90_px', float('nan')):.2f} px")


def _plot_neighbour_row(axes, nb, image, warp, conf) -> None:
    """One neighbour: its image, the confidence (H, W) and the warp (H, W, 2) in reference pixels."""
    axes[0].imshow(image)
    axes[0].set_title(f"neighbour {nb.name}")
    axes[1].imshow(conf, vmin=0, vmax=1, cmap="viridis")
    axes[1].set_title("confidence (in reference pixels)")
    rgb = np.zeros(warp.shape[:2] + (3,))
    rgb[..., 0] = np.clip(warp[..., 0] / nb.width, 0, 1)
    rgb[..., 1] = np.clip(warp[..., 1] / nb.height, 0, 1)
    rgb[..., 2] = 0.5
    axes[2].imshow(rgb * (conf[..., None] > 0.05))
    axes[2].set_title("warp: R = x / W, G = y / H (confident)")


def run_init(args: argparse.Namespace) -> int:
    from edgs.init.pipeline import initialize
    from edgs.io.files import write_json
    from edgs.io.ply import write_ply
    from edgs.memory import check_init_memory
    from edgs.scene.loaders import load_scene

    config = config_from_args(args)
    config.validate()
    # workers load the images themselves: give them the scene's absolute path
    path = Path(args.scene).resolve() if config.workers or config.cluster else args.scene
    scene = load_scene(path, format=args.format, data_factor=args.data_factor, test_every=args.test_every)
    check_init_memory(scene, config)
    from edgs.scene.scene import resolve_background

    from edgs.init.report import evenly_spaced, render_quality
    from edgs.train.rendering import gaussians_to_params

    background = resolve_background("auto", scene)
    result = initialize(scene, config, progress=not args.quiet, background=background)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "init.ply", result.gaussians)
    step0 = render_quality(gaussians_to_params(result.gaussians, "cpu"), scene,
                           evenly_spaced(scene.train_ids, args.quality_views), background)
    summary = {"num_gaussians": len(result.gaussians), "seconds": dict(result.seconds), "config": config.to_dict(),
               "matching": result.info.get("matching", {}), "step0_train": step0, "info": result.info}
    write_json(out / "init.json", summary)
    if result.preview is not None:
        save_match_plot(out / "init_matches.png", scene, result.preview)
    m = result.info.get("matching", {})
    print(f"edgs init: {len(result.gaussians)} Gaussians in {result.seconds['total']:.1f} s -> {out / 'init.ply'}")
    if m:
        print(f"  coverage {100 * m['coverage']:.1f} % of reference pixels, epipolar distance of accepted matches "
              f"median {m['epipolar_median_px']:.2f} px / p90 {m['epipolar_p90_px']:.2f} px, inconsistent {m.get('inconsistent', 0)}, "
              f"floaters {m.get('floaters', 0)}, filled {m['filled']}"
              + (f", {m['view_filled']} more in {m['views_filled']} other views"
                                        if m.get("views_filled") else ""))
    a = result.info.get("appearance")
    if a:
        print(f"  colours of {a['recoloured']} Gaussians from {a['views']} training views, {a['boosted']} widened "
              f"(or made more opaque) where the init renders see-through, {a.get('colour_floaters', 0)} dropped "
              f"(colours spread > --max-colour-spread)")
    ran_on = result.info.get("ran_on", {})
    if ran_on.get("executor") == "dask":
        print(f"  references matched and triangulated on {ran_on['workers']} Dask workers ({ran_on['scheduler']})")
    print(f"  step-0 render of {len(step0['views'])} training views: PSNR {step0['psnr']:.2f} dB, "
          f"mean alpha {step0['mean_alpha']:.3f}")
    return 0
