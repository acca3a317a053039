"""Evaluate a fused cloud or per-view depth maps against ground truth.

Cloud (ETH3D-style accuracy / completeness / F1 at each threshold, scene units):
  patchflow eval --cloud fused.ply --gt-cloud gt.ply --thresholds 0.02,0.05 --json out.json
Either side may be a mesh (a PLY/OBJ/OFF/STL with faces): it is sampled uniformly over its area
(--mesh-samples points, default as many as the other side has, at least 100000):
  patchflow eval --cloud job.mesh.ply --gt-cloud gt.ply
Depth maps, matched by file stem (.npy, .pfm, COLMAP .bin, 16-bit .png); a ground-truth pixel
without a prediction counts as a miss; predictions are resized (nearest) to the gt grid:
  patchflow eval --depth-dir export/depth --gt-depth-dir scene/depth_gt --gt-scale 0.001
(--gt-scale 0.001: HoloLens depth_gt is uint16 millimetres, predictions in metres.)
Given an export folder (or its depth/ folder next to depth_raw/), both the raw maps (depth_raw/,
final PatchMatch stage) and the filtered ones (depth/, the pixels fusion kept) are scored, side
by side: filtering gives up completeness for accuracy.
  patchflow eval --depth-dir export --gt-depth-dir scene/depth_gt --gt-scale 0.001
The reading and scoring are `service/learning/evaluation.py`'s (callable without the command line).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


from patchflow.service.errors import PatchflowInputError
from patchflow.service.learning.evaluation import depth_dirs, eval_cloud, eval_depth

def configure(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("point cloud")
    g.add_argument("--cloud", help="reconstructed cloud (.ply, or .npy (M, 3)); a mesh file (PLY/OBJ with "
                   "faces) is sampled uniformly over its area")
    g.add_argument("--gt-cloud", help="ground-truth cloud (.ply, .pcd, .xyz via Open3D, or .npy), or a mesh "
                   "(PLY/OBJ/OFF/STL with faces, sampled uniformly)")
    g.add_argument("--mesh-samples", type=int, default=0,
                   help="points sampled on a mesh given as --cloud/--gt-cloud (0: as many as the other "
                   "side has points, at least 100000)")
    g.add_argument("--thresholds", default="0.02,0.05", help="distance thresholds, scene units (default 0.02,0.05)")
    g.add_argument("--max-points", type=int, default=0,
                   help="randomly keep at most this many points of each cloud (0: all)")
    d = parser.add_argument_group("depth maps")
    d.add_argument("--depth-dir", help="folder of predicted depth maps, or a `patchflow export` folder "
                   "(scores depth_raw/ and depth/)")
    d.add_argument("--gt-depth-dir", help="folder of ground-truth depth maps (same stems)")
    d.add_argument("--gt-scale", type=float, default=1.0, help="multiply gt values by this (0.001: mm -> m)")
    d.add_argument("--pred-scale", type=float, default=1.0, help="multiply predicted values by this")
    d.add_argument("--depth-thresholds", default="0.01,0.02,0.05",
                   help="absolute depth error thresholds, scene units after scaling")
    d.add_argument("--rel-thresholds", default="0.01,0.02,0.05", help="relative depth error thresholds")
    parser.add_argument("--json", help="also write the metrics as JSON here")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="patchflow eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    configure(p)
    return p


def format_cloud_table(res: dict) -> str:
    lines = [f"cloud: {res['num_pred']} points vs {res['num_gt']} ground-truth points",
             f"{'threshold':>10} {'accuracy %':>11} {'completeness %':>15} {'F1':>7}"]
    for t, r in res["thresholds"].items():
        lines.append(f"{t:>10} {100 * r['accuracy']:>11.2f} {100 * r['completeness']:>15.2f} {100 * r['f1']:>7.2f}")
    return "\n".join(lines)


def format_depth_table(res: dict) -> str:
    lines = [f"depth: {res['num_views']} views, {res['num_gt_pixels']} gt pixels",
             f"  completeness      {100 * res['completeness']:.2f} %",
             f"  AbsRel            {res['abs_rel']:.5f}",
             f"  median abs error  {res['median_abs_error']:.5g}",
             f"  mean abs error    {res['mean_abs_error']:.5g}",
             f"  RMSE              {res['rmse']:.5g}"]
    for t, f in res["within"].items():
        lines.append(f"  |err| < {t:<9} {100 * f:.2f} % of gt pixels")
    for t, f in res["within_rel"].items():
        lines.append(f"  |err|/gt < {t:<6} {100 * f:.2f} % of gt pixels")
    if res.get("missing_predictions"):
        lines.append(f"  {len(res['missing_predictions'])} gt maps without a prediction (not counted)")
    return "\n".join(lines)


def format_raw_filtered_table(raw: dict, filtered: dict) -> str:
    """Raw and filtered depth metrics side by side."""
    rows = [("completeness %", 100 * raw["completeness"], 100 * filtered["completeness"], ".2f"),
            ("AbsRel", raw["abs_rel"], filtered["abs_rel"], ".5f"),
            ("median abs error", raw["median_abs_error"], filtered["median_abs_error"], ".5g"),
            ("mean abs error", raw["mean_abs_error"], filtered["mean_abs_error"], ".5g")]
    rows += [(f"|err| < {t} %", 100 * raw["within"][t], 100 * filtered["within"][t], ".2f") for t in raw["within"]]
    rows += [(f"|err|/gt < {t} %", 100 * raw["within_rel"][t], 100 * filtered["within_rel"][t], ".2f")
             for t in raw["within_rel"]]

    def precision(r: dict, t: str) -> float:  # of the predicted pixels (with gt), within t
        return 100 * r["within"][t] / r["completeness"] if r["completeness"] > 0 else 0.0

    rows += [(f"accuracy < {t} %", precision(raw, t), precision(filtered, t), ".2f") for t in raw["within"]]
    lines = [f"depth: {filtered['num_views']} views, {filtered['num_gt_pixels']} gt pixels; raw = depth_raw/ "
             "(final stage), filtered = depth/ (kept by fusion)",
             f"  {'':<20} {'raw':>10} {'filtered':>10}"]
    lines += [f"  {name:<20} {a:>10{fmt}} {b:>10{fmt}}" for name, a, b, fmt in rows]
    lines.append("  (|err| rows count a missing prediction as a miss; AbsRel, errors and 'accuracy' "
                 "(predicted pixels within the threshold) are over predicted pixels)")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    want_cloud = bool(args.cloud or args.gt_cloud)
    want_depth = bool(args.depth_dir or args.gt_depth_dir)
    if not (want_cloud or want_depth):
        raise PatchflowInputError("give --cloud and --gt-cloud, or --depth-dir and --gt-depth-dir")
    if want_cloud and not (args.cloud and args.gt_cloud):
        raise PatchflowInputError("cloud evaluation needs both --cloud and --gt-cloud",
                                  field="--gt-cloud" if args.cloud else "--cloud")
    if want_depth and not (args.depth_dir and args.gt_depth_dir):
        raise PatchflowInputError("depth evaluation needs both --depth-dir and --gt-depth-dir",
                                  field="--gt-depth-dir" if args.depth_dir else "--depth-dir")
    out: dict = {}
    if want_cloud:
        out["cloud"] = eval_cloud(args.cloud, args.gt_cloud, thresholds=args.thresholds,
                                  mesh_samples=args.mesh_samples, max_points=args.max_points)
        print(format_cloud_table(out["cloud"]), flush=True)
    if want_depth:
        dirs = depth_dirs(args.depth_dir)
        opts = dict(gt_scale=args.gt_scale, pred_scale=args.pred_scale, depth_thresholds=args.depth_thresholds,
                    rel_thresholds=args.rel_thresholds)
        if "raw" in dirs:
            out["depth"] = eval_depth(dirs["filtered"], args.gt_depth_dir, **opts)
            out["depth_raw"] = eval_depth(dirs["raw"], args.gt_depth_dir, **opts)
            print(format_raw_filtered_table(out["depth_raw"], out["depth"]), flush=True)
        else:
            out["depth"] = eval_depth(args.depth_dir, args.gt_depth_dir, **opts)
            print(format_depth_table(out["depth"]), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
        print(f"metrics written to {args.json}", file=sys.stderr)
    return 0
