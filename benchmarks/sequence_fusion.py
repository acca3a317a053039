"""Fused cloud of the whole hololens_000_dev sequence against its sensor cloud (issue 11).

Runs the sequence as a user would (`patchflow run job.yaml [--preset P]`, local mode, every
view a reference unless --stride), then scores the job's PLY against the cloud back-projected
from every view's sensor depth (depth_gt/, uint16 mm, ground-truth poses, so both clouds share
one metric frame). Both clouds are thinned on the same voxel grid (--voxel, default 1 cm: half the
smallest threshold) so that neither side's density decides the score; accuracy = fused points
within t of the sensor cloud, completeness = sensor points within t of the fused cloud,
F1 = their harmonic mean (pipeline.evaluation.cloud_metrics).

    .venv/bin/python benchmarks/sequence_fusion.py --preset default --work /tmp/seqfus
    .venv/bin/python benchmarks/sequence_fusion.py --preset full --stride 2 --json out.json
    .venv/bin/python benchmarks/sequence_fusion.py --store-only /tmp/seqfus/default  # rescore

The wall time printed is the `patchflow run` subprocess (scene import, Ray start-up, all stages,
fusion); on a shared machine compare it only with runs taken side by side.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEFAULT_SCENE = Path(os.environ.get("PATCHFLOW_SHARED_DATA", ROOT.parent / "shared" / "data")) / "hololens_000_dev"


def voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel (the first one met), so clouds of any density compare fairly."""
    if voxel <= 0 or len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(first)]


def sensor_cloud(scene_dir: Path, stride: int) -> np.ndarray:
    """World points (P, 3) of every view's sensor depth (every stride-th pixel), through the
    project's reader (cameras in patchflow's pixel convention) and report.py's back-projection."""
    import tempfile

    from report import _spec, gt_cloud, load_gt_depth

    from patchflow.service.scenes import read_scene

    spec = _spec(scene_dir, 16384, 1, Path(tempfile.gettempdir()) / "patchflow-bench-unused.zarr")
    meta = read_scene(spec).meta  # original size: the sensor grid is the image grid
    gts = [load_gt_depth(scene_dir, n) for n in meta.names]
    return gt_cloud(meta, gts, stride, max_points=sys.maxsize)


def run_job(scene: Path, work: Path, preset: str, stride: int, extra: list[str]) -> dict:
    """Write a job spec and run it with `patchflow run`; the summary JSON plus the wall time."""
    import yaml

    from patchflow.service.job.spec import spec_from_dict

    work.mkdir(parents=True, exist_ok=True)
    if stride > 1:
        import pycolmap

        n = len(pycolmap.Reconstruction(str(scene / "sparse")).images)
        ref_views = list(range(0, n, stride))
    else:
        ref_views = None
    doc = {
        "name": f"sequence_{preset}",
        "scene": {"type": "colmap", "path": str(scene), "images_dir": "images", "sparse_dir": "sparse"},
        "ref_views": ref_views,
        "output": {"store": str(work / "job.zarr")},
    }
    for item in extra:
        key, _, value = item.partition("=")
        node = doc
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = json.loads(value)
    spec_from_dict(doc, source="<sequence_fusion>")  # fail here, not in the subprocess
    spec_path = work / "job.yaml"
    spec_path.write_text(yaml.safe_dump(doc, sort_keys=False))
    cmd = [sys.executable, "-m", "patchflow", "run", str(spec_path), "--no-progress", "--json"]
    if preset != "default":
        cmd += ["--preset", preset]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=work, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-4000:])
        raise SystemExit(f"patchflow run failed with exit {proc.returncode}")
    out = proc.stdout.strip()
    summary = json.loads(out[out.index("{"):]) if "{" in out else {}
    return {"wall_s": wall, "summary": summary, "ply": str(work / "job.ply")}


def score(ply: Path, gt: np.ndarray, voxel: float, thresholds: tuple[float, ...]) -> dict:
    from patchflow.pipeline.evaluation import cloud_metrics
    from patchflow.storage.export import read_ply

    pred = read_ply(ply)["points"].astype(np.float64)
    res = cloud_metrics(voxel_thin(pred, voxel), voxel_thin(gt, voxel), thresholds, workers=-1)
    res["fused_points"] = int(len(pred))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, default=DEFAULT_SCENE)
    ap.add_argument("--preset", default="default", help="default (no preset) or a preset name")
    ap.add_argument("--stride", type=int, default=1, help="reference views: every stride-th view")
    ap.add_argument("--work", type=Path, default=Path("/tmp/patchflow_sequence_fusion"))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=JSON",
                    help="spec override, dotted, e.g. patchmatch.planar_prior=true; repeatable")
    ap.add_argument("--store-only", type=Path, metavar="DIR",
                    help="do not run: score DIR/job.ply of an earlier run")
    ap.add_argument("--gt-stride", type=int, default=2, help="sensor pixels: every n-th row/column")
    ap.add_argument("--voxel", type=float, default=0.01, help="thinning voxel for both clouds [m]")
    ap.add_argument("--thresholds", default="0.02,0.05")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not args.scene.is_dir():
        raise SystemExit(f"{args.scene}: scene folder not found (../shared/data/hololens_000_dev)")
    thresholds = tuple(float(t) for t in args.thresholds.split(","))

    if args.store_only:
        run = {"wall_s": None, "summary": {}, "ply": str(args.store_only / "job.ply")}
    else:
        run = run_job(args.scene, args.work / args.preset, args.preset, args.stride, args.set)
    gt = sensor_cloud(args.scene, args.gt_stride)
    res = score(Path(run["ply"]), gt, args.voxel, thresholds)
    res.update(preset=args.preset, stride=args.stride, overrides=args.set, wall_s=run["wall_s"],
               voxel_m=args.voxel, gt_stride=args.gt_stride, sensor_points=int(len(gt)))
    line = "  ".join(
        f"@{k}: acc {v['accuracy'] * 100:.1f} comp {v['completeness'] * 100:.1f} F1 {v['f1'] * 100:.1f}"
        for k, v in res["thresholds"].items()
    )
    wall = f"{res['wall_s']:.0f} s" if res["wall_s"] is not None else "-"
    print(f"[{args.preset} stride {args.stride}{' ' + ' '.join(args.set) if args.set else ''}] "
          f"fused {res['fused_points']} points, thinned {res['num_pred']} vs sensor {res['num_gt']}; "
          f"{line}; wall {wall}")
    split = engine_split(run)
    if split:
        res["split"] = split
        print(f"split of the job's wall time ({split['wall_s']:.0f} s, {split['slots']} task slots): engine "
              f"{100 * split['engine_share']:.1f} %, outside it {100 * split['outside_share']:.1f} % (import "
              f"{split['import_s']:.0f} s, fusion from the last stage task to the PLY {split['after_stages_s']:.0f} s, "
              f"store reads/writes in stage tasks {split['task_io_s']:.0f} task-s; Ray start-up and scheduling the rest)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


def engine_split(run: dict) -> dict | None:
    """Where the job's wall time went, from its own timings: engine share = the engine's
    task-seconds / (wall x concurrent task slots, local mode: this machine's CPUs); the rest is
    import, Ray start-up and scheduling, store reads and writes, fusion."""
    t = (run.get("summary") or {}).get("timings") or {}
    if not t or run.get("wall_s") is None or "engine_task_seconds" not in t:
        return None
    slots = os.cpu_count() or 1
    wall = float(run["wall_s"])
    stages = [v for k, v in t.items() if k.startswith("stage") and k[5:].isdigit()]
    # group timings: when the group's last task ended, from the start of the task graph
    groups = [v for k, v in t.items() if k not in ("import", "total", "engine_task_seconds", "stage_task_seconds")]
    engine = float(t["engine_task_seconds"]) / (wall * slots)
    return {"wall_s": wall, "slots": slots, "engine_task_s": t["engine_task_seconds"],
            "stage_task_s": t["stage_task_seconds"], "import_s": t.get("import", 0.0),
            "after_stages_s": max(groups) - max(stages) if stages else 0.0,
            "task_io_s": t["stage_task_seconds"] - t["engine_task_seconds"],
            "engine_share": engine, "outside_share": 1.0 - engine, "timings": t}


if __name__ == "__main__":
    raise SystemExit(main())
