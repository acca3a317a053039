"""Depth quality of the PatchMatch engine on hololens_000_dev against the sensor depth.

Runs `pipeline.patchmatch.reconstruct_views` on reference frames 19, 34, 49, 68, 84, 109, 132,
159, 174 (images 00019.png, ...), each with the three previous frames and the next one as
sources, at 540x360, and compares the final depth (nearest-upsampled to 540x360) with
depth_gt/NNNNN.png (uint16 mm) on valid GT pixels (a missing prediction is a miss).
Reports fraction within 2/5/10 cm, AbsRel and median absolute error per configuration, and the
margin over the PatchmatchNet reference (36.0 % within 5 cm, 58.5 % within 10 cm, AbsRel 0.077).

Configs: ncc, ncc+gc (paper stages 1/8, 1/4, 1/2 with 8/3/3 iterations), ncc+gc+refine (the
`quality` preset: plus 2 iterations at 1/2 with geometric consistency on the sources' 1/2 maps),
issue-11 ablations on top of ncc+gc (ncc+gc+checker: adaptive checkerboard propagation and
separate refinement; ncc+gc+joint: joint view selection; ncc+gc+prior: planar prior;
ncc+gc+bilateral: bilateral plane upsampling; ncc+gc+full: a final 1-iteration stage at the
working resolution), default (PatchMatchOptions() as is: since issue 11 stages 1/8 to 1 with
checkerboard propagation, bilateral upsampling, a 'local' last stage and joint view selection),
default-joint (its view selection per plane instead), default-fullwindow (its last stage
with the whole ncc window, as before issue 26), default-fullsearch (its last stage
searched in full), full (preset `full`: the default plus a second local stage at the working
resolution), learned, learned+gc (paper engine), learned-default (the learned scorer on the
default engine). Every config but full and the default ones pins the paper's engine (PAPER),
whatever PatchMatchOptions' defaults are. patchmatchnet: the peer itself
(benchmarks/patchmatchnet_peer.py, its code and weights from ../shared/peers) on the reference
frames with the same sources and depth ranges, timed per reference frame.
Timing: wall s/view and process CPU s/view (all threads), the latter steadier on a shared machine.

Usage: .venv/bin/python benchmarks/depth_quality.py [--configs ncc,ncc+gc,ncc+gc+refine,learned,learned+gc,patchmatchnet]
       [--frames 19,34,...] [--set key=value ...] (PatchMatchOptions overrides, JSON values)
       [--weights FILE] (learned configs: these weights instead of the shipped ones)
Reads cameras with pycolmap (COLMAP (0.5, 0.5) pixel centres converted to (0, 0)); depth range
per view = 1st/99th percentile of its sparse point depths x 0.75 / x 1.25.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from patchflow.pipeline.fusion import median_filter  # noqa: E402
from patchflow.pipeline.options import PatchMatchOptions  # noqa: E402
from patchflow.pipeline.patchmatch import reconstruct_views  # noqa: E402
from patchflow.pipeline.types import SceneMeta  # noqa: E402
from patchflow.service.job.spec import PRESETS  # noqa: E402

SCENE = Path(os.environ.get("PATCHFLOW_SHARED_DATA", REPO.parent / "shared" / "data")) / "hololens_000_dev"
FRAMES = (19, 34, 49, 68, 84, 109, 132, 159, 174)
REFERENCE = {"name": "PatchmatchNet", "within_5cm": 0.360, "within_10cm": 0.585, "abs_rel": 0.077}


def read_colmap(scene: Path, with_ids: bool = False):
    """names, K (N,3,3) (0,0)-centre, cam_T_world (N,4,4), per-image sparse depths, size (H, W)
    (of the last camera); with_ids also returns per-image sets of observed 3D point ids."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(scene / "sparse"))
    images = sorted(rec.images.values(), key=lambda im: im.name)
    names, Ks, Ts, sparse, idsets = [], [], [], [], []
    size = None
    for im in images:
        cam = rec.cameras[im.camera_id]
        K = np.array(cam.calibration_matrix(), dtype=np.float64)
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        T = np.eye(4)
        T[:3, :] = np.array(im.cam_from_world().matrix())
        ids = [p.point3D_id for p in im.points2D if p.has_point3D()]
        X = np.array([rec.points3D[i].xyz for i in ids]).reshape(-1, 3)
        z = (X @ T[:3, :3].T + T[:3, 3])[:, 2]
        names.append(im.name)
        Ks.append(K)
        Ts.append(T)
        sparse.append(z[z > 0])
        idsets.append(set(ids))
        size = (cam.height, cam.width)
    if with_ids:
        return names, np.stack(Ks), np.stack(Ts), sparse, size, idsets
    return names, np.stack(Ks), np.stack(Ts), sparse, size


def best_sources(idsets: list[set], view: int, num: int) -> list[int]:
    """The `num` views sharing the most sparse points with `view`, best first."""
    counts = [(len(idsets[view] & s) if j != view else -1, j) for j, s in enumerate(idsets)]
    return [j for c, j in sorted(counts, reverse=True)[:num]]


def load_images(meta: SceneMeta, views) -> list[np.ndarray | None]:
    """RGB uint8 images of `views` and of their sources, indexed like meta.names (None elsewhere)."""
    images: list[np.ndarray | None] = [None] * len(meta.names)
    for v in set(views) | {j for v in views for j in meta.sources(v)}:
        images[v] = cv2.cvtColor(cv2.imread(str(SCENE / "images" / meta.names[v])), cv2.COLOR_BGR2RGB)
    return images


def sensor_depth(name: str) -> np.ndarray:
    """Sensor depth (H, W) float64 metres of image `name` (depth_gt/, uint16 mm; 0 = invalid)."""
    return cv2.imread(str(SCENE / "depth_gt" / name), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0


def depth_range(z: np.ndarray) -> tuple[float, float]:
    lo, hi = np.percentile(z, [1, 99])
    return float(lo * 0.75), float(hi * 1.25)


def metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    valid = gt > 0
    p = pred[valid]
    g = gt[valid]
    has = (p > 0) & np.isfinite(p)
    err = np.where(has, np.abs(p - g), np.inf)
    out = {f"within_{int(t * 100)}cm": float((err <= t).mean()) for t in (0.02, 0.05, 0.10)}
    out["abs_rel"] = float(np.mean(np.abs(p[has] - g[has]) / g[has])) if has.any() else float("nan")
    out["median_abs_m"] = float(np.median(np.abs(p[has] - g[has]))) if has.any() else float("nan")
    out["completeness"] = float(has.mean())
    out["n"] = int(valid.sum())
    return out


def job_sources(scene: Path, names, num_src: int = 4) -> dict[int, list[int]]:
    """Per view (index into `names`) the sources `patchflow run` picks for this scene: the job
    reader's view selection (`service.scenes.read_scene`, shared sparse points with the
    triangulation-angle check) with `num_source_views: num_src`."""
    from patchflow.service.scenes import read_scene
    from patchflow.service.job.spec import spec_from_dict

    spec = spec_from_dict({"name": "depth-quality", "scene": {"type": "colmap", "path": str(scene)},
                           "num_source_views": num_src, "output": {"store": "unused.zarr"}})
    meta = read_scene(spec).meta
    index = {n: i for i, n in enumerate(names)}
    return {index[meta.names[v]]: [index[meta.names[j]] for j in meta.sources(v)] for v in range(len(meta.names))}


def build_meta(frames, names, K, T, sparse, size, num_src=4, sources: dict[int, list[int]] | None = None):
    """SceneMeta of `frames` and their sources: by default the 3 previous frames and the next one
    (every reconstructed view uses the same pattern); `sources` (per view index, e.g.
    `job_sources`) replaces the pattern."""
    index = {n: i for i, n in enumerate(names)}
    pairs = {}

    def pick(v: int) -> list[int]:
        if sources is not None:
            return list(sources[v])[:num_src]
        num = int(names[v][:5])
        return [index[f"{num + d:05d}.png"] for d in (-1, -2, -3, 1) if f"{num + d:05d}.png" in index][:num_src]

    for f in frames:
        ref = index[f"{f:05d}.png"]
        pairs[ref] = pick(ref)
    # reconstruct refs and their sources (so geometric consistency has the sources' maps)
    needed = sorted({v for r, s in pairs.items() for v in [r, *s]})
    for v in needed:
        if v not in pairs:
            pairs[v] = pick(v)
    N = len(names)
    S = max(len(s) for s in pairs.values())
    pair_arr = -np.ones((N, S), dtype=np.int64)
    for v, s in pairs.items():
        pair_arr[v, : len(s)] = s
    ranges = np.array([depth_range(z) if len(z) > 10 else (0.5, 10.0) for z in sparse])
    meta = SceneMeta(
        names=names,
        K=K,
        cam_T_world=T,
        sizes=np.tile(np.array(size, dtype=np.int64), (N, 1)),
        original_sizes=np.tile(np.array(size, dtype=np.int64), (N, 1)),
        depth_ranges=ranges,
        pairs=pair_arr,
        pair_scores=(pair_arr >= 0).astype(np.float64),
        ref_views=needed,
    )
    return meta, [index[f"{f:05d}.png"] for f in frames], needed


#: the paper's engine (stages 1/8, 1/4, 1/2 with 8/3/3 iterations, fixed propagation, paired
#: refinement, per-plane view selection, nearest upsampling, no planar prior, the same search at
#: every stage): the base of the ncc ablations and the learned rows, pinned so that they stay
#: comparable when PatchMatchOptions' defaults change
PAPER = dict(scales=(0.125, 0.25, 0.5), iterations_per_scale=(8, 3, 3), propagation="fixed",
             refinement="paired", view_selection="current", upsampling="nearest", planar_prior=False,
             last_stage_search="full", last_stage_window="full")

CONFIGS = {
    "ncc": dict(PAPER, scorer="ncc", geometric_consistency=False),
    "ncc+gc": dict(PAPER, scorer="ncc", geometric_consistency=True),
    # the `quality` preset, read from the preset: a 4th stage at 1/2 whose geometric
    # consistency sees the sources' 1/2-scale maps (ACMM-style final pass)
    "ncc+gc+refine": dict(PRESETS["quality"].fields()["patchmatch"]),
    # issue 11 ablations, each on top of ncc+gc (paper stages 1/8, 1/4, 1/2, 8/3/3)
    "ncc+gc+checker": dict(PAPER, scorer="ncc", geometric_consistency=True, propagation="checkerboard",
                           refinement="separate"),
    "ncc+gc+joint": dict(PAPER, scorer="ncc", geometric_consistency=True, view_selection="joint"),
    "ncc+gc+prior": dict(PAPER, scorer="ncc", geometric_consistency=True, planar_prior=True),
    "ncc+gc+bilateral": dict(PAPER, scorer="ncc", geometric_consistency=True, upsampling="bilateral"),
    # a final stage at the working resolution
    "ncc+gc+full": dict(PAPER, scorer="ncc", geometric_consistency=True, scales=(0.125, 0.25, 0.5, 1.0),
                        iterations_per_scale=(8, 3, 3, 1)),
    # the engine settings of preset `full`, read from the preset itself: the default plus a
    # second local stage at the working resolution (geometric consistency on the sources' final maps)
    "full": dict(PRESETS["full"].fields()["patchmatch"]),
    # the default with the last stage searched in full (15 candidates instead of 8)
    "default-fullsearch": dict(last_stage_search="full"),
    # the engine settings of preset `fast`, read from the preset itself
    "fast": dict(PRESETS["fast"].fields()["patchmatch"]),
    # PatchMatchOptions' defaults as they are (the default preset's engine settings)
    "default": dict(),
    # ablation: the default with the whole ncc window at the working-resolution stage (as
    # before issue 26) instead of its checkerboard half
    "default-fullwindow": dict(last_stage_window="full"),
    # ablation: the default engine with the per-plane view selection instead of ACMH's joint one
    "default-joint": dict(view_selection="current"),
    "learned": dict(PAPER, scorer="learned", geometric_consistency=False),
    "learned+gc": dict(PAPER, scorer="learned", geometric_consistency=True),
    # the learned scorer on the default engine (4 stages, checkerboard propagation, bilateral
    # upsampling, local last stage; the learned scorer keeps its own view scorer)
    "learned-default": dict(scorer="learned"),
}


#: the peer, run by benchmarks/patchmatchnet_peer.py on the reference frames only (it needs no
#: source maps) with the same sources and depth ranges
PEER_CONFIG = "patchmatchnet"


def _our_maps(cfg, overrides, weights, meta, images, needed):
    """(maps per view, wall s, CPU s, views timed) of one config (None maps: skipped)."""
    opts = PatchMatchOptions(**{**CONFIGS[cfg], **overrides})
    model = None
    if opts.scorer == "learned":
        try:
            from patchflow.pipeline.networks import load_pretrained, model_from_file

            model = model_from_file(weights) if weights else load_pretrained("cpu")
        except Exception as e:  # noqa: BLE001
            print(f"[{cfg}] skipped: no learned model ({e})")
            return None, 0.0, 0.0, 0
    t0 = time.perf_counter()
    c0 = time.process_time()
    maps = reconstruct_views(opts, meta, images, model=model, views=needed)
    return maps, time.perf_counter() - t0, time.process_time() - c0, len(needed)


def _peer_maps(meta, images, refs):
    """PatchmatchNet's depth of the reference frames, as `_our_maps` returns (None: unavailable)."""
    import patchmatchnet_peer as peer

    reason = peer.unavailable_reason()
    if reason:
        print(f"[{PEER_CONFIG}] skipped: {reason}")
        return None
    net = peer.load()
    maps = {}
    t0 = time.perf_counter()
    c0 = time.process_time()
    for r in refs:
        views = [r, *meta.sources(r)]
        d = peer.depth(net, [images[v] for v in views], [meta.K[v] for v in views],
                       [meta.cam_T_world[v] for v in views], tuple(meta.depth_ranges[r]))
        maps[r] = SimpleNamespace(depth=torch.from_numpy(d))
    return maps, time.perf_counter() - t0, time.process_time() - c0, len(refs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--configs", default="ncc,ncc+gc,ncc+gc+refine,learned,learned+gc")
    ap.add_argument("--frames", default=",".join(str(f) for f in FRAMES))
    ap.add_argument("--sources", choices=["fixed", "job"], default="fixed",
                    help="sources of every view: 'fixed' (the 3 previous frames and the next one, the "
                    "protocol of the figures in docs/) or 'job' (the ones `patchflow run` selects)")
    ap.add_argument("--set", action="append", default=[], help="PatchMatchOptions override key=json")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: leave)")
    ap.add_argument("--weights", default="",
                    help="learned configs use this weights file instead of the shipped one (e.g. a "
                    "`patchflow train` or `patchflow adapt` result)")
    ap.add_argument("--json", default="", help="write results to this JSON file")
    ap.add_argument("--median-px", type=int, default=5,
                    help="also score nearest + this median filter, as fusion upsamples (<= 1: off)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    frames = [int(f) for f in args.frames.split(",")]
    names, K, T, sparse, size = read_colmap(SCENE)
    sources = job_sources(SCENE, names) if args.sources == "job" else None
    meta, refs, needed = build_meta(frames, names, K, T, sparse, size, sources=sources)
    images = load_images(meta, needed)
    gts = {r: sensor_depth(names[r]) for r in refs}
    overrides = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        overrides[k] = json.loads(v)
    results = {}
    for cfg in args.configs.split(","):
        if cfg == PEER_CONFIG:
            peer = _peer_maps(meta, images, refs)
            if peer is None:
                continue
            maps, dt, dc, n_timed = peer
        else:
            maps, dt, dc, n_timed = _our_maps(cfg, overrides, args.weights, meta, images, needed)
            if maps is None:
                continue
        # Two readings of the same maps: nearest upsampling alone, and nearest + median as
        # fusion upsamples (paper Sec. 4.1), which is what the fused cloud is built from.
        for suffix, median_px in (("", 0), ("+med", args.median_px)):
            if suffix and median_px <= 1:
                continue
            per = []
            acc = {k: [] for k in ("pred", "gt")}
            for r in refs:
                d = maps[r].depth.cpu().numpy().astype(np.float32)
                gt = gts[r]
                up = cv2.resize(d, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
                if median_px > 1:
                    up = median_filter(up, median_px)
                per.append(metrics(up, gt))
                acc["pred"].append(up)
                acc["gt"].append(gt)
            allm = metrics(np.concatenate([p.ravel() for p in acc["pred"]]), np.concatenate([g.ravel() for g in acc["gt"]]))
            allm["seconds_per_view"] = dt / n_timed
            allm["cpu_seconds_per_view"] = dc / n_timed
            results[cfg + suffix] = {"all": allm, "per_frame": dict(zip(frames, per))}
            print(f"[{cfg + suffix}] {n_timed} views in {dt:.1f} s ({dt / n_timed:.2f} s/view, "
                  f"{dc / n_timed:.2f} CPU s/view); "
                  f"per frame within 5cm: " + " ".join(f"{f}:{m['within_5cm']:.2f}" for f, m in zip(frames, per)), flush=True)
    print()
    print(f"{'config':<12} {'<2cm':>7} {'<5cm':>7} {'<10cm':>7} {'AbsRel':>7} {'med[m]':>7} {'s/view':>7} {'CPU s/v':>7}")
    for cfg, r in results.items():
        a = r["all"]
        print(f"{cfg:<14} {a['within_2cm']:7.3f} {a['within_5cm']:7.3f} {a['within_10cm']:7.3f} "
              f"{a['abs_rel']:7.3f} {a['median_abs_m']:7.3f} {a['seconds_per_view']:7.2f} "
              f"{a['cpu_seconds_per_view']:7.2f}")
    ref = REFERENCE
    print(f"{ref['name']:<14} {'':>7} {ref['within_5cm']:7.3f} {ref['within_10cm']:7.3f} {ref['abs_rel']:7.3f}")
    for key in ("ncc+gc", "ncc+gc+med", "ncc+gc+refine", "ncc+gc+refine+med"):
        if key not in results:
            continue
        a = results[key]["all"]
        print(f"{key} vs {ref['name']}: within 5cm {100 * (a['within_5cm'] - ref['within_5cm']):+.1f} pts, "
              f"within 10cm {100 * (a['within_10cm'] - ref['within_10cm']):+.1f} pts, "
              f"AbsRel {a['abs_rel'] - ref['abs_rel']:+.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"overrides": overrides, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
