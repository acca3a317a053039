"""Local mode end to end (embedded Ray, real Zarr store) on tiny synthetic scenes, plus the
task graph's structure (closure of views, dependencies without stage barriers)."""
from __future__ import annotations

import math
import os
import dataclasses
import threading
from pathlib import Path

import numpy as np
import pytest

from patchflow.pipeline.camera import scaled_size
from patchflow.service.job import dag, steps
from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.runner import run_job
from patchflow.service.job.spec import JobSpec, spec_from_dict
from patchflow.service.job.plan import JobPlan, job_plan
from patchflow.storage.store import JobStore


def write_tiny_scene(root: Path, num_views: int = 4, height: int = 48, width: int = 64,
                     seed: int = 0) -> Path:
    """A tiny synthetic COLMAP scene under root/scene (rendered once per folder)."""
    from patchflow.pipeline.synthetic import make_scene
    from patchflow.service.scenes.demo import write_colmap_scene

    scene_dir = root / "scene"
    if not (scene_dir / "sparse").is_dir():
        scene = make_scene("demo", num_views=num_views, height=height, width=width, seed=seed)
        write_colmap_scene(scene, scene_dir)
    return scene_dir


def tiny_spec(scene_dir: Path, store: Path, **over) -> JobSpec:
    """A job over a tiny scene that runs in seconds (ncc scorer, 2/1/1 iterations)."""
    d = {
        "name": "tiny",
        "scene": {"type": "colmap", "path": str(scene_dir)},
        "num_source_views": 2,
        "max_image_size_px": 64,
        "patchmatch": {"scales": [0.125, 0.25, 0.5], "iterations_per_scale": [2, 1, 1], "scorer": "ncc", "fused_kernel": "off"},
        "fusion": {"min_consistent_views": 1},
        "output": {"store": str(store)},
        "compute": {"mode": "local", "num_cpus": 2},
    }
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(d.get(k), dict) and k != "compute":
            d[k] = {**d[k], **v}
        else:
            d[k] = v
    return spec_from_dict(d, source="<test>")


def stage_markers(store: JobStore, spec: JobSpec, meta) -> dict[tuple[int, int], dict]:
    out = {}
    for k, views in enumerate(job_plan(spec, meta).stage_views):
        for v in views:
            out[(k, v)] = store.marker("maps", k, v)
    return out


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return write_tiny_scene(tmp_path_factory.mktemp("tinyscene"))


def test_local_run_writes_everything_then_rerun_skips(scene_dir, tmp_path):
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr")
    first = run_job(spec, progress=False)
    assert first.state == "done"
    store = JobStore.open(spec.output.store)
    assert store.get_state() == "done"
    meta = store.read_scene()
    n = meta.num_views
    assert n == 4 and sorted(meta.ref_views) == list(range(n))
    markers = stage_markers(store, spec, meta)
    assert len(markers) == 3 * n
    for (k, v), m in markers.items():
        assert m is not None, f"stage {k} view {v} not complete"
        assert m["run_id"] == first.run_id
        maps = store.read_maps(k, v)
        assert tuple(maps.depth.shape) == scaled_size(48, 64, spec.patchmatch.scales[k])
        lo, hi = meta.depth_ranges[v]
        d = maps.depth.numpy()
        assert np.isfinite(d).all() and (d >= lo * 0.999).all() and (d <= hi * 1.001).all()
    assert first.computed == {"stage0": n, "stage1": n, "stage2": n, "fusion": 2}
    # the engine's own task-seconds, inside the stage tasks' end-to-end ones
    t = first.timings
    assert 0 < t["engine_task_seconds"] <= t["stage_task_seconds"] <= (os.cpu_count() or 1) * t["total"]
    ply = Path(first.ply)
    assert ply.is_file() and ply.stat().st_size > 200
    assert store.fused_count() > 0
    header = ply.read_bytes()[:400].decode("latin-1")
    assert f"element vertex {store.fused_count()}" in header

    before = {key: (m["run_id"], m["done_at"], m["pid"]) for key, m in markers.items()}
    ply_mtime = ply.stat().st_mtime_ns
    second = run_job(spec, progress=False)
    assert second.state == "done" and second.run_id != first.run_id
    assert second.computed == {} and second.timings["engine_task_seconds"] == 0
    assert second.skipped == {"stage0": n, "stage1": n, "stage2": n, "fusion": 2}
    after = {key: (m["run_id"], m["done_at"], m["pid"])
             for key, m in stage_markers(store, spec, meta).items()}
    assert after == before
    assert ply.stat().st_mtime_ns == ply_mtime


def test_ref_view_subset_computes_geometric_closure(scene_dir, tmp_path, shared_ray):
    spec0 = tiny_spec(scene_dir, tmp_path / "job.zarr")
    from patchflow.service.scenes import read_scene

    names = read_scene(spec0).meta.names
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr", ref_views=[names[0]])
    summary = run_job(spec, progress=False)
    assert summary.state == "done" and summary.ref_views == [0]
    store = JobStore.open(spec.output.store)
    meta = store.read_scene()
    src = meta.sources(0)
    assert len(src) == 2
    # finest stage: only the reference view; below it the view and its sources (closure)
    need = job_plan(spec, meta).stage_views
    assert need[2] == [0]
    assert set(need[1]) == {0, *src}
    for k, views in enumerate(need):
        for v in range(meta.num_views):
            assert store.maps_done(k, v) == (v in views), (k, v)
    assert summary.computed["stage1"] == len(need[1])
    assert Path(summary.ply).is_file()


def test_results_do_not_depend_on_scheduling(scene_dir, tmp_path, shared_ray):
    """Per-(stage, view) seeds: a second store of the same job gives identical maps."""
    a = tiny_spec(scene_dir, tmp_path / "a.zarr", ref_views=None)
    b = tiny_spec(scene_dir, tmp_path / "b.zarr", compute={"mode": "local", "num_cpus": 1})
    run_job(a, progress=False)
    run_job(b, progress=False)
    sa, sb = JobStore.open(a.output.store), JobStore.open(b.output.store)
    for v in range(4):
        da, db = sa.read_maps(2, v).depth.numpy(), sb.read_maps(2, v).depth.numpy()
        np.testing.assert_array_equal(da, db)
    assert steps.stage_seed(0, 1, 2) == steps.stage_seed(0, 1, 2)
    assert len({steps.stage_seed(0, k, v) for k in range(3) for v in range(50)}) == 150


def test_gpu_request_on_cpu_cluster_fails_clearly(scene_dir, tmp_path, shared_ray):
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr",
                     compute={"mode": "ray", "address": "auto", "num_gpus_per_task": 1})
    done = threading.Event()
    err: list[BaseException] = []

    def go():
        try:
            run_job(spec, progress=False)
        except BaseException as e:  # noqa: BLE001
            err.append(e)
        done.set()

    threading.Thread(target=go, daemon=True).start()
    assert done.wait(60), "run_job hung instead of refusing a GPU task on a CPU-only cluster"
    assert err and isinstance(err[0], PatchflowInputError)
    assert "GPU" in str(err[0]) and "num_gpus_per_task" in str(err[0])
    assert JobStore.open(spec.output.store).get_state() == "failed"


def test_cancel_event_stops_the_job(scene_dir, tmp_path, shared_ray):
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr")
    ev = threading.Event()
    ev.set()
    summary = run_job(spec, progress=False, cancel_event=ev)
    assert summary.state == "cancelled"
    assert JobStore.open(spec.output.store).get_state() == "cancelled"


def test_cancel_mid_run_keeps_finished_work(scene_dir, tmp_path, shared_ray):
    """Cancelled after its first task: no PLY, finished maps stay valid, a rerun completes
    and does not redo them."""
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr")
    ev = threading.Event()
    events: list[dict] = []

    def on_event(e: dict) -> None:
        events.append(e)
        ev.set()

    summary = run_job(spec, progress=False, cancel_event=ev, on_event=on_event)
    assert summary.state == "cancelled" and summary.ply is None
    store = JobStore.open(spec.output.store)
    assert store.get_state() == "cancelled"
    meta = store.read_scene()
    done = {(k, v) for k in range(3) for v in range(meta.num_views) if store.maps_done(k, v)}
    for k, v in done:  # whatever is marked done reads back whole
        assert np.isfinite(store.read_maps(k, v).depth.numpy()).any()
    assert len(events) >= 1 and len(done) < 3 * meta.num_views
    again = run_job(spec, progress=False)
    assert again.state == "done" and Path(again.ply).is_file()
    assert sum(again.skipped.values()) >= len(done)


def test_refinement_stage_at_the_same_scale(scene_dir, tmp_path, shared_ray):
    """A last stage at the previous stage's scale (the `quality` preset's refinement): its
    geometric consistency reads the sources' maps of that same scale; the job completes."""
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr",
                     patchmatch={"scales": [0.25, 0.5, 1.0, 1.0], "iterations_per_scale": [2, 1, 1, 1]})
    summary = run_job(spec, progress=False)
    assert summary.state == "done" and summary.counts["stage3"] == 4
    store = JobStore.open(spec.output.store)
    a, b = store.read_maps(2, 0), store.read_maps(3, 0)
    assert a.depth.shape == b.depth.shape
    assert not np.array_equal(a.depth.numpy(), b.depth.numpy())  # it refined something
    assert Path(summary.ply).is_file()


def six_view_plan() -> JobPlan:
    """Three stages over views 0-3 (a chain of sources) and 4-5 (each other's source), fused in
    two groups, with geometric consistency."""
    pairs = np.array([[1, -1], [0, 2], [1, 3], [2, -1], [5, -1], [4, -1]])
    return JobPlan(
        feature_views=[],
        stage_views=[[0, 1, 2, 3, 4, 5]] * 3,
        fusion_groups=[[0, 1, 2, 3], [4, 5]],
        sources={v: [int(j) for j in pairs[v] if j >= 0] for v in range(6)},
        geometric_consistency=True,
    )


def test_task_graph_has_no_stage_barrier():
    """Stage k of view i waits for stage k-1 of i and of its sources only."""
    plan = six_view_plan()
    deps = dag.task_deps(plan)
    T = dag.TaskId
    assert deps[T("stage", 0, 2)] == []
    assert set(deps[T("stage", 1, 2)]) == {T("stage", 0, 2), T("stage", 0, 1), T("stage", 0, 3)}
    assert set(deps[T("stage", 2, 4)]) == {T("stage", 1, 4), T("stage", 1, 5)}
    assert set(deps[T("fusion", -1, 1)]) == {T("stage", 2, 4), T("stage", 2, 5)}
    assert set(deps[T("ply")]) == {T("fusion", -1, 0), T("fusion", -1, 1)}
    # keys come in submission order: every dependency before its dependent
    order = {t: i for i, t in enumerate(deps)}
    assert all(order[d] < order[t] for t, ds in deps.items() for d in ds)
    plan = dataclasses.replace(plan, geometric_consistency=False)  # the plan is frozen
    assert dag.task_deps(plan)[T("stage", 1, 2)] == [T("stage", 0, 2)]


def test_check_resources_refuses_impossible_tasks():
    nodes = [{"Alive": True, "Resources": {"CPU": 2.0}}, {"Alive": False, "Resources": {"GPU": 4.0}}]
    dag.check_resources({"num_cpus": 1, "num_gpus": 0}, nodes)
    with pytest.raises(PatchflowInputError, match="GPU"):
        dag.check_resources({"num_cpus": 1, "num_gpus": 1}, nodes)
    with pytest.raises(PatchflowInputError, match="CPU"):
        dag.check_resources({"num_cpus": 4, "num_gpus": 0}, nodes)


def test_units_batch_cheap_stage_tasks_in_topological_order():
    """Batches hold tasks of one stage only, in view order; complete tasks get no unit; every
    dependency of a unit's task lies in an earlier unit (or in the same batch: never)."""
    T = dag.TaskId
    plan = dataclasses.replace(six_view_plan(), complete=frozenset({T("stage", 0, 1)}))
    units = dag.plan_units(plan, [4, 2, 1])
    stage0 = [u for u in units if u.tasks[0].kind == "stage" and u.tasks[0].stage == 0]
    assert [[t.index for t in u.tasks] for u in stage0] == [[0, 2, 3, 4], [5]]
    assert stage0[0].kind == "stagebatch" and stage0[0].label() == "stage0/views0-4x4"
    stage1 = [u for u in units if u.tasks[0].kind == "stage" and u.tasks[0].stage == 1]
    assert [len(u.tasks) for u in stage1] == [2, 2, 2]
    assert all(len(u.tasks) == 1 for u in units if u.tasks[0].kind == "stage" and u.tasks[0].stage == 2)
    flat = [t for u in units for t in u.tasks]
    assert T("stage", 0, 1) not in flat and len(flat) == len(dag.task_deps(plan)) - 1
    where = {t: i for i, u in enumerate(units) for t in u.tasks}
    deps = dag.task_deps(plan)
    for t, i in where.items():
        for d in deps[t]:
            assert d in plan.complete or where[d] < i, (t, d)


def test_stage_batch_sizes_follow_the_work_per_task(scene_dir, tmp_path):
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr")
    from patchflow.service.scenes import read_scene

    meta = read_scene(spec).meta
    plan = dag.plan_job(spec, meta, JobStore.create(tmp_path / "job.zarr", spec.model_dump_json()))
    work = [dag.stage_work(spec, meta, k, 0) for k in range(3)]
    assert work[0] < work[1] < work[2]
    sizes = dag.stage_batch_sizes(spec, meta, plan, target=work[1] * 2)
    assert sizes[0] > sizes[1] >= sizes[2] >= 1 and sizes[1] == 2
    assert dag.stage_batch_sizes(spec, meta, plan, target=0) == [1, 1, 1]
    n = len(plan.stage_views[0])
    assert max(dag.stage_batch_sizes(spec, meta, plan, target=1e12)) == min(n, dag.MAX_STAGE_BATCH)
    # Two task slots: no batch takes more than half a stage, so both nodes of a cluster get work.
    two = dag.stage_batch_sizes(spec, meta, plan, target=1e12, slots=2.0)
    assert max(two) == min(math.ceil(n / 2), dag.MAX_STAGE_BATCH) and max(two) < n
    assert dag.task_slots({"num_cpus": 1.0}, 2.0) == 2.0 and dag.task_slots({"num_cpus": 4.0}, 2.0) == 1.0


def test_windowed_run_holds_at_most_window_refs(scene_dir, tmp_path, shared_ray, monkeypatch):
    """With a window of 2 the driver never has more than 2 units in flight, and the maps
    equal those of a run with everything submitted at once and no batching."""
    monkeypatch.setenv("PATCHFLOW_TASK_WINDOW", "2")
    a = tiny_spec(scene_dir, tmp_path / "a.zarr")
    sa = run_job(a, progress=False)
    assert sa.state == "done" and sa.ray["window"] == 2
    assert 1 <= sa.ray["max_in_flight"] <= 2
    assert sa.computed == {"stage0": 4, "stage1": 4, "stage2": 4, "fusion": 2}
    monkeypatch.setenv("PATCHFLOW_TASK_WINDOW", "1000")
    monkeypatch.setattr(dag, "BATCH_TARGET_WORK", 0)
    b = tiny_spec(scene_dir, tmp_path / "b.zarr")
    sb = run_job(b, progress=False)
    assert sb.ray["units"] == 3 * 4 + 1 + 1 and sb.ray["units"] > sa.ray["units"]
    A, B = JobStore.open(a.output.store), JobStore.open(b.output.store)
    for k in range(3):
        for v in range(4):
            np.testing.assert_array_equal(A.read_maps(k, v).depth.numpy(), B.read_maps(k, v).depth.numpy())
    assert A.fused_count() == B.fused_count()


@pytest.fixture(scope="module")
def sequence_dir(tmp_path_factory) -> Path:
    """A 30-view synthetic sequence (cameras on an arc), 128 x 96 px."""
    return write_tiny_scene(tmp_path_factory.mktemp("sequence"), num_views=30, height=96, width=128)


def test_scattered_reference_views_fuse_to_a_cloud(sequence_dir, tmp_path, shared_ray):
    """10 reference views spread over a 30-view sequence (1, 4, .., 28): their pair sources are
    computed only at the coarser stages (geometric consistency). Fusion reads every view with
    maps at its finest stage, so the cloud is not empty (fused as before, against the pair
    sources' final-stage maps only, it is: no reference has 2 reference views among its
    sources), and each reference's confidence is stored."""
    from patchflow.pipeline.fusion import fuse_view
    from patchflow.service.job.fusion_step import cloud_warnings, fusion_options, map_getter
    from patchflow.service.scenes import read_scene

    names = read_scene(tiny_spec(sequence_dir, tmp_path / "job.zarr")).meta.names
    refs = [names[i] for i in range(1, 30, 3)]
    spec = tiny_spec(sequence_dir, tmp_path / "job.zarr", ref_views=refs, max_image_size_px=128,
                     fusion={"min_consistent_views": 2})
    store = JobStore.create(spec.output.store, spec.model_dump_json())
    steps.import_step(spec, store)
    meta = store.read_scene()
    whole = job_plan(spec, meta)
    finest, sources = whole.finest_stage, whole.fusion_sources
    ref_ids = [int(v) for v in meta.ref_views]
    assert len(ref_ids) == 10 and all(finest[v] == 2 for v in ref_ids)
    assert all(len(set(meta.sources(v)) & set(ref_ids)) < 2 for v in ref_ids)
    assert all(set(meta.sources(v)) <= set(sources[v]) for v in ref_ids)
    # A fusion task plans only its own references, and gets what the whole job's plan says.
    mine = job_plan(spec, meta, fusion_refs=ref_ids[3:5])
    assert (mine.finest_stage, mine.fusion_sources) == (finest, {v: sources[v] for v in ref_ids[3:5]})
    plan = dag.plan_job(spec, meta, store)
    fusion_deps = {t for p in range(len(plan.fusion_groups)) for t in dag.task_deps(plan)[dag.TaskId("fusion", -1, p)]}
    assert any(t.stage == 1 for t in fusion_deps)  # waits for sources' coarser (finest) stage

    summary = run_job(spec, progress=False)
    assert summary.state == "done"
    points = store.fused_count()
    pixels = sum(store.marker("fused", p)["reconstructed_pixels"] for p in store.fused_parts())
    print(f"\n[scattered refs, 10 of 30 views] {points} points of {pixels} reconstructed pixels")
    assert points > 0 and pixels == 10 * 96 * 128
    assert bool(summary.warnings) == (points < 0.01 * pixels) and summary.warnings == cloud_warnings(store)
    old = map_getter(store, 2)  # what fusion read before: final-stage maps of the pair sources
    assert sum(len(fuse_view(v, meta, old, None, fusion_options(spec))[0]) for v in ref_ids) == 0
    for v in ref_ids:
        assert store.confidence_done(v)
        c = store.read_confidence(v)
        assert c["confidence"].shape == tuple(meta.sizes[v])
        assert 0 <= c["confidence"].min() and c["confidence"].max() <= 1
        keep = c["keep"].astype(bool)
        assert np.all(c["consistent_views"][keep] >= 2)
        assert store.marker("confidence", v)["sources"] == sources[v]


def test_empty_cloud_warns_in_summary_and_inspect(sequence_dir, tmp_path):
    """One reference view, no geometric consistency: no other view has maps, so its PLY has no
    points; `patchflow run` says so in its summary, with the reason, and so does `inspect`."""
    import json
    import os
    import subprocess
    import sys

    from patchflow.service.scenes import read_scene

    spec0 = tiny_spec(sequence_dir, tmp_path / "job.zarr")
    d = json.loads(spec0.model_dump_json())
    d["ref_views"] = [read_scene(spec0).meta.names[5]]
    d["patchmatch"]["geometric_consistency"] = False
    d["fusion"]["min_consistent_views"] = 2
    job = tmp_path / "job.json"
    job.write_text(json.dumps(d))
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    cli = [sys.executable, "-m", "patchflow"]
    r = subprocess.run(cli + ["run", str(job), "--no-progress"], capture_output=True, text=True, env=env,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert "warning: the fused point cloud has 0 points" in r.stdout
    assert "scattered reference views" in r.stdout and "min_consistent_views" in r.stdout
    r = subprocess.run(cli + ["inspect", str(tmp_path / "job.zarr")], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "warning   the fused point cloud has 0 points" in r.stdout and "scattered" in r.stdout
    r = subprocess.run(cli + ["inspect", "--json", str(tmp_path / "job.zarr")], capture_output=True,
                       text=True, env=env, timeout=300)
    out = json.loads(r.stdout)
    assert len(out["warnings"]) == 1 and out["confidence"] == [5]
    r = subprocess.run(cli + ["export", str(tmp_path / "job.zarr"), "--out", str(tmp_path / "export"),
                              "--formats", "ply", "--quiet"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0 and "warning: the fused point cloud has 0 points" in r.stderr
    # too strict thresholds: a dense job whose fusion asks for more agreeing views than it has
    d["ref_views"] = list(read_scene(spec0).meta.names[4:7])
    d["patchmatch"]["geometric_consistency"] = True
    d["fusion"] = {"min_consistent_views": 12, "max_fusion_views": 10}
    d["output"]["store"] = str(tmp_path / "strict.zarr")
    job.write_text(json.dumps(d))
    r = subprocess.run(cli + ["run", str(job), "--no-progress", "--json"], capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    w = json.loads(r.stdout)["warnings"]
    assert len(w) == 1 and "thresholds too strict" in w[0] and "min_consistent_views=12" in w[0]
