"""JobStore on a real Zarr v3 LocalStore in tmp_path: round trips, done-markers, resume
semantics, job mismatch, pickling into a subprocess and a Ray task, concurrent writers,
bounded chunks, the inspect report."""
from __future__ import annotations

import argparse
import json
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import zarr
from zarr.storage import LocalStore

from patchflow.pipeline.types import SceneMeta, StageMaps
from patchflow.storage.store import (
    JobStore,
    StoreError,
    StoreMismatchError,
    _chunk_len,
    inspect_store,
)

JOB = json.dumps({"name": "unit", "scene": {"type": "colmap", "path": "/x"}})


def make_meta(n: int = 4, h: int = 24, w: int = 32, points: bool = True) -> SceneMeta:
    rng = np.random.default_rng(0)
    K = np.tile(np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]), (n, 1, 1))
    cam_T_world = np.tile(np.eye(4), (n, 1, 1))
    cam_T_world[:, 0, 3] = np.arange(n) * 0.1
    pairs = np.full((n, 3), -1, dtype=np.int64)
    scores = np.zeros((n, 3))
    for i in range(n):
        src = [j for j in range(n) if j != i][:3]
        pairs[i, : len(src)] = src
        scores[i, : len(src)] = rng.uniform(0.1, 1.0, len(src))
    return SceneMeta(
        names=[f"sub/img_{i:03d}.png" for i in range(n)],
        K=K,
        cam_T_world=cam_T_world,
        sizes=np.tile([h, w], (n, 1)).astype(np.int64),
        original_sizes=np.tile([2 * h, 2 * w], (n, 1)).astype(np.int64),
        depth_ranges=np.tile([0.5, 4.25], (n, 1)),
        pairs=pairs,
        pair_scores=scores,
        ref_views=list(range(0, n, 2)),
        points3d=rng.normal(size=(17, 3)) if points else None,
    )


def make_maps(h: int, w: int, s: int, seed: int = 0, torch_in: bool = True) -> StageMaps:
    g = np.random.default_rng(seed)
    arrs = dict(
        depth=g.uniform(1, 3, (h, w)).astype(np.float32),
        normal=g.normal(size=(3, h, w)).astype(np.float32),
        visibility=g.uniform(0, 1, (s, h, w)).astype(np.float32),
        score=g.uniform(0, 4, (h, w)).astype(np.float32),
    )
    if torch_in:
        arrs = {k: torch.from_numpy(v) for k, v in arrs.items()}
    return StageMaps(**arrs)


@pytest.fixture
def store(tmp_path) -> JobStore:
    s = JobStore.create(tmp_path / "job.zarr", JOB, spec_hash="h1")
    s.write_scene(make_meta())
    return s


def assert_meta_equal(a: SceneMeta, b: SceneMeta) -> None:
    assert a.names == b.names and a.ref_views == b.ref_views
    for f in ("K", "cam_T_world", "sizes", "original_sizes", "depth_ranges", "pairs", "pair_scores"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.shape == y.shape, f
        np.testing.assert_array_equal(x, y, err_msg=f)
    if a.points3d is None:
        assert b.points3d is None
    else:
        np.testing.assert_array_equal(a.points3d, b.points3d)


@pytest.mark.parametrize("points", [True, False])
def test_scene_round_trip(tmp_path, points):
    meta = make_meta(points=points)
    s = JobStore.create(tmp_path / "j.zarr", JOB)
    assert not s.scene_done()
    with pytest.raises(KeyError):
        s.read_scene()
    assert s.write_scene(meta) is True
    assert s.scene_done()
    got = JobStore.open(tmp_path / "j.zarr").read_scene()
    assert_meta_equal(meta, got)
    assert got.sources(0) == meta.sources(0)
    assert got.K.dtype == np.float64 and got.pairs.dtype == np.int64
    assert s.read_scene(with_points=False).points3d is None
    # complete scene is kept unless overwrite
    assert s.write_scene(make_meta(n=2)) is False
    assert JobStore.open(tmp_path / "j.zarr").read_scene().num_views == 4


def test_image_features_maps_fused_round_trip(store):
    rgb = np.random.default_rng(1).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    assert store.write_image(2, rgb)
    assert store.image_done(2) and not store.image_done(1)
    got = store.read_image(2)
    assert got.dtype == np.uint8 and np.array_equal(got, rgb)

    f = torch.randn(16, 12, 16)
    c = torch.rand(9, 12, 16)
    for s in range(3):
        store.write_features(s, 1, f)
        assert not store.features_done(1)  # coplanarity still missing
        store.write_coplanarity(s, 1, c.numpy())
    assert store.features_done(1) and not store.features_done(0)
    assert store.features_done(1, num_scales=3)
    rf = store.read_features(2, 1)
    assert rf.dtype == torch.float32 and rf.shape == (16, 12, 16)
    torch.testing.assert_close(rf, f.half().float())
    torch.testing.assert_close(store.read_coplanarity(0, 1), c.half().float())

    maps = make_maps(12, 16, 3)
    assert store.write_maps(1, 0, maps)
    back = store.read_maps(1, 0)
    for name in ("depth", "normal", "visibility", "score"):
        t = getattr(back, name)
        assert isinstance(t, torch.Tensor) and t.dtype == torch.float32
        assert torch.equal(t, getattr(maps, name))
    arr = store.map_array(1, 0, "depth")
    assert isinstance(arr, zarr.Array)
    np.testing.assert_array_equal(arr[3:5, 2:9], maps.depth.numpy()[3:5, 2:9])
    assert set(store.map_arrays(1, 0)) == {"depth", "normal", "visibility", "score"}
    with pytest.raises(KeyError):
        store.read_maps(0, 0)

    g = np.random.default_rng(2)
    parts = {}
    for p in (1, 0):
        m = 10 + p
        parts[p] = (
            g.normal(size=(m, 3)).astype(np.float32),
            g.normal(size=(m, 3)).astype(np.float32),
            g.integers(0, 256, (m, 3), dtype=np.uint8),
        )
        store.write_fused_part(p, *parts[p])
    store.write_fused_part(2, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    assert store.fused_parts() == [0, 1, 2]
    got = list(store.iter_fused())
    assert len(got) == 3 and len(got[2][0]) == 0
    for p in (0, 1):
        for a, b in zip(got[p], parts[p]):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(a, b)

    summary = store.completed()
    assert summary["scene"] and summary["num_views"] == 4 and summary["num_ref_views"] == 2
    assert summary["images"] == [2]
    assert summary["features"] == {0: [1], 1: [1], 2: [1]}
    assert summary["stages"] == {1: [0]}
    assert summary["fused_parts"] == [0, 1, 2] and summary["fused_points"] == 21


def test_markers_attrs_and_resume_semantics(store):
    a = make_maps(6, 8, 2, seed=1)
    b = make_maps(6, 8, 2, seed=2)
    assert store.marker("maps", 0, 0) is None
    assert store.write_maps(0, 0, a, attrs={"run": "r1"}) is True
    m1 = store.marker("maps", 0, 0)
    assert m1["run"] == "r1" and isinstance(m1["done_at"], float)
    # complete + overwrite=False: no-op returning False, data and marker unchanged
    assert store.write_maps(0, 0, b, attrs={"run": "r2"}) is False
    assert store.marker("maps", 0, 0) == m1
    assert torch.equal(store.read_maps(0, 0).depth, a.depth)
    # overwrite=True rewrites data and marker
    assert store.write_maps(0, 0, b, attrs={"run": "r2"}, overwrite=True) is True
    assert store.marker("maps", 0, 0)["run"] == "r2"
    assert torch.equal(store.read_maps(0, 0).depth, b.depth)

    assert store.write_image(1, np.zeros((24, 32, 3), np.uint8), attrs={"run": "x"})
    assert store.marker("image", 1)["run"] == "x"
    assert store.marker("image", 0) is None
    assert store.marker("scene") == {"done_at": store.marker("scene")["done_at"]}
    store.write_features(2, 3, np.ones((4, 3, 4)), attrs={"k": [1, 2]})
    assert store.marker("features", 2, 3)["k"] == [1, 2]
    assert store.marker("coplanarity", 2, 3) is None
    store.write_fused_part(0, np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3), np.uint8), attrs={"r": 1})
    assert store.marker("fused", 0)["r"] == 1
    with pytest.raises(ValueError):
        store.marker("nope", 0)
    with pytest.raises(TypeError):
        store.marker("maps", 0)


def test_incomplete_array_is_rewritten(store, tmp_path):
    # a crashed writer left data without a done-marker (garbage, wrong shape)
    zs = LocalStore(str(store.path))
    junk = zarr.create_array(zs, name="scene/images/v00003", shape=(5, 5, 3), dtype="uint8")
    junk[...] = 7
    zarr.create_array(zs, name="stage0/v00001/depth", shape=(2, 2), dtype="float32")
    assert not store.image_done(3) and not store.maps_done(0, 1)
    assert store.completed()["images"] == [] and store.completed()["stages"] == {0: []}
    rgb = np.full((24, 32, 3), 3, np.uint8)
    assert store.write_image(3, rgb, overwrite=False) is True
    assert np.array_equal(store.read_image(3), rgb)
    maps = make_maps(6, 8, 3)
    assert store.write_maps(0, 1, maps) is True
    assert torch.equal(store.read_maps(0, 1).score, maps.score)
    assert store.completed()["stages"] == {0: [1]}


def test_bad_input_never_corrupts(store):
    rgb = np.full((24, 32, 3), 9, np.uint8)
    store.write_image(0, rgb, attrs={"run": "good"})
    before = store.marker("image", 0)
    bad_calls = [
        lambda: store.write_image(0, np.zeros((23, 32, 3), np.uint8), overwrite=True),  # wrong size
        lambda: store.write_image(0, np.zeros((24, 32, 3), np.float32), overwrite=True),
        lambda: store.write_image(0, rgb, attrs={"x": object()}, overwrite=True),
        lambda: store.write_image(0, rgb, attrs={"done_at": 1}, overwrite=True),
        lambda: store.write_image(9, rgb),  # view out of range
    ]
    for call in bad_calls:
        with pytest.raises(ValueError):
            call()
    assert store.marker("image", 0) == before
    assert np.array_equal(store.read_image(0), rgb)

    good = make_maps(6, 8, 2)
    store.write_maps(0, 2, good)
    bad = make_maps(6, 8, 2)
    bad.normal = bad.normal[:2]
    with pytest.raises(ValueError, match="normal"):
        store.write_maps(0, 2, bad, overwrite=True)
    bad = make_maps(6, 8, 2)
    bad.visibility = bad.visibility[:, :5]
    with pytest.raises(ValueError, match="visibility"):
        store.write_maps(0, 2, bad, overwrite=True)
    assert torch.equal(store.read_maps(0, 2).depth, good.depth)

    store.write_coplanarity(0, 0, np.ones((9, 3, 4)))
    with pytest.raises(ValueError):
        store.write_coplanarity(0, 0, np.ones((8, 3, 4)), overwrite=True)
    with pytest.raises(ValueError, match="non-finite"):
        store.write_features(0, 0, np.full((2, 3, 4), 1e6), overwrite=True)  # float16 overflow
    with pytest.raises(ValueError):
        store.write_fused_part(0, np.zeros((3, 3)), np.zeros((2, 3)), np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError):
        store.write_fused_part(0, np.zeros((3, 3)), np.zeros((3, 3)), np.full((3, 3), 300))
    bad_meta = make_meta()
    bad_meta.pairs = bad_meta.pairs[:, :2]
    with pytest.raises(ValueError, match="pair"):
        store.write_scene(bad_meta, overwrite=True)
    assert store.read_scene().pairs.shape == (4, 3)
    assert store.fused_parts() == []


def test_create_open_mismatch_and_state(tmp_path):
    p = tmp_path / "j.zarr"
    s = JobStore.create(p, JOB, spec_hash="abc")
    assert s.get_state() == "created" and s.job_json == JOB and s.spec_hash == "abc"
    s.set_state("running")
    assert JobStore.open(p).get_state() == "running"
    # same job reopens and keeps data/state
    s.write_scene(make_meta())
    s2 = JobStore.create(p, JOB, spec_hash="abc")
    assert s2.scene_done() and s2.get_state() == "running"
    # same hash, different (non-result) JSON: accepted, job_json updated
    other = json.dumps({"name": "unit", "compute": {"mode": "ray"}})
    assert JobStore.create(p, other, spec_hash="abc").job_json == other
    with pytest.raises(StoreMismatchError, match="spec hash"):
        JobStore.create(p, JOB, spec_hash="zzz")
    # without hashes, JSON documents are compared and the message names the differing keys
    q = tmp_path / "k.zarr"
    JobStore.create(q, json.dumps({"name": "a", "fusion": {"x": 1}}))
    JobStore.create(q, json.dumps({"fusion": {"x": 1}, "name": "a"}))  # key order irrelevant
    with pytest.raises(StoreMismatchError, match="fusion"):
        JobStore.create(q, json.dumps({"name": "a", "fusion": {"x": 2}}))
    assert issubclass(StoreMismatchError, StoreError)

    with pytest.raises(StoreError, match="no such store"):
        JobStore.open(tmp_path / "missing")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("keep me")
    with pytest.raises(StoreError, match="not a patchflow"):
        JobStore.create(junk, JOB)
    assert (junk / "notes.txt").read_text() == "keep me"
    plain = tmp_path / "plain.zarr"
    zarr.open_group(LocalStore(str(plain)), mode="w")
    with pytest.raises(StoreError, match="not a patchflow"):
        JobStore.open(plain)
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(StoreError):
        JobStore.create(f, JOB)
    with pytest.raises(ValueError):
        JobStore.create(tmp_path / "bad.zarr", "{not json")
    ro = JobStore.open(p, read_only=True)
    with pytest.raises(StoreError, match="read-only"):
        ro.set_state("x")


def test_chunking_stays_bounded(tmp_path):
    assert _chunk_len(1920, 256) == 240 and _chunk_len(100, 256) == 100
    assert _chunk_len(257, 256) == 129 and _chunk_len(0, 256) == 1
    h, w = 700, 1030
    meta = make_meta(n=2, h=h, w=w)
    s = JobStore.create(tmp_path / "j.zarr", JOB)
    s.write_scene(meta)
    s.write_image(0, np.zeros((h, w, 3), np.uint8))
    img = zarr.open_array(LocalStore(str(s.path)), path="scene/images/v00000", mode="r")
    assert img.chunks[2] == 3 and max(img.chunks[:2]) <= 512
    s.write_maps(0, 0, make_maps(h, w, 5, torch_in=False))
    for name, lead in (("depth", ()), ("normal", (3,)), ("visibility", (5,)), ("score", ())):
        arr = s.map_array(0, 0, name)
        assert arr.chunks[: len(lead)] == lead
        ch, cw = arr.chunks[-2:]
        assert ch <= 256 and cw <= 256
        # split evenly: the last chunk row/column is not a sliver
        assert -(-h // ch) * ch - h < -(-h // ch) and -(-w // cw) * cw - w < -(-w // cw)
        assert arr.compressors[0].to_dict()["configuration"]["cname"] == "zstd"
    s.write_features(0, 0, np.zeros((32, 300, 520), np.float16))
    feat = zarr.open_array(LocalStore(str(s.path)), path="features/s0/v00000", mode="r")
    assert feat.chunks[0] == 32 and max(feat.chunks[1:]) <= 256


WRITER = textwrap.dedent(
    """
    import pickle, sys, numpy as np, torch
    from patchflow.pipeline.types import StageMaps
    store = pickle.loads(bytes.fromhex(sys.argv[1]))
    for v in [int(x) for x in sys.argv[2].split(",")]:
        val = float(v + 1)
        store.write_maps(0, v, StageMaps(torch.full((40, 50), val), torch.zeros(3, 40, 50),
                         torch.zeros(2, 40, 50), torch.zeros(40, 50)), attrs={"pid": sys.argv[3]})
        store.write_features(0, v, np.full((4, 40, 50), val))
    print("ok")
    """
)


def test_pickled_store_in_two_concurrent_processes(tmp_path):
    n = 16
    s = JobStore.create(tmp_path / "j.zarr", JOB)
    s.write_scene(make_meta(n=n, h=80, w=100))
    s.set_state("running")
    blob = pickle.dumps(s).hex()
    assert len(blob) < 2000  # pickles as its path, not its data
    views = {"a": list(range(0, n, 2)), "b": list(range(1, n, 2))}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", WRITER, blob, ",".join(map(str, vs)), tag],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for tag, vs in views.items()
    ]
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        assert out.strip() == "ok"
    done = s.completed()
    assert done["stages"] == {0: list(range(n))}
    assert done["features"] == {0: list(range(n))}
    for tag, vs in views.items():
        for v in vs:
            assert s.marker("maps", 0, v)["pid"] == tag
            assert float(s.read_maps(0, v).depth[0, 0]) == v + 1
            assert float(s.read_features(0, v)[0, 0, 0]) == v + 1
    # the driver's root attributes survived the parallel writers
    assert s.get_state() == "running" and s.job_json == JOB and s.scene_done()


@pytest.mark.cluster
def test_store_in_ray_task(tmp_path):
    ray = pytest.importorskip("ray")
    s = JobStore.create(tmp_path / "j.zarr", JOB)
    s.write_scene(make_meta())

    def write(store: JobStore, view: int) -> dict:
        import numpy as np

        store.write_image(view, np.full((24, 32, 3), view, np.uint8), attrs={"task": view})
        return store.marker("image", view)

    ray.init(address="local", num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(write)
        markers = ray.get([task.remote(s, v) for v in (0, 3)])
    finally:
        ray.shutdown()
    assert [m["task"] for m in markers] == [0, 3]
    assert s.completed()["images"] == [0, 3]
    assert int(s.read_image(3)[0, 0, 0]) == 3


def test_inspect_report_and_command(store, capsys):
    store.write_image(0, np.zeros((24, 32, 3), np.uint8))
    store.write_maps(0, 0, make_maps(3, 4, 3))
    store.write_maps(0, 2, make_maps(3, 4, 3))
    text = inspect_store(store.path)
    assert "job       unit" in text
    assert "4 views, 2 reference views" in text
    assert "stage0    2/2 reference views  [0,2]" in text
    assert "images    1/4 complete" in text
    assert "sub/img_001.png" in text and "0.5..4.25" in text
    assert "... 2 more views" in inspect_store(store.path, max_views=2)

    from patchflow.service.commands import inspect as cmd

    parser = argparse.ArgumentParser()
    cmd.configure(parser)
    assert cmd.main(parser.parse_args([str(store.path)])) == 0
    assert "reference views" in capsys.readouterr().out
    assert cmd.main(parser.parse_args([str(store.path), "--json"])) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["stages"] == {"0": [0, 2]}
    with pytest.raises(StoreError):
        cmd.main(parser.parse_args([str(store.path.parent / "nothing")]))


def test_confidence_roundtrip_marker_and_bad_input(store):
    """confidence/v<i>: four (H, W) arrays, done-marker with attrs written last; a bad write
    (missing array, wrong shape, NaN) raises before anything on disk changes."""
    store.write_scene(make_meta())
    rng = np.random.default_rng(0)
    arrays = {"confidence": rng.random((24, 32)).astype(np.float32),
              "cost_confidence": rng.random((24, 32)).astype(np.float32),
              "consistent_views": rng.integers(0, 5, (24, 32)).astype(np.uint8),
              "keep": rng.random((24, 32)) > 0.5}
    assert not store.confidence_done(1)
    with pytest.raises(KeyError, match="confidence of view 1"):
        store.read_confidence(1)
    assert store.write_confidence(1, arrays, attrs={"sources": [0, 2]})
    assert store.confidence_done(1) and store.marker("confidence", 1)["sources"] == [0, 2]
    back = store.read_confidence(1)
    np.testing.assert_array_equal(back["confidence"], arrays["confidence"])
    assert back["keep"].dtype == np.uint8 and np.array_equal(back["keep"].astype(bool), arrays["keep"])
    assert back["consistent_views"].dtype == np.uint8
    assert store.write_confidence(1, arrays) is False  # complete: kept
    for bad, match in (({k: v for k, v in arrays.items() if k != "keep"}, "missing"),
                       ({**arrays, "confidence": np.zeros((3, 24, 32), np.float32)}, "expected"),
                       ({**arrays, "confidence": np.zeros((24, 31), np.float32)}, "differ in shape"),
                       ({**arrays, "confidence": np.full((24, 32), np.nan, np.float32)}, r"\[0, 1\]")):
        with pytest.raises(ValueError, match=match):
            store.write_confidence(1, bad, overwrite=True)
    np.testing.assert_array_equal(store.read_confidence(1)["confidence"], arrays["confidence"])
    assert store.completed()["confidence"] == [1]
