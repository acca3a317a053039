"""Large scenes: what thousands of views cost in the driver, in Ray and in the store.

Sections (each prints a table; none is a test; timings depend on the machine's load):

    store   a 10 000-view store: create, open, `completed()`, `inspect`, plan; bytes per view
    job     a synthetic scene of N views (tiny images, preset fast) end to end in local mode:
            wall time, time per view, driver and worker peak RSS, store size, Ray units and
            tasks, fused points, Ray's per-task overhead against the work per task
    whole   a partitioned job's maps fused again as one partition (store copy): equal clouds?
    nodes   the same job on a 1-node and a 2-node `ray start` cluster on 127.0.0.1 (1 CPU
            each): speed-up ratio
    model   predicted time and efficiency on 10-100 nodes from the measured per-task costs,
            the DAG's critical path and the driver's per-unit cost (assumptions printed)
    select  `read_scene` (cameras, sparse points, view selection, depth ranges, image
            headers) of a synthetic scene of N views whose sites are `--views-per-tile` views
            long (tracks that long), in a fresh process: wall time and peak RSS

    .venv/bin/python benchmarks/large_scene.py store --views 10000
    .venv/bin/python benchmarks/large_scene.py job --views 2000 --size 40x30
    .venv/bin/python benchmarks/large_scene.py job --views 2000 --partition-views 250 --workdir W
            (then also `whole`: the same maps fused as one partition, clouds compared)
    .venv/bin/python benchmarks/large_scene.py whole --workdir W   (only the comparison)
    .venv/bin/python benchmarks/large_scene.py nodes --views 64 --size 64x48
    .venv/bin/python benchmarks/large_scene.py select --views 2000 --views-per-tile 500
    .venv/bin/python benchmarks/large_scene.py all --json out.json
    .venv/bin/python benchmarks/large_scene.py model --from-json out.json   (model from earlier runs)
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

    from patchflow.pipeline.types import SceneMeta, StageMaps
    from patchflow.service.job import dag
    from patchflow.service.job.spec import spec_from_dict
    from patchflow.storage.store import DONE_INDEX, JobStore, inspect_store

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


# ----------------------------------------------------------------------------- job
def write_job(root: Path, views: int, width: int, height: int, *, views_per_tile: int = 20,
              sparse_per_tile: int = 300, mode: str = "local", partition_views: int = 0,
              num_cpus: int = 2) -> Path:
    """A tiled synthetic COLMAP scene (sites of `views_per_tile` views, 25 m apart) and a job
    with preset `fast` on it; returns the job file."""
    from patchflow.pipeline.synthetic import make_tiled_scene
    from patchflow.service.scenes.demo import write_colmap_scene
    from patchflow.service.job.spec import apply_preset, spec_from_dict, spec_to_yaml

    root.mkdir(parents=True, exist_ok=True)
    scene_dir = root / f"scene{views}_{width}x{height}"
    if not (scene_dir / "sparse").is_dir():
        scene = make_tiled_scene(views, views_per_tile, height, width,
                                 num_sparse_points=sparse_per_tile)
        write_colmap_scene(scene, scene_dir)
    d = {"name": f"large{views}", "scene": {"type": "colmap", "path": str(scene_dir)},
         "max_image_size_px": max(width, height), "output": {"store": str(root / "job.zarr")}}
    if mode == "local":
        d["compute"] = {"mode": "local", "num_cpus": num_cpus}
    else:
        d["compute"] = {"mode": "ray", "address": "auto", "num_cpus_per_task": 1}
    if partition_views:
        d["partition"] = {"max_views": partition_views}
    spec = apply_preset(spec_from_dict(d, source="<benchmark>"), "fast")
    spec = spec.model_copy(update={"max_image_size_px": max(width, height)})
    job = root / "job.yaml"
    job.write_text(spec_to_yaml(spec))
    return job


def _tree_rss(pid: int) -> tuple[int, int]:
    """(RSS of pid, largest RSS of a Ray worker below it) in bytes."""
    import psutil

    try:
        p = psutil.Process(pid)
        own = p.memory_info().rss
        worst = 0
        for c in p.children(recursive=True):
            try:
                cmd = " ".join(c.cmdline())
                if "default_worker" in cmd or c.name().startswith("ray::"):
                    worst = max(worst, c.memory_info().rss)
            except psutil.Error:
                pass
        return own, worst
    except psutil.Error:
        return 0, 0


def run_cli(job: Path, env: dict | None = None, address: str | None = None,
            sample_pids: list[int] | None = None) -> dict:
    """`patchflow run job --json` in a subprocess; wall time, peak RSS of the driver and of the
    Ray workers below it (or below `sample_pids`, the raylets of a cluster), its summary."""
    import psutil

    cmd = [sys.executable, "-m", "patchflow", "run", str(job), "--no-progress", "--json"]
    if address:
        cmd += ["--address", address]
    env = {**os.environ, **(env or {}), "PYTHONPATH": str(REPO)}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=REPO)
    peak_driver = peak_worker = 0
    import threading

    out: dict = {}

    def reader():
        out["stdout"], out["stderr"] = proc.communicate()

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    while th.is_alive():
        d, w = _tree_rss(proc.pid)
        for sp in sample_pids or []:
            w = max(w, _tree_rss(sp)[1])
        peak_driver, peak_worker = max(peak_driver, d), max(peak_worker, w)
        th.join(0.5)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"job failed:\n{out['stdout'][-2000:]}\n{out['stderr'][-4000:]}")
    summary = json.loads(out["stdout"][out["stdout"].index("{"):])
    del psutil
    return {"wall_s": wall, "driver_peak_rss": peak_driver, "worker_peak_rss": peak_worker,
            "summary": summary}


def task_costs(store_path: Path) -> dict:
    """Seconds of work per (stage, view) task and per fusion part, from the done-markers."""
    from patchflow.storage.store import JobStore

    st = JobStore.open(store_path)
    c = st.completed()
    per_stage = {}
    for k, views in c["stages"].items():
        secs = [float((st.marker("maps", k, v) or {}).get("seconds", 0.0)) for v in views]
        per_stage[int(k)] = {"n": len(secs), "mean_s": float(np.mean(secs)) if secs else 0.0,
                             "sum_s": float(np.sum(secs))}
    fus = [float((st.marker("fused", p) or {}).get("seconds", 0.0)) for p in c["fused_parts"]]
    return {"stages": per_stage, "fusion": {"n": len(fus), "mean_s": float(np.mean(fus)) if fus else 0.0,
                                           "sum_s": float(np.sum(fus))},
            "fused_points": int(c["fused_points"])}


def ray_overhead(num_tasks: int = 300, num_cpus: int = 2) -> dict:
    """Ray's own cost per task on this machine: `num_tasks` tasks that only receive the same
    arguments as a stage task (spec ref, store path, indices) and return a small dict,
    submitted and collected like the driver does (window of 4 per CPU). Seconds of one CPU
    per task = wall x CPUs / tasks."""
    import ray

    from patchflow.service.job.spec import spec_from_dict

    spec = spec_from_dict({"name": "o", "scene": {"type": "colmap", "path": "/x"},
                           "output": {"store": "/tmp/x.zarr"}}, source="<benchmark>")

    @ray.remote(num_cpus=1)
    def noop(spec, store, stage, view, overwrite, run_id, *deps):
        return {"step": "stage", "stage": stage, "view": view}

    ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, logging_level="ERROR")
    try:
        ref = ray.put(spec)
        ray.get([noop.remote(ref, "/tmp/x.zarr", 0, i, False, "r") for i in range(2 * num_cpus)])
        t0 = time.perf_counter()
        pending, prev, i = [], None, 0
        window = 4 * num_cpus
        while i < num_tasks or pending:
            while i < num_tasks and len(pending) < window:
                deps = [prev] if prev is not None and i % 3 == 0 else []
                r = noop.remote(ref, "/tmp/x.zarr", 1, i, False, "r", *deps)
                pending.append(r)
                prev = r
                i += 1
            ready, pending = ray.wait(pending, num_returns=1)
            ray.get(ready)
        wall = time.perf_counter() - t0
    finally:
        ray.shutdown()
    return {"tasks": num_tasks, "wall_s": wall, "cpu_s_per_task": wall * num_cpus / num_tasks}


def bench_job(views: int, width: int, height: int, work: Path, partition_views: int = 0) -> dict:
    job = write_job(work, views, width, height, partition_views=partition_views)
    shutil.rmtree(work / "job.zarr", ignore_errors=True)
    (work / "job.ply").unlink(missing_ok=True)
    r = run_cli(job)
    s = r["summary"]
    alloc, logical, files = du_bytes(work / "job.zarr")
    costs = task_costs(work / "job.zarr")
    tasks = sum(s["counts"].values())
    return {"views": views, "size": [width, height], "wall_s": r["wall_s"],
            "s_per_view": r["wall_s"] / views, "driver_peak_rss": r["driver_peak_rss"],
            "worker_peak_rss": r["worker_peak_rss"], "store_bytes": alloc,
            "store_logical_bytes": logical, "store_files": files, "bytes_per_view": alloc / views,
            "tasks": tasks, "ray_units": s.get("ray", {}).get("units"),
            "window": s.get("ray", {}).get("window"), "timings": s["timings"],
            "counts": s["counts"], "costs": costs, "fused_points": costs["fused_points"]}


def print_job(r: dict, ov: dict | None) -> None:
    mib = 2 ** 20
    print(f"\njob: {r['views']} views {r['size'][0]}x{r['size'][1]}, preset fast, local mode, 2 CPUs")
    print(f"  wall {r['wall_s']:.1f} s   {r['s_per_view'] * 1e3:.0f} ms/view   "
          f"(import {r['timings'].get('import', 0):.1f} s)")
    print(f"  driver peak RSS {r['driver_peak_rss'] / mib:.0f} MiB   worker peak RSS "
          f"{r['worker_peak_rss'] / mib:.0f} MiB")
    print(f"  store {r['store_bytes'] / mib:.1f} MiB on disk ({r['bytes_per_view'] / 1024:.0f} KiB/view, "
          f"{r['store_files']} files)")
    print(f"  tasks {r['tasks']} in {r['ray_units']} Ray units (window {r['window']}), "
          f"fused points {r['fused_points']}")
    for k, c in sorted(r["costs"]["stages"].items()):
        print(f"  stage{k}: {c['n']} tasks, {c['mean_s'] * 1e3:.1f} ms work each")
    f = r["costs"]["fusion"]
    print(f"  fusion: {f['n']} parts, {f['mean_s'] * 1e3:.1f} ms each")
    if ov:
        per = ov["cpu_s_per_task"]
        work = [c["mean_s"] for c in r["costs"]["stages"].values()]
        print(f"  Ray overhead {per * 1e3:.1f} ms CPU per task ({ov['tasks']} no-op tasks); share "
              "of a task: " + ", ".join(f"stage{k} {per / (per + w):.0%}" for k, w in enumerate(work)))
        units = r["ray_units"] or r["tasks"]
        total_work = sum(c["sum_s"] for c in r["costs"]["stages"].values()) + f["sum_s"]
        print(f"  whole job: {units} units x {per * 1e3:.1f} ms = {units * per:.1f} CPU s of Ray "
              f"overhead against {total_work:.1f} CPU s of task work ({units * per / (units * per + total_work):.1%})")


# ----------------------------------------------------------------------------- whole
def _fuse_groups(args) -> float:
    """Worker of bench_whole: fuse some parts of the whole-scene layout into a store copy."""
    job, store_path, items = args
    from patchflow.service.job.fusion_step import fusion_step
    from patchflow.service.job.spec import load_spec
    from patchflow.storage.store import JobStore

    spec = load_spec(job)
    spec = spec.model_copy(update={"partition": spec.partition.model_copy(update={"max_views": 0})})
    store = JobStore.open(store_path)
    t0 = time.perf_counter()
    for part, refs in items:
        fusion_step(spec, store, refs, part, overwrite=True)
    return time.perf_counter() - t0


def _sorted_cloud(store) -> np.ndarray:
    pts = [np.concatenate([p, n, c.astype(np.float32)], axis=1) for p, n, c in store.iter_fused()]
    a = np.concatenate(pts) if pts else np.zeros((0, 9), np.float32)
    return a[np.lexsort(a.T[::-1])]


def bench_whole(work: Path, processes: int = 2) -> dict:
    """The finished job in `work` (run by the `job` section with --partition-views) fused again
    as ONE partition on a copy of its store (same maps; only the fusion layout changes), and the
    two clouds compared point by point (border rule: each reference view is fused by exactly one
    partition, so the clouds must be equal as sets)."""
    from concurrent.futures import ProcessPoolExecutor

    from patchflow.service.job.partition import fusion_layout, scene_partitions
    from patchflow.service.job.spec import load_spec
    from patchflow.storage.store import JobStore

    job = work / "job.yaml"
    spec = load_spec(job)
    src = JobStore.open(work / "job.zarr", read_only=True)
    meta = src.read_scene()
    n_parts = len(scene_partitions(spec, meta))
    whole_spec = spec.model_copy(update={"partition": spec.partition.model_copy(update={"max_views": 0})})
    groups, _ = fusion_layout(whole_spec, meta, list(meta.ref_views))
    copy = work / "whole.zarr"
    shutil.rmtree(copy, ignore_errors=True)
    t0 = time.perf_counter()
    shutil.copytree(work / "job.zarr", copy, ignore=shutil.ignore_patterns("stage0", "stage1"))
    for sub in ("fused", "_done/fused"):
        shutil.rmtree(copy / sub, ignore_errors=True)
    t_copy = time.perf_counter() - t0
    items = list(enumerate(groups))
    chunks = [(str(job), str(copy), items[i::processes]) for i in range(processes)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(processes) as ex:
        cpu = sum(ex.map(_fuse_groups, chunks))
    t_fuse = time.perf_counter() - t0
    a = _sorted_cloud(src)
    b = _sorted_cloud(JobStore.open(copy, read_only=True))
    equal = a.shape == b.shape and bool(np.array_equal(a, b))
    return {"views": meta.num_views, "partitions": n_parts, "parts_partitioned": len(src.fused_parts()),
            "parts_whole": len(groups), "points_partitioned": int(len(a)), "points_whole": int(len(b)),
            "equal": equal, "copy_s": t_copy, "fusion_wall_s": t_fuse, "fusion_cpu_s": cpu}


def print_whole(r: dict) -> None:
    print(f"\nsame maps fused as {r['partitions']} partitions and as one ({r['views']} views)")
    print(f"  partitioned: {r['parts_partitioned']} fused parts, {r['points_partitioned']} points")
    print(f"  one partition: {r['parts_whole']} fused parts, {r['points_whole']} points "
          f"({r['fusion_wall_s']:.0f} s on 2 processes)")
    print(f"  clouds equal point by point (position, normal, colour): {'yes' if r['equal'] else 'NO'}")


# ----------------------------------------------------------------------------- plan (driver)
def bench_plan(views: int, width: int, height: int, work: Path, window_cpus: int = 64) -> dict:
    """The driver's side of a `views`-view job without running its tasks: import the scene
    into a store, plan the DAG, form the Ray units and the windowed submitter's queue; time
    and peak RSS of this process (the driver holds nothing more while tasks run: at most a
    window of refs and one small result per finished task)."""
    import resource

    from patchflow.service.job import dag, steps
    from patchflow.service.job.runner import open_or_create_store
    from patchflow.service.job.spec import load_spec

    job = write_job(work, views, width, height)
    shutil.rmtree(work / "job.zarr", ignore_errors=True)
    spec = load_spec(job)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    store = open_or_create_store(spec)
    imp = steps.import_step(spec, store)
    t_import = time.perf_counter() - t0
    meta = store.read_scene()
    t0 = time.perf_counter()
    plan = dag.plan_job(spec, meta, store)
    units = dag.plan_units(plan, dag.stage_batch_sizes(spec, meta, plan))
    unbatched = dag.plan_units(plan, None)
    t_plan = time.perf_counter() - t0
    deps = dag.task_deps(plan)
    depth: dict = {}
    for t, ds in deps.items():  # longest chain of tasks (topological order)
        depth[t] = 1 + max((depth[d] for d in ds), default=0)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    alloc, _, files = du_bytes(work / "job.zarr")
    return {"views": views, "import_s": t_import, "import_s_per_view": t_import / views,
            "plan_s": t_plan, "tasks": len(deps), "units": len(units), "units_unbatched": len(unbatched),
            "critical_path_tasks": max(depth.values()), "driver_peak_rss": rss,
            "driver_rss_before": rss0, "store_bytes_after_import": alloc, "files": files,
            "window_at_cpus": dag.default_window({"num_cpus": 1}, cluster_cpus=window_cpus),
            "num_views_imported": imp["num_views"]}


def print_plan(r: dict) -> None:
    mib = 2 ** 20
    print(f"\ndriver for {r['views']} views (import + plan, no tasks run)")
    print(f"  import {r['import_s']:.1f} s ({r['import_s_per_view'] * 1e3:.1f} ms/view), plan + units "
          f"{r['plan_s']:.2f} s")
    print(f"  {r['tasks']} tasks -> {r['units']} Ray units with batching ({r['units_unbatched']} without); "
          f"critical path {r['critical_path_tasks']} tasks")
    print(f"  driver peak RSS {r['driver_peak_rss'] / mib:.0f} MiB (imports and scene included); "
          f"window on 64 CPUs: {r['window_at_cpus']} units in flight")


# ----------------------------------------------------------------------------- select
_SELECT_CHILD = """
import json, resource, sys, time
sys.path.insert(0, sys.argv[2])
from patchflow.service.job.spec import load_spec
t0 = time.perf_counter()
from patchflow.service.scenes import read_scene
spec = load_spec(sys.argv[1])
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
t1 = time.perf_counter()
scene = read_scene(spec)
t2 = time.perf_counter()
m = scene.meta
print(json.dumps({"read_scene_s": t2 - t1, "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                  "rss_after_imports": rss0, "views": len(m.names),
                  "pairs_sum": int(m.pairs.sum()), "ranges_sum": float(m.depth_ranges.sum())}))
"""


def bench_select(views: int, views_per_tile: int, width: int, height: int, work: Path,
                 sparse_per_tile: int = 300) -> dict:
    """`read_scene` of a tiled synthetic scene whose sites have `views_per_tile` views (every
    sparse point of a site is seen by most of its views: tracks of up to that many views) in
    a fresh Python process; wall time, peak RSS (ru_maxrss) and the track statistics."""
    from patchflow.service.job.spec import load_spec

    job = write_job(work, views, width, height, views_per_tile=views_per_tile,
                    sparse_per_tile=sparse_per_tile)
    scene_dir = Path(load_spec(job).scene.path)
    lengths: dict[int, int] = {}
    for ln in (scene_dir / "sparse" / "points3D.txt").read_text().splitlines():
        if ln and not ln.startswith("#"):
            L = (len(ln.split()) - 8) // 2
            lengths[L] = lengths.get(L, 0) + 1
    Ls = np.repeat(np.fromiter(lengths, np.int64), np.fromiter(lengths.values(), np.int64))
    proc = subprocess.run([sys.executable, "-c", _SELECT_CHILD, str(job), str(REPO)],
                          capture_output=True, text=True, cwd=REPO)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-4000:])
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    r.update(views_per_tile=views_per_tile, points=int(Ls.size), track_mean=float(Ls.mean()),
             track_max=int(Ls.max()), observation_pairs=int((Ls * (Ls - 1) // 2).sum()))
    return r


def print_select(r: dict) -> None:
    mib = 2 ** 20
    print(f"\nselect: read_scene of {r['views']} views in sites of {r['views_per_tile']} "
          f"({r['points']} sparse points, tracks {r['track_mean']:.0f} views on average, "
          f"{r['track_max']} at most: {r['observation_pairs'] / 1e6:.1f} M observation pairs)")
    print(f"  read_scene {r['read_scene_s']:.1f} s   peak RSS {r['peak_rss'] / mib:.0f} MiB "
          f"({r['rss_after_imports'] / mib:.0f} MiB after the imports)")


# ----------------------------------------------------------------------------- nodes
def bench_nodes(views: int, width: int, height: int, work: Path, nodes=(1, 2)) -> dict:
    """The same job on `ray start` clusters of 1 and 2 nodes (1 CPU each) on 127.0.0.1."""
    from patchflow.service.cluster import LocalCluster

    job = write_job(work, views, width, height, mode="ray")
    rows = []
    for n in nodes:
        shutil.rmtree(work / "job.zarr", ignore_errors=True)
        (work / "job.ply").unlink(missing_ok=True)
        with LocalCluster(num_nodes=n, num_cpus_per_node=1) as cluster:
            raylets = [p.pid for p in cluster.procs]
            r = run_cli(job, env=cluster.env, address=cluster.gcs_address, sample_pids=raylets)
        s = r["summary"]
        graph = max(v for k, v in s["timings"].items() if k not in ("import", "total"))
        rows.append({"nodes": n, "wall_s": r["wall_s"], "graph_s": graph,
                     "tasks": sum(s["computed"].values())})
        print(f"  {n} node(s): wall {r['wall_s']:.1f} s, task graph {graph:.1f} s", flush=True)
    base = rows[0]
    for row in rows:
        row["speedup_wall"] = base["wall_s"] / row["wall_s"]
        row["speedup_graph"] = base["graph_s"] / row["graph_s"]
    return {"views": views, "size": [width, height], "rows": rows}


def print_nodes(r: dict) -> None:
    print(f"\nnodes: {r['views']} views {r['size'][0]}x{r['size'][1]}, preset fast, 1 CPU per node")
    print(f"{'nodes':>7} {'wall s':>8} {'graph s':>8} {'speed-up wall':>14} {'speed-up graph':>15}")
    for row in r["rows"]:
        print(f"{row['nodes']:>7} {row['wall_s']:>8.1f} {row['graph_s']:>8.1f} "
              f"{row['speedup_wall']:>14.2f} {row['speedup_graph']:>15.2f}")


# ----------------------------------------------------------------------------- model
def model(job: dict, overhead: dict, plan: dict, nodes=(1, 2, 10, 32, 64, 100),
          cpus_per_node: int = 16, driver_s_per_unit: float = 0.002) -> dict:
    """Predicted wall time of the `plan['views']`-view job on N nodes.

    T(N) = import + max(W / (N c), ceil(U / (N c)) W / U, L, U d) + ply, with W the CPU seconds of all tasks (measured
    per-task work x tasks, plus Ray's measured per-unit cost x units), c CPUs per node, L the
    critical path (one task per stage plus one fusion part: the longest chain), U units and d
    the driver's serial cost per unit. Import and PLY run in the driver (serial).
    Efficiency E(N) = T(1) / (N T(N)).
    """
    v_meas = job["views"]
    v = plan["views"]
    st = job["costs"]["stages"]
    fus = job["costs"]["fusion"]
    per_view_work = sum(c["mean_s"] for c in st.values()) + fus["mean_s"] * fus["n"] / v_meas
    W = per_view_work * v + overhead["cpu_s_per_task"] * plan["units"]
    L = sum(c["mean_s"] for c in st.values()) * 1.0 + fus["mean_s"]
    U = plan["units"]
    t_import = plan["import_s_per_view"] * v
    t_ply = 0.05 + 1e-6 * job["fused_points"] * v / v_meas
    rows = []
    t1 = b1 = None
    for n in nodes:
        slots = n * cpus_per_node
        waves = math.ceil(U / slots) * (W / U)  # whole units: the last wave may be part-empty
        body = max(W / slots, waves, L, U * driver_s_per_unit)
        t = t_import + body + t_ply
        t1 = t if t1 is None else t1
        b1 = body if b1 is None else b1
        rows.append({"nodes": n, "wall_s": t, "graph_s": body, "efficiency": t1 / (n * t),
                     "graph_efficiency": b1 / (n * body)})
    return {"views": v, "cpus_per_node": cpus_per_node, "work_cpu_s": W, "critical_path_s": L,
            "units": U, "driver_s_per_unit": driver_s_per_unit, "import_s": t_import,
            "rows": rows, "task_work_per_view_s": per_view_work}


def print_model(m: dict) -> None:
    print(f"\nmodel: {m['views']} views, {m['cpus_per_node']} CPUs per node")
    print(f"  assumptions: task work {m['task_work_per_view_s']:.2f} CPU s/view as measured "
          f"(all stages + fusion), W = {m['work_cpu_s']:.0f} CPU s incl. Ray's per-unit cost; "
          f"critical path {m['critical_path_s']:.2f} s; {m['units']} units x "
          f"{m['driver_s_per_unit'] * 1e3:.0f} ms driver time; import {m['import_s']:.0f} s serial "
          "in the driver; units of equal size run in waves over N x c slots; store bandwidth and "
          "scheduler latency do not saturate")
    print(f"{'nodes':>7} {'predicted s':>12} {'efficiency':>11} {'graph s':>8} {'graph efficiency':>17}")
    for r in m["rows"]:
        print(f"{r['nodes']:>7} {r['wall_s']:>12.1f} {r['efficiency']:>11.0%} {r['graph_s']:>8.1f} "
              f"{r['graph_efficiency']:>17.0%}")
    r32 = next((r for r in m["rows"] if r["nodes"] == 32), None)
    if r32 is not None:
        print(f"  predicted efficiency at 32 nodes: {r32['efficiency']:.0%} for the whole job "
              f"(serial import included), {r32['graph_efficiency']:.0%} for the task graph")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("section", choices=["store", "job", "whole", "plan", "nodes", "model", "select", "all"])
    ap.add_argument("--plan-views", type=int, default=2000, help="views of the driver/model job")
    ap.add_argument("--node-views", type=int, default=24, help="views of the nodes job")
    ap.add_argument("--from-json", type=Path, default=None, help="earlier results (model input)")
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--size", default="40x30", help="WxH of the rendered views")
    ap.add_argument("--partition-views", type=int, default=0, help="partition.max_views of the job")
    ap.add_argument("--views-per-tile", type=int, default=500, help="site length of the select scene")
    ap.add_argument("--overhead-tasks", type=int, default=300,
                    help="no-op Ray tasks of the overhead measurement (job section)")
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.size.split("x"))
    work = args.workdir or Path(tempfile.mkdtemp(prefix="pf_large_"))
    work.mkdir(parents=True, exist_ok=True)
    results: dict = json.loads(args.from_json.read_text()) if args.from_json else {}
    if args.section in ("store", "all"):
        results["store"] = bench_store(args.views or 10000, work)
        print_store(results["store"])
    if args.section in ("job", "all"):
        results["overhead"] = ray_overhead(max(1, args.overhead_tasks))
        results["job"] = bench_job(args.views or 2000, w, h, work, args.partition_views)
        print_job(results["job"], results["overhead"])
    if args.section == "whole" or (args.section == "job" and args.partition_views):
        results["whole"] = bench_whole(work)
        print_whole(results["whole"])
    if args.section in ("plan", "all"):
        results["plan"] = bench_plan(args.plan_views, w, h, work / "plan")
        print_plan(results["plan"])
    if args.section == "select":
        results["select"] = bench_select(args.views or 2000, args.views_per_tile, w, h, work / "select")
        print_select(results["select"])
    if args.section in ("nodes", "all"):
        results["nodes"] = bench_nodes(args.node_views, w, h, work / "nodes")
        print_nodes(results["nodes"])
    if args.section in ("model", "all") and {"job", "overhead", "plan"} <= set(results):
        ov = results["overhead"]
        results["model"] = model(results["job"], ov, results["plan"],
                                 driver_s_per_unit=ov["wall_s"] / ov["tasks"])
        print_model(results["model"])
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
