"""Import benchmark: strecha_fountain_p11 (11 views, 3072x2048 JPEG) at full resolution.

Reads and validates the scene, writes cameras and working images into a fresh job store in a
temporary folder, and prints the time of each phase and the store size. Not a test.

    .venv/bin/python benchmarks/import_bench.py [--max-image-size-px 3072] [--scene PATH]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from patchflow.service.job.importer import import_scene  # noqa: E402
from patchflow.service.scenes import read_scene  # noqa: E402
from patchflow.service.job.spec import spec_from_dict, spec_hash  # noqa: E402
from patchflow.storage.store import JobStore  # noqa: E402


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_scene = Path(os.environ.get("PATCHFLOW_SHARED_DATA", REPO.parent / "shared" / "data")) / "strecha_fountain_p11"
    ap.add_argument("--scene", type=Path, default=default_scene, help="COLMAP scene folder")
    ap.add_argument("--max-image-size-px", type=int, default=3072, help="working size (3072 = full)")
    args = ap.parse_args(argv)
    if not args.scene.is_dir():
        print(f"error: scene not found at {args.scene}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="pf_import_") as tmp:
        store_path = Path(tmp) / "job.zarr"
        spec = spec_from_dict(
            {
                "name": "import-bench",
                "scene": {"type": "colmap", "path": str(args.scene)},
                "max_image_size_px": args.max_image_size_px,
                "output": {"store": str(store_path)},
            }
        )
        t0 = time.perf_counter()
        scene = read_scene(spec)
        t_read = time.perf_counter() - t0
        store = JobStore.create(store_path, spec.model_dump_json(), spec_hash(spec))
        t1 = time.perf_counter()
        meta = import_scene(spec, store)
        t_import = time.perf_counter() - t1
        t2 = time.perf_counter()
        import_scene(spec, store)  # resumed: everything complete, nothing rewritten
        t_resume = time.perf_counter() - t2
        size = _dir_bytes(store_path)
        h, w = (int(x) for x in meta.sizes[0])
        raw = sum(int(s[0]) * int(s[1]) * 3 for s in meta.sizes)
        src = sum(p.stat().st_size for p in scene.image_paths)
        print(f"scene            {args.scene.name}: {meta.num_views} views, working {w}x{h}")
        print(f"read_scene       {t_read:.2f} s (cameras, points, view selection, image headers)")
        print(f"import_scene     {t_import:.2f} s ({meta.num_views / t_import:.2f} images/s; includes read_scene and decode check)")
        print(f"resume (no-op)   {t_resume:.2f} s")
        print(f"store size       {size / 2**20:.1f} MiB (raw RGB {raw / 2**20:.1f} MiB, source JPEGs {src / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
