"""Scaling of one job over Ray nodes: wall time of the same N-view job on a 1-node and a
2-node local cluster (one CPU per node), and the speed-up.

Each cluster is a real `ray start` head (+ worker) on 127.0.0.1 (service.cluster.LocalCluster);
the driver is `patchflow run job.yaml --address <gcs>` in a subprocess, so the numbers
include driver connection, scene import, worker start-up and every task, but not cluster
start-up. Every run writes a fresh store. Prints a table; it is not a test.

    .venv/bin/python benchmarks/scaling.py                  # 20 views, 128x96, nodes 1 and 2
    .venv/bin/python benchmarks/scaling.py --views 8 --nodes 1,2,4 --size 160x120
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

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from patchflow.service.cluster import LocalCluster  # noqa: E402


def write_job(root: Path, views: int, width: int, height: int, preset: str, scorer: str) -> Path:
    from patchflow.pipeline.synthetic import make_scene
    from patchflow.service.scenes.demo import write_colmap_scene
    from patchflow.service.job.spec import apply_preset, spec_from_dict, spec_to_yaml

    scene = make_scene("demo", num_views=views, height=height, width=width, seed=0)
    write_colmap_scene(scene, root / "scene")
    spec = spec_from_dict({
        "name": f"scaling{views}",
        "scene": {"type": "colmap", "path": str(root / "scene")},
        "max_image_size_px": max(width, height),
        "output": {"store": str(root / "job.zarr")},
        "compute": {"mode": "ray", "address": "auto", "num_cpus_per_task": 1},
    }, source="<benchmark>")
    spec = apply_preset(spec, preset)
    spec = spec.model_copy(update={
        "max_image_size_px": max(width, height),
        "patchmatch": spec.patchmatch.model_copy(update={"scorer": scorer}),
    })
    job = root / "job.yaml"
    job.write_text(spec_to_yaml(spec))
    return job


def run_once(job: Path, cluster: LocalCluster) -> dict:
    store = job.parent / "job.zarr"
    shutil.rmtree(store, ignore_errors=True)
    (job.parent / "job.ply").unlink(missing_ok=True)
    cmd = [sys.executable, "-m", "patchflow", "run", str(job), "--address",
           cluster.gcs_address, "--no-progress", "--json"]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=cluster.env, capture_output=True, text=True, cwd=REPO)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"job failed:\n{res.stdout}\n{res.stderr[-4000:]}")
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    return {"wall_s": wall, "summary": summary}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", default="128x96", help="WxH of the rendered views")
    ap.add_argument("--nodes", default="1,2", help="comma-separated node counts")
    ap.add_argument("--preset", default="fast")
    ap.add_argument("--scorer", default="ncc", choices=["ncc", "learned"])
    ap.add_argument("--out", default=None, help="work folder (default: a temp folder)")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    root = Path(args.out or tempfile.mkdtemp(prefix="patchflow-scaling-"))
    root.mkdir(parents=True, exist_ok=True)
    job = write_job(root, args.views, w, h, args.preset, args.scorer)
    rows = []
    for n in [int(x) for x in args.nodes.split(",")]:
        t0 = time.perf_counter()
        with LocalCluster(num_nodes=n, num_cpus_per_node=1) as cluster:
            up = time.perf_counter() - t0
            r = run_once(job, cluster)
        s = r["summary"]
        rows.append({"nodes": n, "cluster_start_s": up, "wall_s": r["wall_s"],
                     "tasks_s": max(v for k, v in s["timings"].items() if k not in ("import", "total")),
                     "computed": sum(s["computed"].values())})
        print(f"{n} node(s): job wall {r['wall_s']:.1f} s (task graph {rows[-1]['tasks_s']:.1f} s, "
              f"{rows[-1]['computed']} tasks), cluster start {up:.1f} s", flush=True)
    base = rows[0]
    print(f"\n{args.views} views {w}x{h}, preset {args.preset}, scorer {args.scorer}, one CPU per node")
    print(f"{'nodes':>5} {'job wall s':>11} {'graph s':>8} {'speed-up (wall)':>16} {'speed-up (graph)':>17}")
    for r in rows:
        print(f"{r['nodes']:>5} {r['wall_s']:>11.1f} {r['tasks_s']:>8.1f} "
              f"{base['wall_s'] / r['wall_s']:>16.2f} {base['tasks_s'] / r['tasks_s']:>17.2f}")
    if args.out is None:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
