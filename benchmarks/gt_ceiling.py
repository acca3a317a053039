"""How far the sensor depth of hololens_000_dev can be reached by any reconstruction from its poses.

A multi-view reconstruction can only find the geometry the images and the given poses and
intrinsics define. The sparse SfM points of the scene are triangulated from those, so they sample
that geometry at the most distinctive pixels. This benchmark compares, on the evaluation frames of
`benchmarks/depth_quality.py`:

1. the sensor depth with itself across frames: each frame's depth map is moved into its sources
   (the same 3 previous + 1 next frames) with the poses and compared with theirs. High agreement
   says the poses and the sensor depth are consistent with each other up to effects that small
   baselines cannot see (such as a common scale).
2. the sensor depth with the sparse points the frame observes: the fraction within 2 / 5 / 10 cm
   and the median ratio z_sparse / z_sensor. This is the agreement of the image geometry itself
   with the ground truth, at the pixels where it is best determined.
3. optionally (--maps NPZ, keys = view index as written by `--save` of this script or by
   depth_quality-style runs), a depth map's agreement with both at the same sparse pixels.

Usage: .venv/bin/python benchmarks/gt_ceiling.py [--frames 19,34,...] [--config default --save]
       [--json FILE]
  --config NAME runs that benchmarks/depth_quality.py config on the frames first and scores its
  maps too (--save keeps them in /tmp/gt_ceiling_NAME.npz).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import depth_quality as dq  # noqa: E402

THRESHOLDS = (0.02, 0.05, 0.10)


def within(err: np.ndarray) -> list[float]:
    return [float(np.mean(err <= t)) if err.size else float("nan") for t in THRESHOLDS]


def cross_frame(names, K, T, ref: int, srcs: list[int]) -> np.ndarray:
    """|z moved into each source - that source's sensor z| over the pixels of `ref` that land on
    a valid sensor pixel of the source (all sources concatenated)."""
    g = dq.sensor_depth(names[ref])
    H, W = g.shape
    v, u = np.nonzero(g > 0)
    X = np.linalg.inv(K[ref]) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64) * g[v, u]
    Xw = np.linalg.inv(T[ref]) @ np.vstack([X, np.ones(X.shape[1])])
    errs = []
    for s in srcs:
        gs = dq.sensor_depth(names[s])
        Xs = (T[s] @ Xw)[:3]
        p = K[s] @ Xs
        with np.errstate(divide="ignore", invalid="ignore"):
            us = np.round(p[0] / p[2])
            vs = np.round(p[1] / p[2])
        ok = (Xs[2] > 0) & (us >= 0) & (us < W) & (vs >= 0) & (vs < H)
        zs = np.zeros(ok.shape)
        zs[ok] = gs[vs[ok].astype(int), us[ok].astype(int)]
        ok &= zs > 0
        errs.append(np.abs(Xs[2][ok] - zs[ok]))
    return np.concatenate(errs)


def sparse_samples(rec, name: str, gt: np.ndarray):
    """(u, v, z_sparse) of the sparse points image `name` observes that fall on a valid sensor
    pixel (COLMAP (0.5, 0.5) pixel centres converted to (0, 0))."""
    im = next(i for i in rec.images.values() if i.name == name)
    M = np.array(im.cam_from_world().matrix())
    uv, Xs = [], []
    for p in im.points2D:
        if p.has_point3D():
            uv.append(p.xy)
            Xs.append(rec.points3D[p.point3D_id].xyz)
    uv = np.round(np.asarray(uv) - 0.5).astype(int)
    z = (np.asarray(Xs) @ M[:3, :3].T + M[:3, 3])[:, 2]
    H, W = gt.shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H) & (z > 0)
    uv, z = uv[ok], z[ok]
    ok = gt[uv[:, 1], uv[:, 0]] > 0
    return uv[ok, 0], uv[ok, 1], z[ok]


def run_config(name: str, frames: list[int], colmap: tuple) -> dict[int, np.ndarray]:
    """Depth (H, W) per evaluation frame of depth_quality config `name`, nearest-resized to the
    image size; colmap: `depth_quality.read_colmap`'s result."""
    from patchflow.pipeline.options import PatchMatchOptions
    from patchflow.pipeline.patchmatch import reconstruct_views

    meta, refs, needed = dq.build_meta(frames, *colmap)
    images = dq.load_images(meta, needed)
    maps = reconstruct_views(PatchMatchOptions(**dq.CONFIGS[name]), meta, images, views=needed)
    H, W = colmap[-1]
    return {r: cv2.resize(maps[r].depth.numpy().astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST)
            for r in refs}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", default=",".join(str(f) for f in dq.FRAMES))
    ap.add_argument("--config", default="", help="also score this depth_quality config's maps")
    ap.add_argument("--save", action="store_true", help="keep the config's maps in /tmp/gt_ceiling_CONFIG.npz")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    import pycolmap

    frames = [int(f) for f in args.frames.split(",")]
    colmap = dq.read_colmap(dq.SCENE)
    names, K, T = colmap[:3]
    index = {n: i for i, n in enumerate(names)}
    rec = pycolmap.Reconstruction(str(dq.SCENE / "sparse"))
    preds = run_config(args.config, frames, colmap) if args.config else {}
    if args.save and preds:
        np.savez(f"/tmp/gt_ceiling_{args.config}.npz", **{str(k): v for k, v in preds.items()})
    rows, acc = {}, {"cross": [], "sparse": [], "pred_sparse": [], "pred_gt": [], "pred_all": []}
    print(f"{'frame':>5} {'cross-frame <5cm':>16} {'sparse pts':>10} {'z_sp/z_gt':>9} "
          f"{'sparse~gt <2/5/10cm':>20}" + (f" {'pred~gt @sparse <5cm':>20} {'pred~sparse <5cm':>16}" if preds else ""))
    for f in frames:
        ref = index[f"{f:05d}.png"]
        srcs = [index[f"{f + d:05d}.png"] for d in (-1, -2, -3, 1)]
        gt = dq.sensor_depth(names[ref])
        e_cross = cross_frame(names, K, T, ref, srcs)
        u, v, z = sparse_samples(rec, names[ref], gt)
        e_sp = np.abs(z - gt[v, u])
        row = {"cross_frame": within(e_cross), "sparse_points": int(z.size),
               "sparse_over_sensor": float(np.median(z / gt[v, u])), "sparse_vs_sensor": within(e_sp)}
        acc["cross"].append(e_cross)
        acc["sparse"].append(e_sp)
        line = (f"{f:>5} {row['cross_frame'][1]:16.3f} {z.size:10d} {row['sparse_over_sensor']:9.3f} "
                + "{:>20}".format(" / ".join(f"{x:.2f}" for x in row["sparse_vs_sensor"])))
        if preds:
            p = preds[ref]
            pv = p[v, u].astype(np.float64)
            e_pg = np.where(pv > 0, np.abs(pv - gt[v, u]), np.inf)
            e_ps = np.where(pv > 0, np.abs(pv - z), np.inf)
            valid = gt > 0
            e_all = np.where(p[valid] > 0, np.abs(p[valid] - gt[valid]), np.inf)
            row.update(pred_vs_sensor_at_sparse=within(e_pg), pred_vs_sparse=within(e_ps),
                       pred_vs_sensor_all=within(e_all))
            acc["pred_gt"].append(e_pg)
            acc["pred_sparse"].append(e_ps)
            acc["pred_all"].append(e_all)
            line += f" {row['pred_vs_sensor_at_sparse'][1]:20.3f} {row['pred_vs_sparse'][1]:16.3f}"
        rows[f] = row
        print(line, flush=True)
    total = {k: within(np.concatenate(v)) for k, v in acc.items() if v}
    print()
    labels = {"cross": "sensor depth across frames (its 4 sources)",
              "sparse": "sparse SfM points vs sensor depth",
              "pred_sparse": f"{args.config} vs sparse points, at the sparse pixels",
              "pred_gt": f"{args.config} vs sensor depth, at the sparse pixels",
              "pred_all": f"{args.config} vs sensor depth, all valid pixels"}
    for k, w in total.items():
        print(f"{labels[k]:<52} within 2 / 5 / 10 cm: " + " / ".join(f"{x:.3f}" for x in w))
    if args.json:
        Path(args.json).write_text(json.dumps({"config": args.config, "frames": rows, "all": total}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
