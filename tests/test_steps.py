"""The job's steps (service/job/steps.py) called directly, without Ray, on a real Zarr store made
from a real scene (Middlebury temple at 64 px): import, features with their done-markers,
stage tasks that skip when done, per-(stage, view) seeds, and the same maps as the library."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from patchflow.pipeline.camera import scaled_size
from patchflow.pipeline.context import make_view_tensors
from patchflow.pipeline.networks import NETWORK_SCALES
from patchflow.pipeline.patchmatch import reconstruct_views, run_stage, stage_seed
from patchflow.pipeline.types import StageProblem
from patchflow.service.job import steps
from patchflow.service.job.plan import job_plan
from patchflow.service.job.spec import JobSpec, spec_from_dict
from patchflow.storage.store import JobStore
from tests.conftest import require_scene

REFS = ["templeSR0004.png", "templeSR0010.png"]


def temple_spec(root, store, **patchmatch) -> JobSpec:
    """Two reference views of the temple at 64 x 48 px, 2 sources, 2/1/1 iterations."""
    return spec_from_dict({
        "name": "steps",
        "scene": {"type": "colmap", "path": str(root)},
        "ref_views": REFS,
        "num_source_views": 2,
        "max_image_size_px": 64,
        "patchmatch": {"scales": [0.125, 0.25, 0.5], "iterations_per_scale": [2, 1, 1], "scorer": "ncc", "fused_kernel": "off",
                       **patchmatch},
        "output": {"store": str(store)},
        "compute": {"mode": "local", "num_cpus": 1},
    }, source="<test>")


def new_store(spec: JobSpec) -> JobStore:
    store = JobStore.create(spec.output.store, spec.model_dump_json())
    steps.import_step(spec, store)
    return store


def run_stages(spec: JobSpec, store: JobStore) -> dict[tuple[int, int], dict]:
    """Every stage task of the job in stage order, as the DAG would run them."""
    meta = store.read_scene()
    return {(k, v): steps.stage_step(spec, store, k, v, run_id="r1")
            for k, views in enumerate(job_plan(spec, meta).stage_views) for v in views}


@pytest.fixture(scope="module")
def temple(shared_data):
    return require_scene(shared_data, "middlebury_temple_sparse")


@pytest.fixture(scope="module")
def ncc_job(temple, tmp_path_factory):
    """The ncc job with every stage task run once: (spec, store, first results)."""
    spec = temple_spec(temple, tmp_path_factory.mktemp("ncc") / "job.zarr")
    store = new_store(spec)
    return spec, store, run_stages(spec, store)


def test_import_step_writes_cameras_and_images_then_keeps_them(ncc_job):
    spec, store, _ = ncc_job
    meta = store.read_scene()
    assert meta.num_views == 16 and [meta.names[v] for v in meta.ref_views] == REFS
    assert store.scene_done()
    for v in range(meta.num_views):
        assert store.image_done(v)
        assert store.read_image(v).shape == (48, 64, 3)
    before = store.marker("image", 0)["done_at"]
    again = steps.import_step(spec, store)
    assert again["num_views"] == 16 and again["ref_views"] == list(meta.ref_views)
    assert store.marker("image", 0)["done_at"] == before  # nothing rewritten


def test_stage_steps_write_maps_with_their_seed(ncc_job):
    spec, store, first = ncc_job
    meta = store.read_scene()
    need = job_plan(spec, meta).stage_views
    assert need[2] == sorted(meta.ref_views) and set(need[1]) > set(need[2])
    for (k, v), out in first.items():
        assert out["computed"] and not out["skipped"], (k, v)
        m = store.marker("maps", k, v)
        assert m["run_id"] == "r1"
        assert m["seed"] == stage_seed(spec.patchmatch.seed, k, v)
        assert tuple(store.read_maps(k, v).depth.shape) == scaled_size(48, 64, spec.patchmatch.scales[k])
    # one seed per (stage, view): never shared between two tasks of the job
    seeds = [store.marker("maps", k, v)["seed"] for (k, v) in first]
    assert len(set(seeds)) == len(seeds)


def test_stage_step_skips_when_done_and_recomputes_on_overwrite(ncc_job, tmp_path):
    """On a copy of the module's store: overwriting here must not change what the other tests
    of this module read (they pass alone, in any order and after this one)."""
    spec, shared, _ = ncc_job
    copy = tmp_path / "job.zarr"
    shutil.copytree(shared.path, copy)
    spec = spec.model_copy(update={"output": spec.output.model_copy(update={"store": str(copy)})})
    store = JobStore.open(copy)
    v = sorted(store.read_scene().ref_views)[0]
    before = store.marker("maps", 2, v)
    depth = store.read_maps(2, v).depth.numpy()
    out = steps.stage_step(spec, store, 2, v, run_id="r2")
    assert out["skipped"] and not out["computed"]
    assert store.marker("maps", 2, v) == before
    out = steps.stage_step(spec, store, 2, v, overwrite=True, run_id="r2")
    assert out["computed"]
    assert store.marker("maps", 2, v)["run_id"] == "r2"
    np.testing.assert_array_equal(store.read_maps(2, v).depth.numpy(), depth)  # same seed, same maps


def test_stage_step_without_its_previous_stage_fails_and_writes_nothing(temple, tmp_path):
    """A stage-1 task whose stage-0 maps are missing fails instead of inventing them."""
    spec = temple_spec(temple, tmp_path / "job.zarr")
    store = new_store(spec)
    v = sorted(store.read_scene().ref_views)[0]
    with pytest.raises(KeyError, match=f"stage 0 maps of view {v} are not written yet"):
        steps.stage_step(spec, store, 1, v)
    assert not store.maps_done(1, v)


def test_service_maps_equal_library_maps(ncc_job):
    """Same options, same store inputs: the service's stage tasks and the library's
    `reconstruct_views` / `run_stage` give bit-identical maps (one seed derivation)."""
    spec, store, _ = ncc_job
    meta = store.read_scene()
    images = [store.read_image(v) for v in range(meta.num_views)]
    opts = spec.patchmatch
    need = job_plan(spec, meta).stage_views
    lib = reconstruct_views(opts, meta, images, views=need[0])
    for v in need[2]:
        got = store.read_maps(2, v)
        for name in ("depth", "normal", "visibility", "score"):
            np.testing.assert_array_equal(getattr(got, name).numpy(), getattr(lib[v], name).numpy(),
                                          err_msg=f"view {v} {name}")
    # one stage-0 problem through run_stage with its default generator
    v = need[0][0]
    vt = {j: make_view_tensors(images[j], meta.K[j], meta.cam_T_world[j], opts.scales[0])
          for j in [v, *meta.sources(v)]}
    problem = StageProblem(stage=0, ref=vt[v], sources=[vt[j] for j in meta.sources(v)],
                           depth_range=tuple(float(x) for x in meta.depth_ranges[v]), extra={"view": v})
    maps = run_stage(opts, problem)
    np.testing.assert_array_equal(store.read_maps(0, v).depth.numpy(), maps.depth.numpy())
    # a different seed changes the maps (the comparison above could fail)
    other = run_stage(opts.model_copy(update={"seed": opts.seed + 1}), problem)
    assert not torch.equal(other.depth, maps.depth)


def test_stage_seeds_are_per_stage_and_view():
    seeds = {stage_seed(0, k, v) for k in range(3) for v in range(500)}
    assert len(seeds) == 1500
    assert stage_seed(0, 1, 2) == stage_seed(0, 1, 2) != stage_seed(1, 1, 2)
    assert steps.stage_seed is stage_seed  # the service uses the library's derivation


def test_features_step_writes_every_scale_with_done_markers(temple, tmp_path):
    spec = temple_spec(temple, tmp_path / "job.zarr", scorer="learned")
    store = new_store(spec)
    view = 3
    assert not store.features_done(view)
    out = steps.features_step(spec, store, view, run_id="f1")
    assert out["computed"] and not out["skipped"]
    assert store.features_done(view)
    assert not store.features_done(view + 1)  # only the asked view
    for s, scale in enumerate(NETWORK_SCALES):
        f, c = store.read_features(s, view), store.read_coplanarity(s, view)
        assert tuple(f.shape[1:]) == tuple(c.shape[1:]) == scaled_size(48, 64, scale)
        assert c.shape[0] == 9 and float(c.min()) >= 0 and float(c.max()) <= 1
        assert store.marker("features", s, view)["run_id"] == "f1"
        assert store.marker("coplanarity", s, view)["run_id"] == "f1"
    again = steps.features_step(spec, store, view, run_id="f2")
    assert again["skipped"] and store.marker("features", 0, view)["run_id"] == "f1"
    # the ncc scorer needs no features: a no-op that writes nothing
    ncc = temple_spec(temple, tmp_path / "ncc.zarr")
    ncc_store = new_store(ncc)
    assert steps.features_step(ncc, ncc_store, view)["skipped"]
    assert not ncc_store.features_done(view)
