# `appliance show`: render a scan file as a colour-mapped height image (PNG).
from __future__ import annotations

import argparse
from pathlib import Path

from appliance.imaging.render import COLORMAPS, height_image, save_png
from appliance.imaging.repair import repair_scan
from appliance.scanfile import read_scan


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "show", help="render a scan file as a height image (PNG)",
        description="Render SCAN.npz as a colour-mapped height image: missing pixels magenta, a scale bar "
                    "in mm, the colour legend, rows (x, along the belt) down and columns (y, across) right, "
                    "drawn at the true aspect ratio of the scan's pitches.")
    p.add_argument("scan", metavar="SCAN.npz", help="scan file (raw scanner frame or repaired system frame)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png", help="image to write")
    p.add_argument("--z-range", nargs=2, type=float, metavar=("MIN_MM", "MAX_MM"),
                   help="fixed colour range in mm (default: the scan's own range)")
    p.add_argument("--colormap", choices=sorted(COLORMAPS), default="turbo")
    p.add_argument("--px-per-mm", type=float, default=None,
                   help="screen pixels per mm (default: the longer side about 720 px)")
    p.add_argument("--repair", action="store_true", help="repair into the system frame before rendering")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    scan = read_scan(args.scan)
    if args.repair:
        scan = repair_scan(scan)
    img, _ = height_image(scan, z_range_mm=tuple(args.z_range) if args.z_range else None,
                          colormap=args.colormap, px_per_mm=args.px_per_mm, title=Path(args.scan).name)
    out = save_png(args.output, img)
    print(f"wrote {out} ({img.shape[1]} x {img.shape[0]} px)")
    return 0
