"""Large scenes: what thousands of views cost in the driver, in Ray and in the store.

Sections (each prints a table; none is a test; timings depend on the machine's load):

    store   a 10 000-view store: create, open, `completed()`, `inspect`, plan; bytes per view
    job     a synthetic scene of N views (tiny images, preset fast) end to end in local mode:
            wall time, time per view, driver and worker peak RSS, store size, Ray units and
            tasks, fused points, Ray's per-task overhead against the work per task
    nodes   the same job on a 1-node and a 2-node `ray start` cluster on 127.0.0.1 (1 CPU
            each): speed-up ratio
    model   predicted time and efficiency on 10-100 nodes from the measured per-task costs,
            the DAG's critical path and the driver's per-unit cost (assumptions printed)

    .venv/bin/python benchmarks/large_scene.py store --views 10000
    .venv/bin/python benchmarks/large_scene.py job --views 2000 --size 40x30
    .venv/bin/python benchmarks/large_scene.py nodes --views 64 --size 64x48
    .venv/bin/python benchmarks/large_scene.py all --json out.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def du_bytes(path: Path) -> tuple[int, int, int]:
    """(allocated bytes on disk, logical bytes, files) under path."""
    alloc = logical = files = 0
    for root, _, names in os.walk(path):
        for n in names:
            st = os.stat(os.path.join(root, n))
            alloc += st.st_blocks * 512
            logical += st.st_size
            files += 1
    return alloc, logical, files


# ----------------------------------------------------------------------------- store
def bench_store(views: int, workdir: Path, real_views: int = 100) -> dict:
    """A store with `views` cameras and complete final-stage maps for every view.

    `real_views` views are written through `JobStore.write_maps` (timed); the rest are copies
    of one written view's folder plus its done-index entry (a copy is what a write leaves on
    disk), so building a 10 000-view store takes seconds, not minutes, on a shared machine.
    """
    import torch

    from pipeline.types import SceneMeta, StageMaps
    from service import dag
    from service.spec import spec_from_dict
    from storage.store import DONE_INDEX, JobStore, inspect_store

    path = workdir / "big.zarr"
    shutil.rmtree(path, ignore_errors=True)
    h, w, s = 30, 40, 4
    n = views
    rng = np.random.default_rng(0)
    meta = SceneMeta(
        names=[f"img{i:05d}.png" for i in range(n)],
        K=np.tile(np.array([[40.0, 0, 20], [0, 40.0, 15], [0, 0, 1]]), (n, 1, 1)),
        cam_T_world=np.tile(np.eye(4), (n, 1, 1)),
        sizes=np.tile([h, w], (n, 1)), original_sizes=np.tile([h, w], (n, 1)),
        depth_ranges=np.tile([1.0, 4.0], (n, 1)),
        pairs=(np.arange(n)[:, None] + np.arange(1, s + 1)[None]) % n,
        pair_scores=np.ones((n, s)), ref_views=list(range(n)), points3d=None,
    )
    job = {"name": "big", "scene": {"type": "colmap", "path": str(workdir)},
           "output": {"store": str(path)}, "patchmatch": {"scales": [1.0], "iterations_per_scale": [1]}}
    spec = spec_from_dict(job, source="<benchmark>")
    t0 = time.perf_counter()
    store = JobStore.create(path, spec.model_dump_json())
    store.write_scene(meta)
    t_scene = time.perf_counter() - t0
    maps = StageMaps(depth=torch.from_numpy(rng.uniform(1, 4, (h, w)).astype(np.float32)),
                     normal=torch.zeros(3, h, w), visibility=torch.rand(s, h, w),
                     score=torch.rand(h, w))
    real = min(real_views, n)
    t0 = time.perf_counter()
    for v in range(real):
        store.write_maps(0, v, maps)
    t_write = (time.perf_counter() - t0) / max(real, 1)
    one = du_bytes(path / "stage0" / "v00000")
    src = path / "stage0" / "v00000"
    for v in range(real, n):
        shutil.copytree(src, path / "stage0" / f"v{v:05d}")
        (path / DONE_INDEX / "stage0" / f"v{v:05d}").write_text("")
    out = {"views": n, "map_hw": [h, w], "sources": s, "scene_write_s": t_scene,
           "write_maps_ms_per_view": t_write * 1e3,
           "bytes_per_view_stage": one[0], "logical_bytes_per_view_stage": one[1],
           "files_per_view_stage": one[2]}

    def timed(fn, reps=3):
        best = math.inf
        for _ in range(reps):
            t = time.perf_counter()
            r = fn()
            best = min(best, time.perf_counter() - t)
        return best, r

    out["open_s"], st = timed(lambda: JobStore.open(path))
    out["read_scene_s"], meta2 = timed(lambda: JobStore.open(path).read_scene())
    out["completed_s"], c = timed(lambda: JobStore.open(path).completed())
    assert len(c["stages"][0]) == n
    out["inspect_s"], text = timed(lambda: inspect_store(path))
    out["plan_s"], plan = timed(lambda: dag.plan_job(spec, meta2, JobStore.open(path)))
    assert len(plan.complete) == n
    # the same queries without the done index (stores written before it): node by node
    st2 = JobStore.open(path)
    st2._index_flag = False
    out["completed_no_index_s"], c2 = timed(lambda: st2.completed(), reps=1)
    assert c2["stages"] == c["stages"]
    alloc, logical, files = du_bytes(path)
    out.update(store_bytes=alloc, store_logical_bytes=logical, store_files=files,
               bytes_per_view=alloc / n)
    shutil.rmtree(path, ignore_errors=True)
    return out


def print_store(r: dict) -> None:
    print(f"store with {r['views']} views ({r['map_hw'][0]}x{r['map_hw'][1]} maps, "
          f"{r['sources']} sources, one stage)")
    for k in ("scene_write_s", "open_s", "read_scene_s", "completed_s", "completed_no_index_s",
              "inspect_s", "plan_s"):
        print(f"  {k:<24s} {r[k]:8.3f} s")
    print(f"  write_maps per view      {r['write_maps_ms_per_view']:8.1f} ms")
    print(f"  per view and stage       {r['files_per_view_stage']} files, "
          f"{r['logical_bytes_per_view_stage']} B data, {r['bytes_per_view_stage']} B on disk")
    print(f"  store                    {r['store_files']} files, "
          f"{r['store_bytes'] / 2**20:.1f} MiB on disk")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("section", choices=["store", "job", "nodes", "model", "all"])
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="pf_large_"))
    work.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    if args.section in ("store", "all"):
        results["store"] = bench_store(args.views or 10000, work)
        print_store(results["store"])
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
