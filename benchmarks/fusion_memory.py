"""Peak memory of fusion as the number of views grows (out-of-core check).

For each view count (default 10, 40, 160) a fresh subprocess builds a synthetic "street"
scene whose extent grows with the views (cameras every 0.5 units along x, looking at a wall
with spheres in front, over a ground plane), writes working images (640 x 480) and exact
half-resolution final-stage maps (320 x 240, + 0.1% depth noise) view by view into a real Zarr
job store, fuses groups of 4 views into parts with `service.job.fusion_step.fusion_step` (nearest
upsampling + 5x5 median to 640 x 480), streams the parts into one PLY, and reports its peak RSS
(VmHWM from /proc/self/status). Pass: peak(160) <= 1.5 x peak(10).

    .venv/bin/python benchmarks/fusion_memory.py [--views 10,40,160] [--width 640 --height 480]
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from patchflow.pipeline.camera import look_at  # noqa: E402 - after the path insert

SPACING = 0.5  # camera spacing along x
WALL_Y = 6.0
SPHERE_R = 0.6
SPHERE_PERIOD = 2.5


def vm_hwm_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def camera(i: int) -> np.ndarray:
    """cam_T_world (4, 4) of view i: at x = i * SPACING, y = 0, z = 1.5, looking towards +y, down 15 deg."""
    C = np.array([i * SPACING, 0.0, 1.5])
    yaw = np.radians(8.0 * np.sin(i * 0.7))
    pitch = np.radians(-15.0)
    fwd = np.array([np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), np.sin(pitch)])
    return look_at(C, C + fwd)


def intrinsics(h: int, w: int) -> np.ndarray:
    f = 0.8 * w
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def cast(K: np.ndarray, T: np.ndarray, h: int, w: int):
    """Exact depth (h, w) float32, camera normals (3, h, w) float32 and world hits (h, w, 3) of the
    street (ground z = 0, wall y = WALL_Y, spheres every SPHERE_PERIOD along x at y = 3)."""
    R, t = T[:3, :3], T[:3, 3]
    C = -R.T @ t
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    d = rays @ R  # world directions with camera-z 1: parameter = depth
    best = np.full((h, w), np.inf)
    nrm = np.zeros((h, w, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d[..., 2] < -1e-9, -C[2] / d[..., 2], np.inf)
        m = (s > 0) & (s < best)
        best[m], nrm[m] = s[m], (0, 0, 1)
        s = np.where(d[..., 1] > 1e-9, (WALL_Y - C[1]) / d[..., 1], np.inf)
        m = (s > 0) & (s < best)
        best[m], nrm[m] = s[m], (0, -1, 0)
    k0 = int(np.floor((C[0] - 12) / SPHERE_PERIOD))
    for k in range(k0, k0 + int(24 / SPHERE_PERIOD) + 2):
        S = np.array([k * SPHERE_PERIOD, 3.0, SPHERE_R])
        oc = C - S
        a = np.sum(d * d, -1)
        b = 2 * d @ oc
        c = oc @ oc - SPHERE_R**2
        disc = b * b - 4 * a * c
        s = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        m = (s > 0) & (s < best)
        if m.any():
            X = C + d[m] * s[m][:, None]
            best[m], nrm[m] = s[m], (X - S) / SPHERE_R
    hit = np.isfinite(best) & (best < 40)
    depth = np.where(hit, best, 0.0)
    X = C + d * depth[..., None]
    n_cam = np.where(hit[..., None], nrm @ R.T, 0.0).transpose(2, 0, 1)
    return depth.astype(np.float32), n_cam.astype(np.float32), X


def texture(X: np.ndarray) -> np.ndarray:
    chk = (np.floor(X[..., 0] * 4) + np.floor(X[..., 1] * 4) + np.floor(X[..., 2] * 4)) % 2
    return np.stack([70 + 140 * chk, 100 + 90 * (1 - chk), 110 + 0 * chk], -1).astype(np.uint8)


def worker(n: int, H: int, W: int, root: Path) -> dict:
    from patchflow.pipeline.types import SceneMeta, StageMaps
    from patchflow.service.job.fusion_step import fusion_step, write_ply
    from patchflow.service.job.spec import spec_from_dict
    from patchflow.storage.store import JobStore

    from patchflow.pipeline.camera import scale_intrinsics

    h, w = H // 2, W // 2
    K = intrinsics(H, W)
    Kh = scale_intrinsics(K, w / W, h / H)  # final-stage (half resolution) intrinsics
    pairs_arr = np.full((n, 4), -1, np.int64)  # neighbours along the street, nearest first
    for i in range(n):
        p = [j for j in (i - 1, i + 1, i - 2, i + 2) if 0 <= j < n]
        pairs_arr[i, : len(p)] = p
    meta = SceneMeta(names=[f"{i:05d}.png" for i in range(n)], K=np.repeat(K[None], n, 0),
                     cam_T_world=np.stack([camera(i) for i in range(n)]), sizes=np.tile([H, W], (n, 1)),
                     original_sizes=np.tile([H, W], (n, 1)), depth_ranges=np.tile([0.5, 40.0], (n, 1)),
                     pairs=pairs_arr, pair_scores=(pairs_arr >= 0).astype(float), ref_views=list(range(n)))
    spec = spec_from_dict({"name": f"mem{n}", "scene": {"type": "colmap", "path": str(root / "scene")},
                           "output": {"store": str(root / "job.zarr")},
                           "patchmatch": {"scales": [0.25, 0.5], "iterations_per_scale": [1, 1]}})
    store = JobStore.create(root / "job.zarr", json.dumps(spec.model_dump(mode="json")))
    store.write_scene(meta)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for i in range(n):
        T = meta.cam_T_world[i]
        _, _, X = cast(K, T, H, W)
        store.write_image(i, texture(X))
        del X
        d, nc, _ = cast(Kh, T, h, w)
        d = (d * (1 + 0.001 * rng.standard_normal(d.shape))).astype(np.float32)
        Si = int((pairs_arr[i] >= 0).sum())
        store.write_maps(1, i, StageMaps(depth=d, normal=nc, visibility=np.ones((Si, h, w), np.float32),
                                         score=np.zeros((h, w), np.float32)))
    t_write = time.perf_counter() - t0
    rss_after_write = vm_hwm_mib()
    t0 = time.perf_counter()
    group = 4
    for part, s in enumerate(range(0, n, group)):
        fusion_step(spec, store, list(range(s, min(n, s + group))), part)
    t_fuse = time.perf_counter() - t0
    t0 = time.perf_counter()
    ply = write_ply(store, root / "fused.ply")
    t_ply = time.perf_counter() - t0
    return {"views": n, "size": f"{W}x{H}", "maps": f"{w}x{h}", "points": ply["points"],
            "write_s": round(t_write, 1), "fuse_s": round(t_fuse, 1), "ply_s": round(t_ply, 1),
            "fuse_s_per_view": round(t_fuse / n, 3), "peak_rss_after_write_mib": round(rss_after_write, 1),
            "peak_rss_mib": round(vm_hwm_mib(), 1),
            "ply_mib": round((root / "fused.ply").stat().st_size / 2**20, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", default="10,40,160")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--root", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.height, args.width, Path(args.root))))
        return 0
    results = []
    for n in [int(x) for x in args.views.split(",")]:
        root = Path(tempfile.mkdtemp(prefix=f"pf_fusion_mem_{n}_"))
        try:
            proc = subprocess.run([sys.executable, __file__, "--worker", str(n), "--root", str(root),
                                   "--width", str(args.width), "--height", str(args.height)],
                                  capture_output=True, text=True, cwd=REPO)
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                return 1
            res = json.loads(proc.stdout.strip().splitlines()[-1])
        finally:
            shutil.rmtree(root, ignore_errors=True)
        results.append(res)
        print(f"{res['views']:4d} views {res['size']} (maps {res['maps']}): {res['points']:>9d} points, "
              f"write {res['write_s']:6.1f} s, fuse {res['fuse_s']:6.1f} s ({res['fuse_s_per_view']:.3f} s/view), "
              f"ply {res['ply_s']:4.1f} s ({res['ply_mib']} MiB), peak RSS {res['peak_rss_mib']:.0f} MiB "
              f"(after writing maps {res['peak_rss_after_write_mib']:.0f} MiB)", flush=True)
    if len(results) >= 2:
        ratio = results[-1]["peak_rss_mib"] / results[0]["peak_rss_mib"]
        ok = ratio <= 1.5
        print(f"peak RSS {results[-1]['views']} / {results[0]['views']} views: {ratio:.2f}x "
              f"({'PASS' if ok else 'FAIL'}: limit 1.5x)")
        return 0 if ok else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
