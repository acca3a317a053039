"""MVSNet folders (`service/scenes/mvsnet.py`): cam and pair files, frame-numbered views,
partial pair files and zero-source views (reader, task graph, end to end on DTU photos), and
agreement with the COLMAP model of the same DTU scene."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from patchflow.service.errors import PatchflowInputError
from patchflow.service.scenes import read_mvsnet_cam, read_scene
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
    from patchflow.service.job.plan import job_plan

    root = make_frame_mvsnet_scene(tmp_path / "m")
    spec = mvsnet_spec(root, num_source_views=3)
    meta = read_scene(spec).meta
    assert meta.names == ["00000003.jpg", "00000007.jpg", "00000012.jpg", "00000020.jpg"]
    assert meta.ref_views == [0, 1]  # frame 12 has no sources, frame 20 is not listed
    assert meta.sources(0) == [1, 2, 3] and meta.sources(1) == [0, 2, 3]
    assert meta.sources(2) == [] and meta.sources(3) == []
    # Geometric consistency never asks for maps of a view that cannot be reconstructed.
    assert job_plan(spec, meta).stage_views == [[0, 1]] * len(spec.patchmatch.scales)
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
    from patchflow.service.job import dag
    from patchflow.service.job.plan import job_plan

    root = make_mvsnet_scene(tmp_path / "m", n=3)
    lines = (root / "pair.txt").read_text().splitlines()
    lines[lines.index("2") + 1] = "0"  # view 2: no sources; views 0 and 1 still use it
    (root / "pair.txt").write_text("\n".join(lines) + "\n")
    spec = mvsnet_spec(root)
    meta = read_scene(spec).meta
    assert 2 in meta.sources(0) and meta.sources(2) == []
    need = job_plan(spec, meta).stage_views
    assert all(2 not in views for views in need) and need[-1] == [0, 1]

    from patchflow.service.job.importer import import_scene
    from patchflow.service.job.spec import spec_hash
    from patchflow.storage.store import JobStore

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

    from patchflow.storage.store import JobStore

    scene = _dtu_frame_folder(shared_data, tmp_path / "dtu_frames")
    repo = Path(__file__).resolve().parents[1]
    exe = repo / ".venv" / "bin" / "patchflow"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "patchflow"]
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


# --- issue 24 item 2: depth lines written 'depth_min depth_max' (PatchmatchNet's tools) ----------
DTU_FRAMES = (10, 11, 12, 13, 27)


def _dtu_depth_line_folder(shared_data, out: Path, fmt) -> tuple[Path, str, np.ndarray]:
    """dtu_scan24_mvsnet's cams of DTU_FRAMES in `out`, each depth line ('min interval num max')
    rewritten as fmt(min, interval, num, max); every view pairs with all others. Returns the
    folder, the absolute image folder (../dtu_scan24/images) and the files' (5, 2) ranges."""
    mv = require_scene(shared_data, "dtu_scan24_mvsnet")
    images = require_scene(shared_data, "dtu_scan24") / "images"
    (out / "cams").mkdir(parents=True)
    ranges = []
    for fid in DTU_FRAMES:
        lines = (mv / "cams" / f"{fid:08d}_cam.txt").read_text().splitlines()
        k = max(i for i, ln in enumerate(lines) if ln.strip())
        lo, step, num, hi = (float(t) for t in lines[k].split())
        lines[k] = fmt(lo, step, int(num), hi)
        (out / "cams" / f"{fid:08d}_cam.txt").write_text("\n".join(lines) + "\n")
        ranges.append((lo, hi))
    pair = [str(len(DTU_FRAMES))]
    for fid in DTU_FRAMES:
        pair += [str(fid), "4 " + " ".join(f"{j} 10" for j in DTU_FRAMES if j != fid)]
    (out / "pair.txt").write_text("\n".join(pair) + "\n")
    return out, str(images), np.array(ranges)


def _dtu_spec(root: Path, images: str, **scene):
    from patchflow.service.job.spec import spec_from_dict

    return spec_from_dict({"name": "t", "scene": {"type": "mvsnet", "path": str(root), "images_dir": images,
                                                  **scene}, "output": {"store": str(root / "o.zarr")}})


def test_depth_line_min_max_on_dtu_cams(shared_data, tmp_path: Path):
    """Real DTU cams whose depth lines say 'min max': before, read as 'min interval' without a
    word (max = min + max x 191, ~190 m for a scene 0.4-1 m away); now refused under auto,
    naming the file, line, both readings and the fixes; `depth_line: max` gives the files'
    ranges, `interval` is obeyed; MVSNet's own 'min interval' lines still read silently."""
    root, images, want = _dtu_depth_line_folder(shared_data, tmp_path / "mm", lambda lo, s, n, hi: f"{lo:g} {hi:g}")
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(_dtu_spec(root, images))
    msg, lo, hi = str(ei.value), want[0, 0], want[0, 1]
    assert ei.value.path.endswith("00000010_cam.txt") and ei.value.field == "depth", msg
    assert f"line 12 '{lo:g} {hi:g}' is ambiguous" in msg, msg
    assert f"larger than the minimum {lo:g}" in msg and f"gives {lo:g}..{hi:g}" in msg, msg
    assert "5 of 5 cam files" in msg and "scene.depth_line: max" in msg, msg
    assert "'depth_min depth_interval num_depth depth_max'" in msg, msg
    got = read_scene(_dtu_spec(root, images, depth_line="max")).meta.depth_ranges
    np.testing.assert_allclose(got, want, rtol=1e-9)
    got = read_scene(_dtu_spec(root, images, depth_line="interval")).meta.depth_ranges
    np.testing.assert_allclose(got, np.stack([want[:, 0], want[:, 0] + want[:, 1] * 191], axis=1), rtol=1e-9)
    # The job spec's depth_range replaces the lines: they are not read, nothing is refused.
    from patchflow.service.job.spec import spec_from_dict

    spec = _dtu_spec(root, images)
    spec = spec_from_dict({**spec.model_dump(mode="json"), "depth_range": [400.0, 1000.0]})
    assert np.all(read_scene(spec).meta.depth_ranges == [400.0, 1000.0])
    # MVSNet's convention 'min interval' (two values): read under auto, the files' ranges.
    root, images, want = _dtu_depth_line_folder(shared_data, tmp_path / "mi", lambda lo, s, n, hi: f"{lo:g} {s:.9g}")
    got = read_scene(_dtu_spec(root, images)).meta.depth_ranges
    np.testing.assert_allclose(got, want, rtol=1e-5)


def _cli(argv: list[str]) -> tuple[int, str, str]:
    import contextlib
    import io

    from patchflow.service import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def test_spec_check_depth_line_0_5_7_5(tmp_path: Path):
    """The issue's folder: lines '0.5 7.5'. Before, `spec --check` said 'depth 1.433..1433'
    and exit 0: 7.5 read as an interval (max 0.5 + 7.5 x 191 = 1433), then the degenerate-range
    guard (max/min at most 1000) raised the min to 1433 / 1000 without a word. Now auto exits 2
    naming the cam file; `max` reads 0.5..7.5; `interval` is obeyed and the raised min is said."""
    import yaml

    root = make_mvsnet_scene(tmp_path / "m", n=3)
    for cam in (root / "cams").iterdir():
        cam.write_text(cam.read_text().replace("3.0 0.05 64 6.15", "0.5 7.5"))

    def check(**scene):
        f = tmp_path / "job.yaml"
        f.write_text(yaml.safe_dump({"name": "t", "scene": {"type": "mvsnet", "path": str(root), **scene},
                                     "output": {"store": "out/job.zarr"}}))
        return _cli(["spec", "--check", str(f)])

    code, out, err = check()
    assert code == 2 and "00000000_cam.txt: field 'depth': line 12 '0.5 7.5' is ambiguous" in err, err
    assert "gives depth 0.5..1433" in err and "'0.5 0.0366492 192 7.5'" in err, err
    code, out, err = check(depth_line="max")
    assert code == 0 and "depth 0.5..7.5" in out and "read as 'depth_min depth_max'" in out, out + err
    assert "raised" not in out
    code, out, err = check(depth_line="interval")
    assert code == 0 and "depth 1.433..1433" in out, out + err
    assert "depth min of 3 view(s) raised to max x 0.001" in out and "0.5 -> 1.433" in out, out
    assert not (tmp_path / "out").exists()  # --check writes no store


def test_depth_line_beyond_parallax(tmp_path: Path):
    """A 'min interval' line whose interval is below the minimum but whose implied max lies
    beyond any parallax between the cameras is refused under auto (no 'min max' reading is
    offered: it would be empty); `parallax_limits` of a known rig; explicit interval obeyed."""
    from patchflow.service.scenes.mvsnet import parallax_limits

    root = make_mvsnet_scene(tmp_path / "m", n=3)  # centres x = -0.5, 0, 0.5; f = 28.8 px
    meta = read_scene(mvsnet_spec(root)).meta
    np.testing.assert_allclose(parallax_limits(meta.cam_T_world, meta.K), [28.8, 14.4, 28.8])
    cam = root / "cams" / "00000001_cam.txt"
    cam.write_text(cam.read_text().replace("3.0 0.05 64 6.15", "3.0 0.5"))  # max 3 + 0.5 x 191
    with pytest.raises(PatchflowInputError) as ei:
        read_scene(mvsnet_spec(root))
    msg = str(ei.value)
    assert ei.value.path.endswith("00000001_cam.txt") and "1 of 3 cam files" in msg, msg
    assert "beyond 14.4 no camera pair sees 1 px of parallax" in msg and "larger than" not in msg, msg
    assert "PatchmatchNet" not in msg and "scene.depth_line: interval" in msg, msg
    spec = mvsnet_spec(root, scene={"type": "mvsnet", "path": str(root), "depth_line": "interval"})
    np.testing.assert_allclose(read_scene(spec).meta.depth_ranges[1], [3.0, 98.5])
    with pytest.raises(PatchflowInputError, match=r"line 12 '3.0 0.5' read as 'depth_min depth_max'"):
        read_scene(mvsnet_spec(root, scene={"type": "mvsnet", "path": str(root), "depth_line": "max"}))


def test_depth_line_keeps_store_hashes():
    """Stores made before scene.depth_line existed keep resuming: auto and interval (what every
    older spec meant) hash as before; max, which changes the ranges, hashes differently."""
    from patchflow.service.job.spec import spec_from_dict, spec_hash

    def h(**scene):
        # last_stage_window 'full': what every spec meant before that field (issue 26) existed
        return spec_hash(spec_from_dict({"name": "t", "scene": {"type": "mvsnet", "path": "/data/scene", **scene},
                                         "patchmatch": {"last_stage_window": "full"},
                                         "output": {"store": "/data/o.zarr"}}))

    # spec_hash of this spec computed by patchflow at 186c175, before the field existed.
    before = "6910d901f34e90687dccb61c5bd12cf477642fbc2d0823603347a262eb11ee29"
    assert h() == h(depth_line="interval") == before
    assert h(depth_line="max") != before
