"""Source-view selection on video-like sequences: today's covisibility, a time-and-baseline rule,
and patchflow's sequence-aware selection, scored by the depth the ncc engine gets from each.

Sequences: hololens_000_dev as is and every 3rd / 5th frame of it (scored against the sensor
depth: fraction of valid pixels within 5 cm, nearest-upsampled to 540x360), and the dev scenes
whose image names follow their capture order (middlebury temple and dino rings, strecha
fountain, dtu scan24) as is and every 2nd frame (scored against the sparse SfM points of the
full model that each reference observes: fraction within 1 % relative depth). A strided
sequence keeps only its own views' observations (points seen by fewer than 2 views dropped),
so every selection sees what a user with that capture would have.

Methods (S = 4 sources per reference):
  covis: `select_source_views(mode="covisibility")`, what patchflow did for every COLMAP scene;
  rule:  the 4 views nearest in time whose axis-point triangulation angle lies in [2, 30]
         degrees with optical axes within 45 degrees (the baseline-and-angle rule);
  seq:   `select_source_views(mode="sequence")` (`service.scenes.views.sequence_sources`).
Engine: PatchMatchOptions() with scorer ncc and no geometric consistency (so only the
reference views are computed), at `--scale` of each scene's benchmark size. The same
(reference, sources) run is computed once and shared between methods that chose it.

References: the --refs standard ones (hololens: nearest the evaluation frames of
benchmarks/depth_quality.py; others: evenly spread) plus --diff-refs of the views whose seq and
covis sources differ (all methods are scored on the same references and pixels: a reference a
method leaves without sources scores 0 on all of them; `differ` in the table
counts such views in the sequence).

Usage: PYTHONPATH=. .venv/bin/python benchmarks/view_selection.py [--sequences holo1,holo3,...]
       [--refs 5] [--diff-refs 3] [--scale 0.5] [--threads 2] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from patchflow.pipeline.camera import scale_intrinsics  # noqa: E402
from patchflow.pipeline.options import PatchMatchOptions  # noqa: E402
from patchflow.pipeline.patchmatch import reconstruct_views  # noqa: E402
from patchflow.pipeline.types import SceneMeta  # noqa: E402
from patchflow.service.scenes import read_colmap  # noqa: E402
from patchflow.service.scenes.views import (  # noqa: E402
    capture_order,
    clamp_depth_ranges,
    select_source_views,
    sparse_depth_ranges,
)
from patchflow.service.job.spec import spec_from_dict  # noqa: E402

DATA = Path(os.environ.get("PATCHFLOW_SHARED_DATA", REPO.parent / "shared" / "data"))
HOLO_FRAMES = (19, 34, 49, 68, 84, 109, 132, 159, 174)  # benchmarks/depth_quality.py
#: key -> (scene folder, stride, longest side of the benchmark images before --scale)
SEQUENCES = {
    "holo1": ("hololens_000_dev", 1, 540), "holo3": ("hololens_000_dev", 3, 540),
    "holo5": ("hololens_000_dev", 5, 540),
    "temple1": ("middlebury_temple_sparse", 1, 640), "temple2": ("middlebury_temple_sparse", 2, 640),
    "dino1": ("middlebury_dino_sparse", 1, 640), "dino2": ("middlebury_dino_sparse", 2, 640),
    "fountain1": ("strecha_fountain_p11", 1, 768), "fountain2": ("strecha_fountain_p11", 2, 768),
    "dtu1": ("dtu_scan24", 1, 800), "dtu2": ("dtu_scan24", 2, 800),
}
METHODS = ("covis", "rule", "seq")


def load(folder: str):
    """(raw RawScene, root Path) of a COLMAP scene under the shared data."""
    root = DATA / folder
    spec = spec_from_dict({"name": "views", "scene": {"type": "colmap", "path": str(root)},
                           "output": {"store": "unused.zarr"}})
    return read_colmap(spec.scene, root), root


def strided(raw, stride: int) -> dict:
    """Views raw.names[::stride] with their own observations (points of >= 2 of them)."""
    keep = np.arange(0, len(raw.names), stride)
    new = np.full(len(raw.names), -1)
    new[keep] = np.arange(keep.size)
    m = new[raw.obs_view] >= 0
    ov, op = new[raw.obs_view[m]], raw.obs_point[m]
    per_point = np.bincount(np.unique(op * keep.size + ov) // keep.size, minlength=len(raw.points3d))
    m2 = per_point[op] >= 2
    return {"idx": keep, "names": [raw.names[i] for i in keep], "T": raw.cam_T_world[keep],
            "K": raw.K[keep], "sizes": raw.original_sizes[keep], "points": raw.points3d,
            "ov": ov[m2], "op": op[m2]}


def rule_sources(T: np.ndarray, depth: np.ndarray, order: np.ndarray, S: int) -> np.ndarray:
    """(N, S) the S views nearest in capture order (ties: the earlier) whose triangulation angle
    at the reference's axis point (depth (N,)) is in [2, 30] degrees with axes within 45."""
    N = T.shape[0]
    C = -np.einsum("nji,nj->ni", T[:, :3, :3], T[:, :3, 3])
    z = T[:, 2, :3]
    out = np.full((N, S), -1)
    rank = np.argsort(np.argsort(order, kind="stable"), kind="stable")
    for r in range(N):
        X = C[r] + z[r] * depth[r]
        a, b = X - C[r], X - C
        ang = np.degrees(np.arccos(np.clip(b @ a / (np.linalg.norm(b, axis=1) * np.linalg.norm(a) + 1e-30), -1, 1)))
        ok = (ang >= 2) & (ang <= 30) & (z @ z[r] >= np.cos(np.radians(45))) & (np.arange(N) != r)
        cand = np.flatnonzero(ok)
        cand = cand[np.lexsort((rank[cand], np.abs(rank[cand] - rank[r])))][:S]
        out[r, : cand.size] = cand
    return out


def choose(seq: dict, method: str, S: int = 4) -> np.ndarray:
    """(N, S) sources of every view of the sequence by `method`."""
    ranges = clamp_depth_ranges(sparse_depth_ranges(seq["T"], seq["K"], seq["sizes"], seq["points"],
                                                    seq["ov"], seq["op"]))
    order = capture_order(seq["names"])
    if method == "rule":
        return rule_sources(seq["T"], ranges.mean(1), order, S)
    pairs, _ = select_source_views(seq["T"], ranges, S, points3d=seq["points"], obs_view=seq["ov"],
                                   obs_point=seq["op"], order=order, K=seq["K"], sizes=seq["sizes"],
                                   mode="covisibility" if method == "covis" else "sequence")
    return pairs


def pick_refs(key: str, seq: dict, n: int) -> list[int]:
    """Reference views: hololens, the kept frame nearest each of the first n evaluation frames
    spread over HOLO_FRAMES; others, n views evenly spread over the sequence."""
    N = len(seq["names"])
    if key.startswith("holo"):
        frames = np.array([int(Path(nm).stem) for nm in seq["names"]])
        chosen = np.asarray(HOLO_FRAMES)[np.linspace(0, len(HOLO_FRAMES) - 1, min(n, 9)).round().astype(int)]
        return sorted({int(np.abs(frames - f).argmin()) for f in chosen})
    return sorted({int(round(x)) for x in np.linspace(0, N - 1, min(n, N))})


def run_one(seq, root: Path, ref: int, sources: list[int], max_px: int, opts) -> np.ndarray:
    """Final depth (h, w) float32 of view `ref` with `sources` at longest side max_px."""
    views = [ref, *sources]
    N = len(seq["names"])
    H0, W0 = (int(x) for x in seq["sizes"][ref])
    s = max_px / max(H0, W0)
    h, w = int(round(H0 * s)), int(round(W0 * s))
    K = np.stack([scale_intrinsics(k, w / W0, h / H0) for k in seq["K"]])
    images = [None] * N
    for v in views:
        img = cv2.cvtColor(cv2.imread(str(root / "images" / seq["names"][v])), cv2.COLOR_BGR2RGB)
        images[v] = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    pairs = np.full((N, len(sources)), -1)
    pairs[ref] = sources
    ranges = clamp_depth_ranges(sparse_depth_ranges(seq["T"], seq["K"], seq["sizes"], seq["points"],
                                                    seq["ov"], seq["op"]))
    meta = SceneMeta(names=seq["names"], K=K, cam_T_world=seq["T"], sizes=np.tile([h, w], (N, 1)),
                     original_sizes=seq["sizes"], depth_ranges=ranges, pairs=pairs,
                     pair_scores=(pairs >= 0).astype(float), ref_views=[ref])
    return reconstruct_views(opts, meta, images, views=[ref])[ref].depth.cpu().numpy()


def no_depth(seq, ref: int, max_px: int) -> np.ndarray:
    """An empty depth map (h, w) of view `ref` at longest side max_px: a reference left without
    sources scores no hits on all of its pixels (every method is scored on the same pixels)."""
    H0, W0 = (int(x) for x in seq["sizes"][ref])
    s = max_px / max(H0, W0)
    return np.zeros((int(round(H0 * s)), int(round(W0 * s))), np.float32)


def score(key: str, raw, root: Path, seq: dict, ref: int, depth: np.ndarray) -> tuple[int, int]:
    """(hits, total): sensor-depth pixels within 5 cm (hololens) or full-model sparse
    observations of the reference within 1 % relative depth (others)."""
    name = seq["names"][ref]
    if key.startswith("holo"):
        gt = cv2.imread(str(root / "depth_gt" / name), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
        up = cv2.resize(depth, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
        valid = gt > 0
        ok = (up[valid] > 0) & (np.abs(up[valid] - gt[valid]) <= 0.05)
        return int(ok.sum()), int(valid.sum())
    v = seq["idx"][ref]
    T, K = raw.cam_T_world[v], raw.K[v]
    X = raw.points3d[raw.obs_point[raw.obs_view == v]] @ T[:3, :3].T + T[:3, 3]
    Ho, Wo = (int(a) for a in raw.original_sizes[v])
    uv = X @ K.T
    z = X[:, 2]
    u = np.round(uv[:, 0] / z * depth.shape[1] / Wo).astype(int)
    w = np.round(uv[:, 1] / z * depth.shape[0] / Ho).astype(int)
    inside = (z > 0) & (u >= 0) & (u < depth.shape[1]) & (w >= 0) & (w < depth.shape[0])
    zm = depth[w[inside], u[inside]]
    ok = (zm > 0) & (np.abs(zm - z[inside]) / z[inside] < 0.01)
    return int(ok.sum()), int(inside.sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequences", default=",".join(SEQUENCES), help="keys of SEQUENCES, comma separated")
    ap.add_argument("--refs", type=int, default=5, help="reference views per sequence")
    ap.add_argument("--diff-refs", type=int, default=3,
                    help="also this many of the views whose seq and covis sources differ (spread)")
    ap.add_argument("--scale", type=float, default=0.5, help="image size as a fraction of the benchmark size")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave)")
    ap.add_argument("--json", default="", help="write the results to this JSON file")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    opts = PatchMatchOptions(scorer="ncc", geometric_consistency=False)
    results, cache, raws = {}, {}, {}
    for key in args.sequences.split(","):
        folder, stride, max_px = SEQUENCES[key]
        raws.setdefault(folder, load(folder))
        raw, root = raws[folder]
        seq = strided(raw, stride)
        chosen = {m: choose(seq, m) for m in METHODS}
        refs = pick_refs(key, seq, args.refs)
        differ = np.flatnonzero(np.any(chosen["seq"] != chosen["covis"], axis=1))
        refs = sorted(set(refs) | set(differ[np.linspace(0, differ.size - 1, min(args.diff_refs, differ.size)).astype(int)].tolist()))
        row = {}
        for method in METHODS:
            t0 = time.perf_counter()
            pairs = chosen[method]
            hits = total = 0
            per_ref = {}
            for r in refs:
                src = [int(j) for j in pairs[r] if j >= 0]
                ck = (key, r, tuple(src))
                if ck not in cache:
                    t1 = time.perf_counter()
                    d = run_one(seq, root, r, src, int(max_px * args.scale), opts) if src else no_depth(seq, r, int(max_px * args.scale))
                    cache[ck] = (score(key, raw, root, seq, r, d), time.perf_counter() - t1)
                (h, n), _ = cache[ck]
                hits, total = hits + h, total + n
                per_ref[seq["names"][r]] = round(h / max(n, 1), 4)
            row[method] = {"score": hits / max(total, 1), "seconds": time.perf_counter() - t0,
                           "refs": len(refs), "differ": int(differ.size), "per_ref": per_ref,
                           "sources": {seq["names"][r]: [seq["names"][j] for j in pairs[r] if j >= 0] for r in refs}}
            print(f"[{key}] {method}: {row[method]['score']:.3f} ({row[method]['seconds']:.0f} s) "
                  f"{row[method]['sources']}", flush=True)
        results[key] = row
    print(f"\n{'sequence':<10} {'views':>5} {'refs':>4} {'differ':>6} {'metric':<14} " + " ".join(f"{m:>7}" for m in METHODS))
    for key, row in results.items():
        folder, stride, _ = SEQUENCES[key]
        metric = "within 5 cm" if key.startswith("holo") else "sparse <1 %"
        n = len(range(0, len(raws[folder][0].names), stride))
        print(f"{key:<10} {n:>5} {row['seq']['refs']:>4} {row['seq']['differ']:>6} {metric:<14} " + " ".join(f"{100 * row[m]['score']:7.1f}" for m in METHODS))
    runs = [t for _, t in cache.values()]
    print(f"{len(runs)} engine runs, {np.mean(runs):.1f} s each on average")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
