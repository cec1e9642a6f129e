"""`edgs scene info PATH` and `edgs scene make OUT` sub-commands."""
from __future__ import annotations

import argparse
import json
import sys

from edgs.scene.formats import FORMATS


def add_parser(subparsers) -> None:
    scene = subparsers.add_parser("scene", help="inspect scenes or generate a synthetic one")
    sub = scene.add_subparsers(dest="scene_command", metavar="SCENE_COMMAND")
    scene.set_defaults(func=lambda args: (scene.print_help(), 2)[1])

    info = sub.add_parser("info", help="summarise a scene folder (COLMAP, NeRF-synthetic, transforms.json, LLFF)")
    info.add_argument("path", help="scene folder")
    info.add_argument("--format", default=None, choices=list(FORMATS), help="force a format (default: detect it from the folder's contents)")
    info.add_argument("--data-factor", type=int, default=None,
                      help="image downscale factor, using images_N/ when present (default: 1, or the largest "
                           "images_N/ of a COLMAP / LLFF scene without images/)")
    info.add_argument("--test-every", type=int, default=8, help="hold out every N-th view when the dataset has no split")
    info.add_argument("--check", action="store_true", help="also decode every image (finds corrupt files)")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=run_info)

    make = sub.add_parser("make", help="render the procedural synthetic scene with analytic ground truth")
    make.add_argument("out", help="output folder")
    make.add_argument("--views", type=int, default=40, help="number of cameras")
    make.add_argument("--width", type=int, default=256, help="image width (px)")
    make.add_argument("--height", type=int, default=192, help="image height (px)")
    make.add_argument("--seed", type=int, default=0, help="random seed of the scene and the cameras")
    make.add_argument(
        "--formats", nargs="+", default=["colmap", "blender"],
        help="layouts to write: colmap blender transforms llff (space or comma separated)",
    )
    make.add_argument("--distortion", default=None, help="k1,k2,p1,p2: render COLMAP/transforms images through an OPENCV camera "
                                                                   "(default: none, pinhole images)")
    make.set_defaults(func=run_make)


def run_info(args: argparse.Namespace) -> int:
    from edgs.scene.loaders import load_scene, scene_summary

    scene = load_scene(args.path, format=args.format, data_factor=args.data_factor, test_every=args.test_every)
    if args.check:
        from tqdm import tqdm

        for i in tqdm(range(len(scene.cameras)), desc="decoding images", disable=args.json or None):
            scene.image(i)
            scene._cache.pop(i, None)  # checking only: do not keep every image in memory
    summary = scene_summary(scene)
    if args.json:
        print(json.dumps(summary))
        return 0
    print(f"scene      {summary['root']}")
    print(f"format     {summary['format']}")
    print(f"cameras    {summary['train'] + summary['test']} ({summary['train']} train, {summary['test']} test)")
    print(f"image size {summary['width']}x{summary['height']} (first training view, data factor {summary['data_factor']}, "
          f"from {summary['image_folder'] or '-'}/)")
    print(f"focal      fx={summary['fx']:.3f} fy={summary['fy']:.3f}  principal point ({summary['cx']:.3f}, {summary['cy']:.3f})")
    print(f"points     {summary['points']}")
    print(f"extent     {summary['extent']:.4g} (1.1 x max train-camera distance from their mean)")
    return 0


def run_make(args: argparse.Namespace) -> int:
    from edgs.errors import EdgsError
    from edgs.scene.synthetic import write_scene

    formats = [f for item in args.formats for f in item.split(",") if f]
    distortion = None
    if args.distortion:
        try:
            distortion = tuple(float(x) for x in args.distortion.split(","))
        except ValueError as exc:
            raise EdgsError(f"--distortion: expected k1,k2,p1,p2 numbers, got '{args.distortion}'") from exc
    if min(args.views, args.width, args.height) <= 0:
        raise EdgsError("--views, --width and --height must be positive")
    out = write_scene(args.out, n_views=args.views, width=args.width, height=args.height, seed=args.seed,
                      formats=formats, distortion=distortion)
    print(f"wrote {args.views} views ({args.width}x{args.height}, seed {args.seed}) to {out}: {', '.join(formats)}",
          file=sys.stderr)
    return 0
