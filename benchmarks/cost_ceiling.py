"""Does the engine's matching cost keep the sensor depth of hololens_000_dev?

`benchmarks/gt_ceiling.py` asks how well the images and poses agree with the sensor depth at
the sparse points. This benchmark asks the engine's own cost, on the evaluation frames of
`benchmarks/depth_quality.py` (same sources, 540x360):

1. It reconstructs the frames and their sources with a depth_quality config (`--config`,
   default `default`) and scores the maps as depth_quality does.
2. Sensor-depth start: the config's last stage runs again on each evaluation frame, but starts
   from the planes of the sensor depth instead of the upsampled previous stage (normals as the
   RGB-D training labels have them, `service.learning.datasets.smooth_normals`; pixels without a sensor
   depth or normal keep the engine's). It runs photometric only and with geometric consistency on the sources' maps
   of step 1, for each count of `--iterations`. A cost whose minima lie at the sensor depth keeps
   the scores near 1.0; where they end after several iterations is where the cost itself puts the
   geometry, whatever the search.
3. Cost order: per pixel, the photometric cost of the engine's final plane (mean of its best
   num_selected_views sources) against the cheapest of 14 planes through the sensor depth (the
   sensor normal, the engine's normal and 12 random ones within 25 degrees of the sensor normal).
   Where the engine's plane is cheaper, the cost prefers it to every sensor-depth plane, so no
   search could move that pixel to the sensor depth.

Usage: .venv/bin/python benchmarks/cost_ceiling.py [--config default] [--iterations 1,3,8]
       [--frames 19,34,...] [--threads 1] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

import depth_quality as dq  # noqa: E402
from patchflow.pipeline.context import build_context, make_view_tensors  # noqa: E402
from patchflow.pipeline.geometry import perturb_normals  # noqa: E402
from patchflow.pipeline.options import PatchMatchOptions  # noqa: E402
from patchflow.pipeline.patchmatch import photometric_scores, reconstruct_views, run_stage  # noqa: E402
from patchflow.pipeline.scorers import Planes, Support  # noqa: E402
from patchflow.pipeline.types import StageMaps, StageProblem  # noqa: E402

#: normals tried through the sensor depth in the cost order: sensor, engine, and this many random
NUM_RANDOM_NORMALS = 12
RANDOM_NORMAL_DEG = 25.0


def sensor_planes(gt: np.ndarray, fallback_depth: np.ndarray, fallback_normal: np.ndarray,
                  K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(depth (H, W), normal (3, H, W)) of the sensor depth `gt` (0 = invalid), normals as the
    RGB-D training labels have them (`service.learning.datasets.smooth_normals`: 5x5 smoothing that
    stops at discontinuities, facing the camera). Pixels without a sensor depth or normal keep
    `fallback_depth` / `fallback_normal` (the engine's plane)."""
    from patchflow.service.learning.datasets import smooth_normals

    g = torch.from_numpy(np.ascontiguousarray(gt, dtype=np.float32))
    n = smooth_normals(g, torch.from_numpy(np.asarray(K, dtype=np.float32))).numpy()
    has_n = np.abs(n).sum(0) > 0
    d = np.where(gt > 0, gt, fallback_depth).astype(np.float32)
    n = np.where(has_n[None], n, fallback_normal).astype(np.float32)
    return d, n


def scores(preds: dict[int, np.ndarray], gts: dict[int, np.ndarray]) -> dict:
    """depth_quality's metrics over all frames (maps at the sensor's size)."""
    return dq.metrics(np.concatenate([preds[r].ravel() for r in preds]),
                      np.concatenate([gts[r].ravel() for r in preds]))


def fmt(m: dict) -> str:
    return (f"{m['within_2cm']:.3f} / {m['within_5cm']:.3f} / {m['within_10cm']:.3f}, "
            f"AbsRel {m['abs_rel']:.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="default", help="depth_quality config (its last stage is rerun)")
    ap.add_argument("--iterations", default="1,3,8", help="last-stage iterations from the sensor-depth planes")
    ap.add_argument("--frames", default=",".join(str(f) for f in dq.FRAMES))
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave)")
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    frames = [int(f) for f in args.frames.split(",")]
    names, K, T, sparse, size = dq.read_colmap(dq.SCENE)
    meta, refs, needed = dq.build_meta(frames, names, K, T, sparse, size)
    images = dq.load_images(meta, needed)
    gts = {r: dq.sensor_depth(names[r]) for r in refs}
    base = PatchMatchOptions(**dq.CONFIGS[args.config])
    if base.scorer != "ncc":
        ap.error("the cost order reads the ncc scorer's costs: pick an ncc config")
    last = len(base.scales) - 1
    scale = base.scales[last]
    out: dict = {"config": args.config, "frames": frames}

    t0 = time.perf_counter()
    maps = reconstruct_views(base, meta, images, views=needed)
    H, W = next(iter(gts.values())).shape

    def full(d: np.ndarray) -> np.ndarray:
        return cv2.resize(d.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST)

    engine = {r: full(maps[r].depth.numpy()) for r in refs}
    out["engine"] = scores(engine, gts)
    print(f"[{args.config}] {len(needed)} views in {time.perf_counter() - t0:.0f} s; "
          f"within 2 / 5 / 10 cm {fmt(out['engine'])}", flush=True)

    views = {j: make_view_tensors(images[j], meta.K[j], meta.cam_T_world[j], scale) for j in needed}

    def problem(r: int, prev_ref: StageMaps | None, gc: bool) -> StageProblem:
        srcs = meta.sources(r)
        return StageProblem(stage=last, ref=views[r], sources=[views[j] for j in srcs],
                            depth_range=(float(meta.depth_ranges[r][0]), float(meta.depth_ranges[r][1])),
                            prev_ref=prev_ref, prev_sources=[maps.get(j) for j in srcs] if gc else None,
                            extra={"view": r})

    # the sensor depth on each map's grid (the last stage's scale)
    gt_maps = {r: cv2.resize(gts[r], tuple(maps[r].depth.shape[::-1]), interpolation=cv2.INTER_NEAREST)
               for r in refs}
    starts = {}
    for r in refs:
        e = maps[r]
        d, n = sensor_planes(gt_maps[r], e.depth.numpy(), e.normal.numpy(), views[r].K.numpy())
        starts[r] = StageMaps(depth=torch.from_numpy(d), normal=torch.from_numpy(n),
                              visibility=torch.ones_like(e.visibility), score=torch.zeros_like(e.score))
    out["sensor_start"] = {}
    print("\nthe last stage started from the sensor-depth planes: within 2 / 5 / 10 cm, AbsRel")
    for gc in (False, True):
        for n_it in [int(x) for x in args.iterations.split(",")]:
            its = list(base.iterations_per_scale)
            its[last] = n_it
            o = base.model_copy(update={"iterations_per_scale": tuple(its), "geometric_consistency": gc})
            preds = {r: full(run_stage(o, problem(r, starts[r], gc)).depth.numpy()) for r in refs}
            key = f"{'photometric + geometric' if gc else 'photometric only'}, {n_it} iteration(s)"
            out["sensor_start"][key] = scores(preds, gts)
            print(f"  {key:<42} {fmt(out['sensor_start'][key])}", flush=True)

    # cost order: the engine's plane against the cheapest plane through the sensor depth
    o = base.model_copy(update={"geometric_consistency": False})
    g = torch.Generator().manual_seed(0)
    n_px = n_cheaper = n_miss = n_miss_cheaper = 0
    print("\ncost order: pixels where the engine's plane costs less than every sensor-depth plane")
    for r in refs:
        ctx = build_context(o, problem(r, None, False))
        support = Support(ctx.offsets, ctx.support)

        def cost(d: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
            p, _ = photometric_scores(ctx, Planes(d[None], n[None]), support)
            p = p[:, 0]
            return p.topk(min(o.num_selected_views, p.shape[0]), dim=0, largest=False).values.mean(0)

        de, ne = maps[r].depth, maps[r].normal
        ds, ns = starts[r].depth, starts[r].normal
        normals = [ns, ne, *perturb_normals(ns[None].expand(NUM_RANDOM_NORMALS, -1, -1, -1), ctx.rays,
                                            RANDOM_NORMAL_DEG, g)]
        c_sensor = torch.stack([cost(ds, n) for n in normals]).min(0).values
        cheaper = (cost(de, ne) < c_sensor).numpy()
        gt = gt_maps[r]
        valid = gt > 0
        miss = valid & (np.abs(de.numpy() - gt) > 0.05)
        n_px += int(valid.sum())
        n_cheaper += int((cheaper & valid).sum())
        n_miss += int(miss.sum())
        n_miss_cheaper += int((cheaper & miss).sum())
        print(f"  {names[r]}: {np.mean(cheaper[valid]):.3f} of the pixels, "
              f"{(cheaper & miss).sum() / max(1, miss.sum()):.3f} of the 5 cm misses", flush=True)
    out["cost_order"] = {"engine_cheaper": n_cheaper / n_px, "engine_cheaper_among_5cm_misses": n_miss_cheaper / n_miss,
                         "misses_5cm": n_miss / n_px}
    print(f"  all: {n_cheaper / n_px:.3f} of the pixels; {n_miss_cheaper / n_miss:.3f} of the 5 cm misses "
          f"({n_miss / n_px:.3f} of the pixels miss 5 cm)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
