"""MVSNet folders (`service/scenes/mvsnet.py`): cam and pair files, frame-numbered views,
partial pair files and zero-source views (reader, task graph, end to end on DTU photos), and
agreement with the COLMAP model of the same DTU scene."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.errors import PatchflowInputError
from service.scenes import read_mvsnet_cam, read_scene
from tests.conftest import require_scene
from tests.scene_builders import (
    _dtu_frame_folder,
    check_meta,
    make_frame_mvsnet_scene,
    make_mvsnet_scene,
    mvsnet_spec,
    real_spec,
)


def test_dtu_colmap_and_mvsnet_agree(shared_data):
    a_root = require_scene(shared_data, "dtu_scan24")
    b_root = require_scene(shared_data, "dtu_scan24_mvsnet")
    for max_px in (1600, 800):
        a = read_scene(real_spec(a_root, "colmap", max_image_size_px=max_px)).meta
        b = read_scene(real_spec(b_root, "mvsnet", max_image_size_px=max_px)).meta
        assert a.names == b.names
        np.testing.assert_array_equal(a.sizes, b.sizes)
        np.testing.assert_allclose(a.K, b.K, rtol=0, atol=1e-6)
        np.testing.assert_allclose(a.cam_T_world, b.cam_T_world, rtol=0, atol=1e-6)
    # Both apply the same view-selection rule: the same best source views.
    np.testing.assert_array_equal(a.pairs[:, :3], b.pairs[:, :3])
    # Same depth-range rule (MVSNet's from its cam files): close for most views.
    rel = np.abs(a.depth_ranges - b.depth_ranges) / b.depth_ranges
    assert np.median(rel) < 0.01


def test_mvsnet_reader(tmp_path: Path):
    root = make_mvsnet_scene(tmp_path / "m", n=4)
    meta = read_scene(mvsnet_spec(root, num_source_views=2)).meta
    check_meta(meta, 4, 1600)
    np.testing.assert_allclose(meta.depth_ranges[0], [3.0, 6.15])
    assert meta.names == [f"{i:08d}.png" for i in range(4)]
    assert meta.sources(0) == [1, 2]
    # Depth line with min, interval, num only: max = min + interval * (num - 1).
    cam = root / "cams" / "00000000_cam.txt"
    cam.write_text(cam.read_text().replace("3.0 0.05 64 6.15", "3.0 0.05 61"))
    _, _, dr = read_mvsnet_cam(cam)
    assert dr == pytest.approx((3.0, 6.0))


def test_mvsnet_frame_ids_partial_pairs_and_zero_sources(tmp_path: Path):
    """Frame-numbered views, a pair.txt listing a subset, a zero-source row: read (before,
    the first two were refused), the zero-source and unlisted views are sources only."""
    from service.steps import needed_views

    root = make_frame_mvsnet_scene(tmp_path / "m")
    spec = mvsnet_spec(root, num_source_views=3)
    meta = read_scene(spec).meta
    assert meta.names == ["00000003.jpg", "00000007.jpg", "00000012.jpg", "00000020.jpg"]
    assert meta.ref_views == [0, 1]  # frame 12 has no sources, frame 20 is not listed
    assert meta.sources(0) == [1, 2, 3] and meta.sources(1) == [0, 2, 3]
    assert meta.sources(2) == [] and meta.sources(3) == []
    # Geometric consistency never asks for maps of a view that cannot be reconstructed.
    assert needed_views(meta, spec) == [[0, 1]] * len(spec.patchmatch.scales)
    # ref_views naming them: the error names pair.txt (and its line), not sparse points.
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(mvsnet_spec(root, ref_views=["00000003.jpg", "00000012.jpg"]))
    msg = str(ei.value)
    assert ei.value.field == "ref_views[1]" and ei.value.path.endswith("pair.txt"), msg
    assert "pair.txt (line 7) lists no source views" in msg and "sparse points" not in msg, msg
    with pytest.raises(PatchflowInputError, match="pair.txt does not list it") as ei:
        read_scene(mvsnet_spec(root, ref_views=["00000020.jpg"]))
    assert ei.value.field == "ref_views[0]"
    # A pair.txt naming a frame without a camera file names the line.
    (root / "pair.txt").write_text("1\n5\n1 3 10\n")
    with pytest.raises(PatchflowInputError, match="line 2: view 5 has no camera file") as ei:
        read_scene(spec)
    assert ei.value.field == "view id"


def test_zero_source_view_is_left_out_of_the_task_graph(tmp_path: Path):
    """Before: a view with a zero-source pair.txt row that another view uses as a source got
    stage tasks (geometric consistency wants its maps), which crashed in Ray with
    'StageProblem needs at least one source view'."""
    from service import dag, steps

    root = make_mvsnet_scene(tmp_path / "m", n=3)
    lines = (root / "pair.txt").read_text().splitlines()
    lines[lines.index("2") + 1] = "0"  # view 2: no sources; views 0 and 1 still use it
    (root / "pair.txt").write_text("\n".join(lines) + "\n")
    spec = mvsnet_spec(root)
    meta = read_scene(spec).meta
    assert 2 in meta.sources(0) and meta.sources(2) == []
    need = steps.needed_views(meta, spec)
    assert all(2 not in views for views in need) and need[-1] == [0, 1]

    from service.importer import import_scene
    from service.spec import spec_hash
    from storage.store import JobStore

    store = JobStore.create(spec.output.store, spec.model_dump_json(), spec_hash(spec))
    meta = import_scene(spec, store)
    plan = dag.plan_job(spec, meta, store)
    deps = dag.task_deps(plan)
    assert all(t.index != 2 for t in deps if t.kind == "stage")
    assert all(not (d.kind == "stage" and d.index == 2) for ds in deps.values() for d in ds)


def test_mvsnet_frame_ids_end_to_end(shared_data, tmp_path: Path):
    """`patchflow spec ... > job.yaml` then `patchflow run job.yaml --preset fast` (the --help
    example) on real DTU photos in a frame-numbered MVSNet folder with a partial pair.txt and
    a zero-source view that the others use as a source (geometric consistency on): the run
    ends 'done', the preset's values are used, the three listed views have maps and points,
    the two others have no maps; `spec --check` with the zero-source view in ref_views exits 2
    naming pair.txt."""
    import os
    import subprocess
    import sys

    from storage.store import JobStore

    scene = _dtu_frame_folder(shared_data, tmp_path / "dtu_frames")
    repo = Path(__file__).resolve().parents[1]
    exe = repo / ".venv" / "bin" / "patchflow"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "service.cli"]
    env = {**os.environ, "PYTHONPATH": str(repo)}

    def cli(*args, timeout=600):
        return subprocess.run(cmd + list(args), capture_output=True, text=True, env=env, cwd=tmp_path,
                              timeout=timeout)

    res = cli("spec", "--scene-type", "mvsnet", "--scene", "dtu_frames", "--store", "out/job.zarr")
    assert res.returncode == 0, res.stderr
    text = res.stdout.replace("# max_image_size_px: 1600", "max_image_size_px: 320")
    # Set one nested field by uncommenting its block and line (no JIT build in a test).
    text = text.replace("\n# patchmatch:\n", "\npatchmatch:\n").replace("#   fused_kernel: auto", "  fused_kernel: 'off'")
    assert "max_image_size_px: 320" in text and "fused_kernel: 'off'" in text
    (tmp_path / "job.yaml").write_text(text)
    res = cli("run", "job.yaml", "--preset", "fast", "--no-progress", "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Traceback" not in res.stderr and "warning: job.yaml" not in res.stderr, res.stderr
    store = JobStore.open(tmp_path / "out" / "job.zarr")
    assert store.get_state() == "done"
    import json

    job = json.loads(store.job_json)
    assert job["patchmatch"]["iterations_per_scale"] == [4, 2, 1] and job["num_source_views"] == 4
    assert job["patchmatch"]["geometric_consistency"] is True and job["max_image_size_px"] == 320
    meta = store.read_scene()
    assert list(meta.names) == [f"{i:08d}.jpg" for i in (10, 11, 12, 13, 27)]
    assert list(meta.ref_views) == [0, 1, 3]
    stages = range(len(job["patchmatch"]["scales"]))
    assert all(store.maps_done(k, v) for k in stages for v in (0, 1, 3))
    assert not any(store.maps_done(k, v) for k in stages for v in (2, 4))
    last = stages[-1]
    for v in (0, 1, 3):
        depth = np.asarray(store.read_maps(last, v).depth)
        lo, hi = meta.depth_ranges[v]
        valid = depth[depth > 0]
        assert valid.size > 0.5 * depth.size and lo <= np.median(valid) <= hi
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    ply = Path(summary["ply"])
    header = ply.read_bytes()[:400].decode("latin-1")
    n_points = int(header.split("element vertex ")[1].split()[0])
    assert n_points > 100, header
    # ref_views naming the zero-source view: refused before any work, naming pair.txt.
    (tmp_path / "bad.yaml").write_text(text + "ref_views: ['00000012.jpg']\n")
    res = cli("spec", "--check", "bad.yaml", timeout=300)
    assert res.returncode == 2 and "pair.txt" in res.stderr and "ref_views[0]" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr
