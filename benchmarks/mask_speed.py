"""Time of one PatchMatch stage with and without a mask (pipeline/masking.py), same process,
runs interleaved so machine load hits both alike; prints seconds and the speed-up.

Cases: the synthetic demo scene with the left half of the reference image masked, and
dtu_scan24 view 24 with its object mask (> 127 kept) at the given working size. The masked
run reconstructs only the bounding box of the unmasked pixels (plus a margin), so the time
follows the box's area; masked pixels inside the box are computed and then dropped.

    .venv/bin/python benchmarks/mask_speed.py [--cases demo,dtu] [--scale 0.5] [--iterations 3] [--repeats 2]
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
DATA = Path(os.environ.get("PATCHFLOW_SHARED_DATA", REPO.parent / "shared" / "data"))


def problem_for(images, Ks, Ts, ref, sources, depth_range, scale, masks):
    from patchflow.pipeline.masking import stage_mask
    from patchflow.pipeline.context import make_view_tensors
    from patchflow.pipeline.types import StageProblem

    views = {}
    for j in [ref] + sources:
        vt = make_view_tensors(images[j], Ks[j], Ts[j], scale)
        if masks is not None:
            vt.mask = stage_mask(masks[j], vt.hw)
        views[j] = vt
    return StageProblem(stage=0, ref=views[ref], sources=[views[j] for j in sources], depth_range=depth_range)


def demo_case():
    from patchflow.pipeline.synthetic import make_scene, view_pairs

    sc = make_scene("demo", num_views=8, height=240, width=320, seed=0)
    masks = []
    for _ in range(sc.num_views):
        m = np.ones(sc.hw, bool)
        m[:, : sc.hw[1] // 2] = False
        masks.append(m)
    pairs, _ = view_pairs(sc, num_sources=4)
    srcs = [int(j) for j in pairs[0] if j >= 0][:4]
    return "demo 240x320, left half masked", list(sc.images), sc.K, sc.cam_T_world, 0, srcs, \
        tuple(float(x) for x in sc.depth_ranges[0]), masks


def dtu_case(max_size: int):
    from patchflow.service.job.masks import prepare_view_masks
    from patchflow.service.scenes import load_working_image, read_scene
    from patchflow.service.job.spec import spec_from_dict

    spec = spec_from_dict({"name": "d", "scene": {"type": "colmap", "path": str(DATA / "dtu_scan24")},
                           "max_image_size_px": max_size, "num_source_views": 4,
                           "masks": {"path": str(DATA / "dtu_scan24" / "masks"), "threshold": 127},
                           "output": {"store": "/tmp/unused.zarr"}}, source="<bench>")
    scene = read_scene(spec)
    meta = scene.meta
    ref = 24
    srcs = meta.sources(ref)[:4]
    views = [ref] + srcs
    masks_d = prepare_view_masks(spec, scene, meta, None, views)
    images = {j: load_working_image(scene, j) for j in views}
    H, W = (int(x) for x in meta.sizes[ref])
    kept = float(masks_d[ref].mean())
    return f"dtu_scan24 view 24 {H}x{W}, object mask ({100 * kept:.0f} % kept)", images, meta.K, meta.cam_T_world, \
        ref, srcs, tuple(float(x) for x in meta.depth_ranges[ref]), masks_d


def time_case(case, scale: float, iterations: int, repeats: int) -> dict:
    from patchflow.pipeline.masking import computed_pixels, run_stage_masked
    from patchflow.pipeline.options import PatchMatchOptions
    from patchflow.pipeline.patchmatch import run_stage

    label, images, Ks, Ts, ref, srcs, dr, masks = case
    opts = PatchMatchOptions(scales=(scale,), iterations_per_scale=(iterations,), scorer="ncc")
    plain = problem_for(images, Ks, Ts, ref, srcs, dr, scale, None)
    masked = problem_for(images, Ks, Ts, ref, srcs, dr, scale, masks)
    times = {"plain": [], "masked": []}
    for _ in range(repeats):
        for key, prob, fn in (("plain", plain, run_stage), ("masked", masked, run_stage_masked)):
            g = torch.Generator().manual_seed(0)
            t0 = time.perf_counter()
            with torch.no_grad():
                maps = fn(opts, prob, generator=g)
            times[key].append(time.perf_counter() - t0)
            if key == "masked":
                assert (maps.depth[~prob.ref.mask] == 0).all()
    h, w = plain.ref.hw
    px = computed_pixels(masked.ref.mask, (h, w))
    res = {"case": label, "stage_hw": [h, w], "iterations": iterations, "plain_s": round(min(times["plain"]), 3),
           "masked_s": round(min(times["masked"]), 3), "pixels_computed_fraction": round(px / (h * w), 3),
           "unmasked_fraction": round(float(masked.ref.mask.float().mean()), 3)}
    res["speedup"] = round(res["plain_s"] / max(res["masked_s"], 1e-9), 2)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default="demo,dtu")
    ap.add_argument("--scale", type=float, default=0.5, help="stage resolution, fraction of the working size")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--dtu-max-size", type=int, default=800)
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    print(f"threads {torch.get_num_threads()}, load {os.getloadavg()}", flush=True)
    for key in [c.strip() for c in args.cases.split(",") if c.strip()]:
        case = demo_case() if key == "demo" else dtu_case(args.dtu_max_size)
        print(json.dumps(time_case(case, args.scale, args.iterations, args.repeats)), flush=True)
    print(f"load after {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
