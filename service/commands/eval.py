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
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from service.errors import PatchflowInputError

DEPTH_EXTS = (".npy", ".pfm", ".bin", ".png", ".tif", ".tiff", ".exr")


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


def _floats(text: str, field: str) -> list[float]:
    try:
        vals = [float(x) for x in str(text).split(",") if x.strip()]
    except ValueError:
        raise PatchflowInputError(f"expected comma-separated numbers, got {text!r}", field=field) from None
    if any(v <= 0 for v in vals):
        raise PatchflowInputError(f"thresholds must be positive, got {text!r}", field=field)
    return vals


MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb", ".gltf")


def mesh_faces(path: Path) -> int:
    """Number of faces a mesh file declares (PLY: header only; others: read through Open3D);
    0 for point clouds."""
    suf = path.suffix.lower()
    if suf not in MESH_SUFFIXES:
        return 0
    if suf == ".ply":
        with open(path, "rb") as fh:
            for _ in range(512):
                line = fh.readline().decode("ascii", "replace").strip()
                if not line or line == "end_header":
                    break
                if line.startswith("element face"):
                    try:
                        return int(line.split()[2])
                    except (IndexError, ValueError):
                        return 0
        return 0
    from storage.mesh_io import read_mesh

    try:
        return len(read_mesh(path)[1])
    except ValueError:
        return 0


def read_points(path: str | Path, field: str, mesh_samples: int) -> tuple[np.ndarray, bool]:
    """(points (M, 3) float64, is_mesh): a cloud's points, or `mesh_samples` points sampled
    uniformly over a mesh's area (seed 0)."""
    path = Path(path)
    if not path.is_file():
        raise PatchflowInputError("file not found", path=str(path), field=field)
    if mesh_faces(path) > 0:
        from pipeline.meshing import sample_mesh
        from storage.mesh_io import read_mesh

        try:
            v, f = read_mesh(path)
            return sample_mesh(v, f, mesh_samples, seed=0), True
        except ValueError as err:
            raise PatchflowInputError(f"cannot sample this mesh: {err}", path=str(path), field=field) from None
    return read_cloud(path, field), False


def read_cloud(path: str | Path, field: str) -> np.ndarray:
    """(M, 3) float64 points of a cloud file; PatchflowInputError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise PatchflowInputError("file not found", path=str(path), field=field)
    if path.suffix.lower() == ".npy":
        pts = np.load(path)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise PatchflowInputError(f"expected an (M, 3) array, got {pts.shape}", path=str(path), field=field)
        return np.asarray(pts[:, :3], dtype=np.float64)
    if path.suffix.lower() == ".ply":
        from storage.export import read_ply

        try:
            return read_ply(path)["points"].astype(np.float64)
        except (ValueError, KeyError):
            pass  # faces before vertices, list properties...: let Open3D try
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, dtype=np.float64)
    if len(pts) == 0:
        raise PatchflowInputError("no points could be read", path=str(path), field=field)
    return pts


def read_depth(path: Path) -> np.ndarray:
    """(H, W) float64 depth map of one file (values unscaled)."""
    from storage.export import read_colmap_bin, read_pfm

    suf = path.suffix.lower()
    if suf == ".npy":
        a = np.load(path)
    elif suf == ".pfm":
        a = read_pfm(path)
    elif suf == ".bin":
        a = read_colmap_bin(path)
    else:
        import cv2

        a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
        if a is None:
            raise PatchflowInputError("cannot read this depth image", path=str(path))
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim != 2:
        raise PatchflowInputError(f"expected an (H, W) depth map, got {a.shape}", path=str(path))
    return a


def _depth_files(folder: Path, field: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise PatchflowInputError("folder not found", path=str(folder), field=field)
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in DEPTH_EXTS:
            key = p.name.split(".")[0]  # '00003.png.geometric.bin' -> '00003'
            if p.suffix.lower() == ".bin" and key in out and ".geometric." not in p.name:
                continue  # prefer COLMAP's geometric over photometric maps
            out[key] = p
    return out


def depth_dirs(depth_dir: str | Path) -> dict[str, Path]:
    """Which predicted maps to score: {'filtered': depth/, 'raw': depth_raw/} for an export
    folder or its depth/ folder (when depth_raw/ lies beside it), else {'depth': the folder}."""
    d = Path(depth_dir)
    if (d / "depth").is_dir() and (d / "depth_raw").is_dir():
        return {"raw": d / "depth_raw", "filtered": d / "depth"}
    if d.name == "depth" and (d.parent / "depth_raw").is_dir():
        return {"raw": d.parent / "depth_raw", "filtered": d}
    return {"depth": d}


def eval_depth(args, depth_dir: str | Path | None = None) -> dict:
    from pipeline.evaluation import DepthMetrics
    from storage.export import resize_nearest

    depth_dir = args.depth_dir if depth_dir is None else depth_dir
    pred_files = _depth_files(Path(depth_dir), "--depth-dir")
    gt_files = _depth_files(Path(args.gt_depth_dir), "--gt-depth-dir")
    common = sorted(set(pred_files) & set(gt_files))
    if not common:
        raise PatchflowInputError(f"no file stem in common with {args.gt_depth_dir}", path=str(depth_dir),
                                  field="--depth-dir")
    acc = DepthMetrics(_floats(args.depth_thresholds, "--depth-thresholds"),
                       _floats(args.rel_thresholds, "--rel-thresholds"))
    for key in common:
        gt = read_depth(gt_files[key]) * args.gt_scale
        pred = read_depth(pred_files[key]) * args.pred_scale
        if pred.shape != gt.shape:
            pred = resize_nearest(pred, gt.shape)
        acc.add(pred, gt)
    res = acc.result()
    res["missing_predictions"] = sorted(set(gt_files) - set(pred_files))
    return res


def eval_cloud(args) -> dict:
    from pipeline.evaluation import cloud_metrics

    n_samples = int(getattr(args, "mesh_samples", 0) or 0)
    pred_is_mesh = mesh_faces(Path(args.cloud)) > 0 if Path(args.cloud).is_file() else False
    gt_is_mesh = mesh_faces(Path(args.gt_cloud)) > 0 if Path(args.gt_cloud).is_file() else False
    if n_samples <= 0:  # a mesh gets as many samples as the other side has points (>= 100k)
        n_samples = 100_000
        if pred_is_mesh and not gt_is_mesh:
            n_samples = max(n_samples, len(read_cloud(args.gt_cloud, "--gt-cloud")))
        elif gt_is_mesh and not pred_is_mesh:
            n_samples = max(n_samples, len(read_cloud(args.cloud, "--cloud")))
    pred, _ = read_points(args.cloud, "--cloud", n_samples)
    gt, _ = read_points(args.gt_cloud, "--gt-cloud", n_samples)
    rng = np.random.default_rng(0)
    if args.max_points and len(pred) > args.max_points:
        pred = pred[rng.choice(len(pred), args.max_points, replace=False)]
    if args.max_points and len(gt) > args.max_points:
        gt = gt[rng.choice(len(gt), args.max_points, replace=False)]
    return cloud_metrics(pred, gt, _floats(args.thresholds, "--thresholds"))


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
        out["cloud"] = eval_cloud(args)
        print(format_cloud_table(out["cloud"]), flush=True)
    if want_depth:
        dirs = depth_dirs(args.depth_dir)
        if "raw" in dirs:
            out["depth"] = eval_depth(args, dirs["filtered"])
            out["depth_raw"] = eval_depth(args, dirs["raw"])
            print(format_raw_filtered_table(out["depth_raw"], out["depth"]), flush=True)
        else:
            out["depth"] = eval_depth(args)
            print(format_depth_table(out["depth"]), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2, default=float))
        print(f"metrics written to {args.json}", file=sys.stderr)
    return 0
