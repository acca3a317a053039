"""The learned scorer through the service, end to end: local mode (embedded Ray, real Zarr
store) with the shipped weights on a tiny synthetic scene, checked against its ground truth.

Also the contrast that makes the depth bound meaningful: the same steps with a randomly
initialised model (in-process, no Ray) miss it by a wide margin.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from patchflow.pipeline.camera import nearest_network_scale, scaled_size
from patchflow.pipeline.networks import NETWORK_SCALES, PatchflowModel, load_pretrained
from patchflow.pipeline.synthetic import make_scene
from patchflow.service.job import steps
from patchflow.service.job.runner import open_or_create_store, run_job
from patchflow.service.job.spec import apply_preset, spec_from_dict
from patchflow.storage.store import JobStore
from tests.test_dag_local import tiny_spec, write_tiny_scene

H, W, N = 48, 64, 4
MEDIAN_REL_BOUND = 0.12
"""Median relative depth error of the finest stage allowed for the shipped weights. Measured
on this scene with 2/1/1 iterations: shipped 0.059, ncc 0.060, random init 0.22."""


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return write_tiny_scene(tmp_path_factory.mktemp("learnedscene"), num_views=N, height=H,
                            width=W)


@pytest.fixture(scope="module")
def shared_ray():
    """One embedded Ray for this module's jobs (run_job reuses a connection it finds)."""
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def gt_depth() -> np.ndarray:
    """(N, H, W) ground-truth depth of the scene `write_tiny_scene` renders (same call)."""
    return make_scene("demo", num_views=N, height=H, width=W, seed=0).depth


def median_rel_error(store: JobStore, stage: int, gt: np.ndarray) -> float:
    """Median |d - d*| / d* over views and valid pixels, ground truth reduced by block median
    to the stage's size (stage sizes divide the working size here)."""
    errs = []
    for v in range(gt.shape[0]):
        d = store.read_maps(stage, v).depth.numpy()
        h, w = d.shape
        f = gt.shape[1] // h
        assert gt.shape[1] == h * f and gt.shape[2] == w * f
        blocks = gt[v].reshape(h, f, w, f).transpose(0, 2, 1, 3).reshape(h, w, f * f)
        g = np.median(blocks, axis=-1)
        ok = g > 0
        errs.append(np.abs(d[ok] - g[ok]) / g[ok])
    return float(np.median(np.concatenate(errs)))


def test_learned_local_run_end_to_end(scene_dir, gt_depth, tmp_path, shared_ray):
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr", patchmatch={"scorer": "learned"})
    first = run_job(spec, progress=False)
    assert first.state == "done"
    assert first.computed == {"features": N, "stage0": N, "stage1": N, "stage2": N,
                                 "fusion": 2}
    store = JobStore.open(spec.output.store)
    meta = store.read_scene()
    assert [tuple(s) for s in meta.sizes] == [(H, W)] * N

    model = load_pretrained()
    channels = [model.extract(torch.zeros(1, 3, H, W))[0][s].shape[1]
                for s in range(len(NETWORK_SCALES))]
    # features + coplanarity complete, per network scale, stored float16
    feat_markers = {}
    for v in range(N):
        assert store.features_done(v)
        for s, scale in enumerate(NETWORK_SCALES):
            hw = scaled_size(H, W, scale)
            f, c = store.read_features(s, v), store.read_coplanarity(s, v)
            assert tuple(f.shape) == (channels[s], *hw) and f.dtype == torch.float32
            assert tuple(c.shape) == (9, *hw)
            assert torch.isfinite(f).all() and (c >= 0).all() and (c <= 1).all()
            assert f.abs().amax() > 0
            for kind in ("features", "coplanarity"):
                raw = zarr.open_array(str(Path(store.path) / kind / f"s{s}" / f"v{v:05d}"), mode="r")
                assert raw.dtype == np.float16
            for kind in ("features", "coplanarity"):
                m = store.marker(kind, s, v)
                assert m is not None and m["run_id"] == first.run_id
                assert m["model_loads"] == 1
                feat_markers[(kind, s, v)] = (m["pid"], m["time"], m["done_at"])
        # one features task per image: every array of the view has the same task record
        assert len({feat_markers[(k, s, v)][:2] for k in ("features", "coplanarity")
                    for s in range(3)}) == 1

    for k, scale in enumerate(spec.patchmatch.scales):
        for v in range(N):
            m = store.marker("maps", k, v)
            assert m is not None and m["run_id"] == first.run_id, (k, v)
            assert m["device"] == "cpu" and m["model_loads"] == 1 and m["kernel"] == "plain"
            maps = store.read_maps(k, v)
            assert tuple(maps.depth.shape) == scaled_size(H, W, scale)
            lo, hi = meta.depth_ranges[v]
            d = maps.depth.numpy()
            assert np.isfinite(d).all() and (d >= lo * 0.999).all() and (d <= hi * 1.001).all()
    err = median_rel_error(store, 2, gt_depth)
    assert err < MEDIAN_REL_BOUND, f"learned median relative depth error {err:.3f}"

    ply = Path(first.ply)
    assert ply.is_file() and store.fused_count() > 50
    assert f"element vertex {store.fused_count()}" in ply.read_bytes()[:400].decode("latin-1")

    # a rerun computes nothing: features were made once per image
    second = run_job(spec, progress=False)
    assert second.computed == {}
    assert second.skipped["features"] == N
    for (kind, s, v), rec in feat_markers.items():
        m = store.marker(kind, s, v)
        assert (m["pid"], m["time"], m["done_at"]) == rec


def test_random_init_model_misses_the_bound(scene_dir, gt_depth, tmp_path, monkeypatch):
    """Same steps in-process with an untrained model: the depth bound above is not trivial."""
    spec = tiny_spec(scene_dir, tmp_path / "init.zarr", patchmatch={"scorer": "learned"})
    torch.manual_seed(0)
    untrained = PatchflowModel(**load_pretrained().config).eval()
    monkeypatch.setitem(steps._MODELS, "cpu", untrained)
    store = open_or_create_store(spec)
    steps.import_step(spec, store)
    for v in range(N):
        assert steps.features_step(spec, store, v)["computed"]
    for k in range(len(spec.patchmatch.scales)):
        for v in range(N):
            assert steps.stage_step(spec, store, k, v)["computed"]
    err = median_rel_error(store, 2, gt_depth)
    assert err > 1.5 * MEDIAN_REL_BOUND, f"untrained model scored {err:.3f}"


def test_paper_preset_runs_on_a_reduced_copy(scene_dir, tmp_path, shared_ray):
    """The `paper` preset (learned scorer) with fewer iterations and no fused-kernel build."""
    # fields a spec sets win over the preset: set only the reductions, not the scorer
    base = spec_from_dict({
        "name": "tiny-paper",
        "scene": {"type": "colmap", "path": str(scene_dir)},
        "num_source_views": 2,
        "max_image_size_px": 64,
        "patchmatch": {"scales": [0.125, 0.25, 0.5], "iterations_per_scale": [2, 1, 1], "fused_kernel": "off"},
        "fusion": {"min_consistent_views": 1},
        "output": {"store": str(tmp_path / "paper.zarr")},
        "compute": {"mode": "local", "num_cpus": 2},
    }, source="<test>")
    spec = apply_preset(base, "paper")
    assert spec.patchmatch.scorer == "learned"
    assert spec.patchmatch.iterations_per_scale == (2, 1, 1)
    assert spec.patchmatch.fused_kernel == "off"
    summary = run_job(spec, progress=False)
    assert summary.state == "done"
    assert summary.computed["features"] == N and summary.computed["stage2"] == N
    store = JobStore.open(spec.output.store)
    assert all(store.maps_done(2, v) for v in range(N))
    assert Path(summary.ply).is_file()


def test_learned_scorer_runs_the_default_four_stage_engine(scene_dir, tmp_path, shared_ray):
    """`scorer: learned` alone gets the default engine (a last stage at the working size, whose
    features come from the network's finest 1/2 scale, checkerboard propagation, local last stage):
    the job finishes every stage and fuses at the working size."""
    spec = spec_from_dict({
        "name": "tiny-learned-default",
        "scene": {"type": "colmap", "path": str(scene_dir)},
        "num_source_views": 2,
        "max_image_size_px": 64,
        "patchmatch": {"scorer": "learned", "iterations_per_scale": [1, 1, 1, 1], "fused_kernel": "off"},
        "fusion": {"min_consistent_views": 1},
        "output": {"store": str(tmp_path / "learned4.zarr")},
        "compute": {"mode": "local", "num_cpus": 2},
    }, source="<test>")
    assert spec.patchmatch.scales[-1] == 1.0 and spec.patchmatch.last_stage_search == "local"
    summary = run_job(spec, progress=False)
    assert summary.state == "done" and summary.computed["stage3"] == N
    store = JobStore.open(spec.output.store)
    maps = store.read_maps(3, 0)
    assert tuple(maps.depth.shape) == tuple(int(x) for x in store.read_scene(with_points=False).sizes[0])
    assert bool((maps.depth > 0).all())
    assert Path(summary.ply).is_file()


def test_select_device_follows_spec_and_cuda(scene_dir, tmp_path, monkeypatch):
    local = tiny_spec(scene_dir, tmp_path / "a.zarr")
    cpu_cluster = tiny_spec(scene_dir, tmp_path / "b.zarr",
                            compute={"mode": "ray", "address": "auto", "num_gpus_per_task": 0})
    gpu_cluster = tiny_spec(scene_dir, tmp_path / "c.zarr",
                            compute={"mode": "ray", "address": "auto", "num_gpus_per_task": 1})
    assert steps.spec_wants_gpu(local) and steps.spec_wants_gpu(gpu_cluster)
    assert not steps.spec_wants_gpu(cpu_cluster)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert {steps.select_device(s) for s in (local, cpu_cluster, gpu_cluster)} == {"cpu"}
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert steps.select_device(gpu_cluster) == "cuda"
    assert steps.select_device(cpu_cluster) == "cpu"


def test_stage_scales_off_the_network_scales_are_resampled(scene_dir, tmp_path):
    """Stages at 3/16 and 3/8 read the nearest network scale (1/4, 1/2) resampled to
    scaled_size(H, W, scale); in-process steps, no Ray."""
    spec = tiny_spec(scene_dir, tmp_path / "odd.zarr",
                     patchmatch={"scorer": "learned", "scales": [0.1875, 0.375],
                                 "iterations_per_scale": [1, 1]})
    store = open_or_create_store(spec)
    steps.import_step(spec, store)
    for v in range(N):
        steps.features_step(spec, store, v)
    assert [nearest_network_scale(s) for s in spec.patchmatch.scales] == [1, 2]
    for k, scale in enumerate(spec.patchmatch.scales):
        for v in range(N):
            steps.stage_step(spec, store, k, v)
            d = store.read_maps(k, v).depth.numpy()
            assert d.shape == scaled_size(H, W, scale) != scaled_size(H, W, NETWORK_SCALES[k + 1])
            lo, hi = store.read_scene().depth_ranges[v]
            assert np.isfinite(d).all() and (d >= lo * 0.999).all() and (d <= hi * 1.001).all()
