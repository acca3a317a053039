"""Colour-mapped depth and normal PNG previews of the engine's output on real scenes.

Runs `reconstruct_views` (PatchMatchOptions defaults unless --set: ncc, geometric consistency, the
default engine of issue 11 with a last stage at the working size) for a few views of
middlebury_temple_sparse and dtu_scan24 (sources: the views sharing most sparse points) and
writes, per view, <out>/<scene>_<view>.png = [image | depth (turbo, depth range of the view) |
normal (RGB = (1 - n) / 2, reference frame)] at the final stage resolution.

Usage: .venv/bin/python benchmarks/previews.py [--out previews] [--views 3] [--sources 4]
       [--max-size 800] [--set key=json ...]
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
sys.path.insert(0, str(REPO / "benchmarks"))

from depth_quality import best_sources, depth_range, read_colmap  # noqa: E402
from labels import label_panel  # noqa: E402

from patchflow.pipeline.camera import scale_intrinsics  # noqa: E402
from patchflow.pipeline.options import PatchMatchOptions  # noqa: E402
from patchflow.pipeline.patchmatch import reconstruct_views  # noqa: E402
from patchflow.pipeline.types import SceneMeta  # noqa: E402

DATA = Path(os.environ.get("PATCHFLOW_SHARED_DATA", REPO.parent / "shared" / "data"))
SCENES = ("middlebury_temple_sparse", "dtu_scan24")


def colorize_depth(depth: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) uint8 BGR (turbo colour map over [lo, hi], black where 0)."""
    t = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
    out = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[~(depth > 0)] = 0
    return out


def colorize_normal(normal: np.ndarray) -> np.ndarray:
    """(3, H, W) unit normals -> (H, W, 3) uint8 BGR with RGB = (1 - n) / 2 * 255."""
    rgb = np.clip((1.0 - normal.transpose(1, 2, 0)) * 0.5, 0, 1)
    return cv2.cvtColor((rgb * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)


def scene_preview(name: str, out: Path, num_views: int, num_sources: int, max_size: int, overrides: dict) -> None:
    scene = DATA / name
    names, K, T, sparse, _, ids = read_colmap(scene, with_ids=True)
    N = len(names)
    refs = [int(round(i)) for i in np.linspace(0, N - 1, num_views + 2)[1:-1]]
    pairs = -np.ones((N, num_sources), dtype=np.int64)
    for v in range(N):
        pairs[v] = best_sources(ids, v, num_sources)
    needed = sorted(set(refs) | {int(j) for r in refs for j in pairs[r]})
    images = [None] * N
    sizes = np.zeros((N, 2), dtype=np.int64)
    Kw = K.copy()
    for v in sorted(set(needed) | {int(j) for r in needed for j in pairs[r]}):
        img = cv2.cvtColor(cv2.imread(str(scene / "images" / names[v])), cv2.COLOR_BGR2RGB)
        h, w = img.shape[:2]
        s = min(1.0, max_size / max(h, w))
        if s < 1.0:
            nh, nw = int(round(h * s)), int(round(w * s))
            img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
            Kw[v] = scale_intrinsics(K[v], nw / w, nh / h)
        images[v] = img
        sizes[v] = img.shape[:2]
    ranges = np.array([depth_range(z) if len(z) > 10 else (0.1, 100.0) for z in sparse])
    meta = SceneMeta(names=names, K=Kw, cam_T_world=T, sizes=sizes, original_sizes=sizes, depth_ranges=ranges,
                     pairs=pairs, pair_scores=np.ones(pairs.shape), ref_views=needed)
    opts = PatchMatchOptions(**overrides)
    t0 = time.perf_counter()
    maps = reconstruct_views(opts, meta, images, views=needed)
    print(f"{name}: {len(needed)} views in {time.perf_counter() - t0:.1f} s", flush=True)
    for r in refs:
        m = maps[r]
        d = m.depth.cpu().numpy()
        h, w = d.shape
        img = cv2.resize(cv2.cvtColor(images[r], cv2.COLOR_RGB2BGR), (w, h), interpolation=cv2.INTER_AREA)
        panel = np.concatenate([img, colorize_depth(d, *ranges[r]), colorize_normal(m.normal.cpu().numpy())], axis=1)
        panel, _ = label_panel(panel, [names[r], "depth (turbo, view's range)", "normal"])  # BGR: black on white
        path = out / f"{name}_{Path(names[r]).stem}.png"
        cv2.imwrite(str(path), panel)
        print(f"  wrote {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="previews")
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--views", type=int, default=2)
    ap.add_argument("--sources", type=int, default=4)
    ap.add_argument("--max-size", type=int, default=800, help="longest image side used (px)")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], help="PatchMatchOptions override key=json")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    overrides = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in args.set)}
    for name in args.scenes.split(","):
        scene_preview(name, out, args.views, args.sources, args.max_size, overrides)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
