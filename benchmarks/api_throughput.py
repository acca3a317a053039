"""REST trigger throughput: N tiny synthetic jobs posted at once to a real `patchflow serve`.

Prints one JSON object: time until every job is final, queue wait and run time per job
(median / max), worker start-up. Not a test. Usage:
  .venv/bin/python benchmarks/api_throughput.py [--jobs 50] [--stores 5] [--workers 2]
--stores S spreads the jobs over S stores (jobs on one store run one after another; the
repeats find their store complete); --stores 0 gives every job its own store.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import httpx  # noqa: E402

from patchflow.pipeline.synthetic import make_scene  # noqa: E402
from patchflow.service.scenes.demo import write_colmap_scene  # noqa: E402
from tests.test_api import Server, auth, tiny_spec, wait_final  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--jobs", type=int, default=50)
    ap.add_argument("--stores", type=int, default=5)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        (root / "stores").mkdir()
        write_colmap_scene(make_scene("demo", num_views=3, height=24, width=32, seed=0), root / "scenes" / "tiny")
        srv = Server(root, workers=a.workers)
        srv.start()
        try:
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                t_ready = time.time()
                while c.get("/healthz").json()["ready_workers"] < a.workers:
                    time.sleep(0.2)
                startup = time.time() - t_ready

                def post(i: int) -> str:
                    store = f"b/{i % a.stores}.zarr" if a.stores else f"b/{i}.zarr"
                    r = c.post("/jobs", json=tiny_spec(f"b{i}", store), headers=auth())
                    r.raise_for_status()
                    return r.json()["id"]

                t0 = time.time()
                with ThreadPoolExecutor(16) as pool:
                    ids = list(pool.map(post, range(a.jobs)))
                t_submit = time.time() - t0
                wait_final(c, ids, timeout=1800)
                t_all = time.time() - t0
                jobs = [c.get(f"/jobs/{i}", headers=auth()).json() for i in ids]
        finally:
            srv.stop()
    wait = [j["started_at"] - j["created_at"] for j in jobs]
    run = [j["finished_at"] - j["started_at"] for j in jobs]
    print(json.dumps({
        "jobs": a.jobs, "stores": a.stores, "workers": a.workers,
        "states": sorted({j["state"] for j in jobs}),
        "workers_ready_s": round(startup, 2), "submit_all_s": round(t_submit, 2),
        "all_final_s": round(t_all, 2), "jobs_per_s": round(a.jobs / t_all, 2),
        "run_s_median": round(statistics.median(run), 3), "run_s_max": round(max(run), 3),
        "queue_wait_s_median": round(statistics.median(wait), 3),
    }, indent=2))


if __name__ == "__main__":
    main()
