"""Export a job store: fused PLY, per-view depth/normal maps (.npy, .pfm, COLMAP .bin) before
and after fusion filtering, and PNG previews.

Layout of --out DIR (stem = image file name without extension; maps at the ORIGINAL image
resolution, float32, scene units, 0 where no depth; normals (H, W, 3), camera frame):
  fused.ply                                   binary PLY: x y z nx ny nz red green blue
  depth/<stem>.npy|.pfm, normal/<stem>.npy|.pfm          filtered: the pixels fusion kept
                                (geometric mask: enough agreeing views; photometric mask: cost
                                confidence >= fusion.min_cost_confidence)
  depth_raw/<stem>.npy|.pfm, normal_raw/<stem>.npy|.pfm  final PatchMatch stage, unfiltered
  confidence/<stem>.npy|.pfm    per-pixel confidence in [0, 1] (final cost x geometric agreement,
                                as fusion stored it; only for views fused by the job)
  colmap/  COLMAP dense workspace: images/, sparse/ (text, PINHOLE), stereo/fusion.cfg,
           stereo/{depth,normal}_maps/<name>.{photometric,geometric}.bin (raw, filtered)
  preview/<stem>_depth.png, <stem>_depth_raw.png, <stem>_normal.png   colours span the 2nd-98th
           percentile of each map's valid depths (or --depth-range LO,HI); the colour bar shows it
Example: patchflow export out/job.zarr --out out/export --formats ply,npy,png
The export itself is `service.job.export.export_store` (callable without the command line).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.export import FORMATS, export_store, parse_formats


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("store", help="job store directory (the spec's output.store)")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--formats", default=",".join(FORMATS),
                        help=f"comma-separated subset of {','.join(FORMATS)} (default: all)")
    parser.add_argument("--views", default=None,
                        help="comma-separated view indices to export maps of (default: every view with maps)")
    parser.add_argument("--stage", type=int, default=None, help="stage whose maps to export (default: the final one)")
    parser.add_argument("--depth-range", metavar="LO,HI", default=None,
                        help="depth range (scene units) the PNG previews colour over (default: the "
                        "2nd-98th percentile of each map's valid depths)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    from patchflow.storage.store import JobStore

    formats = parse_formats(args.formats)
    path = Path(args.store)
    if not path.is_dir():
        raise PatchflowInputError("no job store here", path=str(path))
    store = JobStore.open(path, read_only=True)
    views = None
    if args.views:
        try:
            views = [int(x) for x in args.views.split(",") if x.strip()]
        except ValueError:
            raise PatchflowInputError(f"expected comma-separated integers, got {args.views!r}", field="--views") from None
    depth_range = None
    if args.depth_range:
        try:
            lo, hi = (float(x) for x in args.depth_range.split(","))
        except ValueError:
            raise PatchflowInputError(f"expected LO,HI, got {args.depth_range!r}", field="--depth-range") from None
        if not (0 <= lo < hi and np.isfinite(hi)):
            raise PatchflowInputError(f"need 0 <= LO < HI, got {args.depth_range!r}", field="--depth-range")
        depth_range = (lo, hi)
    summary = export_store(store, args.out, formats, views=views, stage=args.stage, progress=not args.quiet,
                           depth_range=depth_range)
    for w in summary["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    files = ", ".join(f"{k}: {n}" for k, n in summary["files"].items())
    pts = f", {summary['points']} points" if "points" in summary else ""
    print(f"exported {summary.get('views', 0)} views (stage {summary['stage']}){pts} to {summary['out']} ({files})")
    if "points" in summary:
        from patchflow.service.job.fusion_step import cloud_warnings

        for w in cloud_warnings(store):
            print(f"warning: {w}", file=sys.stderr)
    if "density" in summary:
        d = summary["density"]
        print(f"pixels with depth: raw {100 * d['raw']:.1f} %, filtered {100 * d['filtered']:.1f} % "
              "(depth_raw/ vs depth/)")
    return 0
