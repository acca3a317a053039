"""Job store I/O figures: write/read throughput of stage maps and features, compression,
tile reads, and two processes writing different views at once.

Prints one JSON object. Not a test. Usage:
  .venv/bin/python benchmarks/store_io.py [--views 16] [--height 768] [--width 1024] [--sources 6]
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from patchflow.pipeline.types import SceneMeta, StageMaps  # noqa: E402
from patchflow.storage.store import JobStore  # noqa: E402

WRITER = """
import pickle, sys, time, numpy as np
from patchflow.pipeline.types import StageMaps
store = pickle.loads(bytes.fromhex(sys.argv[1]))
h, w, s = (int(x) for x in sys.argv[3].split(","))
rng = np.random.default_rng(0)
depth = rng.uniform(1, 10, (h, w)).astype(np.float32)
maps = StageMaps(depth, np.zeros((3, h, w), np.float32) - 1, rng.uniform(0, 1, (s, h, w)).astype(np.float32),
                 rng.uniform(0, 4, (h, w)).astype(np.float32))
t = time.perf_counter()
for v in [int(x) for x in sys.argv[2].split(",")]:
    store.write_maps(1, v, maps)
print(time.perf_counter() - t)
"""


def meta(n: int, h: int, w: int, s: int) -> SceneMeta:
    pairs = np.array([[(i + k + 1) % n for k in range(s)] for i in range(n)], np.int64)
    return SceneMeta(
        names=[f"{i:04d}.png" for i in range(n)], K=np.tile(np.eye(3), (n, 1, 1)),
        cam_T_world=np.tile(np.eye(4), (n, 1, 1)), sizes=np.tile([h, w], (n, 1)),
        original_sizes=np.tile([h, w], (n, 1)), depth_ranges=np.tile([1.0, 10.0], (n, 1)),
        pairs=pairs, pair_scores=np.ones((n, s)), ref_views=list(range(n)), points3d=None,
    )


def du(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=16)
    ap.add_argument("--height", type=int, default=768)
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--sources", type=int, default=6)
    a = ap.parse_args()
    n, h, w, s = a.views, a.height, a.width, a.sources
    out: dict = {"views": n, "map_hw": [h, w], "sources": s}
    with tempfile.TemporaryDirectory() as tmp:
        store = JobStore.create(Path(tmp) / "job.zarr", json.dumps({"name": "bench"}))
        store.write_scene(meta(n, h, w, s))
        rng = np.random.default_rng(0)
        maps = StageMaps(
            rng.uniform(1, 10, (h, w)).astype(np.float32), np.zeros((3, h, w), np.float32) - 1,
            rng.uniform(0, 1, (s, h, w)).astype(np.float32), rng.uniform(0, 4, (h, w)).astype(np.float32))
        raw_per_view = (h * w * (5 + s)) * 4
        t = time.perf_counter()
        for v in range(n):
            store.write_maps(0, v, maps)
        dt = time.perf_counter() - t
        out["maps_write_s_per_view"] = round(dt / n, 4)
        out["maps_write_MBps_raw"] = round(raw_per_view * n / dt / 1e6, 1)
        out["maps_stored_MB"] = round(du(Path(tmp) / "job.zarr" / "stage0") / 1e6, 2)
        out["maps_raw_MB"] = round(raw_per_view * n / 1e6, 2)
        t = time.perf_counter()
        for v in range(n):
            store.read_maps(0, v)
        out["maps_read_s_per_view"] = round((time.perf_counter() - t) / n, 4)
        arr = store.map_array(0, 0, "depth")
        out["depth_chunks"] = list(arr.chunks)
        t = time.perf_counter()
        for _ in range(20):
            arr[100:164, 200:264]
        out["tile_read_ms"] = round((time.perf_counter() - t) / 20 * 1e3, 2)
        feat = rng.normal(size=(16, h // 2, w // 2)).astype(np.float32)
        t = time.perf_counter()
        for v in range(n):
            store.write_features(2, v, feat)
        out["features_write_s_per_view"] = round((time.perf_counter() - t) / n, 4)
        # two processes, interleaved views of stage 1
        blob = pickle.dumps(store).hex()
        t = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", WRITER, blob,
                                   ",".join(str(v) for v in range(k, n, 2)), f"{h},{w},{s}"],
                                  cwd=str(REPO), stdout=subprocess.PIPE, text=True) for k in (0, 1)]
        inner = [float(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
        out["two_writers_wall_s"] = round(time.perf_counter() - t, 2)
        out["two_writers_inner_s"] = [round(x, 2) for x in inner]
        out["two_writers_complete"] = store.completed()["stages"].get(1) == list(range(n))
    out["cpu_count"] = os.cpu_count()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
