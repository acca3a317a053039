"""Fused point count and fusion time of a finished job store, fusion step by fusion step.

Refuses nothing and changes only the store's fused parts (and confidence): it reruns every
fusion part of the job with overwrite, on a copy of the store unless --in-place, and prints
points, reconstructed reference pixels and seconds. Uses only `fusion_step(spec, store, views,
part, overwrite)`, so the same command measures older checkouts (PYTHONPATH=<checkout>) for an
A/B on one machine:

    .venv/bin/python benchmarks/fusion_views.py /tmp/patchflow_real/temple.zarr [--in-place]
    .venv/bin/python benchmarks/fusion_views.py STORE --set min_cost_confidence=0.5 --export /tmp/e
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store", type=Path, help="a job store whose PatchMatch stages are complete")
    ap.add_argument("--in-place", action="store_true", help="rewrite the store's fused parts instead of a copy's")
    ap.add_argument("--json", type=Path, help="also write the figures as JSON here")
    ap.add_argument("--export", type=Path, metavar="DIR",
                    help="then export the maps (npy: depth_raw/, depth/, confidence/) here, for "
                    "`patchflow eval --depth-dir DIR`")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a fusion option for this measurement (JSON value), e.g. "
                    "--set min_cost_confidence=0.5; repeatable")
    args = ap.parse_args(argv)

    from patchflow.service.job import dag
    from patchflow.service.job.fusion_step import fusion_step
    from patchflow.service.job.spec import spec_from_dict
    from patchflow.storage.store import JobStore

    path = args.store
    tmp = None
    if not args.in_place:
        tmp = Path(tempfile.mkdtemp(prefix="fusion_views_"))
        shutil.copytree(path, tmp / path.name)
        path = tmp / path.name
    try:
        store = JobStore.open(path)
        d = json.loads(store.job_json)
        # an older checkout does not know newer fusion fields: measure it with its own defaults
        from patchflow.pipeline.options import FusionOptions

        d["fusion"] = {k: v for k, v in (d.get("fusion") or {}).items() if k in FusionOptions.model_fields}
        for item in args.set:
            key, _, value = item.partition("=")
            d["fusion"][key.strip()] = json.loads(value)
        spec = spec_from_dict(d, source=str(path))
        meta = store.read_scene()
        refs = sorted(int(v) for v in meta.ref_views)
        groups = [refs[i:i + dag.FUSION_GROUP_SIZE] for i in range(0, len(refs), dag.FUSION_GROUP_SIZE)]
        t0 = time.perf_counter()
        points = pixels = 0
        for p, views in enumerate(groups):
            out = fusion_step(spec, store, views, p, overwrite=True)
            points += int(out.get("points", 0))
            pixels += int(out.get("pixels", 0) or 0)
        seconds = time.perf_counter() - t0
        res = {"store": str(args.store), "ref_views": len(refs), "parts": len(groups), "points": points,
               "reconstructed_pixels": pixels or None, "seconds": round(seconds, 2)}
        if args.export:
            from patchflow.service.job.export import export_store

            export_store(store, args.export, ["npy"], progress=False)
        print(json.dumps(res))
        if args.json:
            args.json.write_text(json.dumps(res, indent=2))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
