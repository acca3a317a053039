"""Tests of storage/export.py formats (PLY, PFM, COLMAP .bin, previews), the fusion step on a
real Zarr job store, and `patchflow export` end to end (files read back by Open3D / readers)."""
from __future__ import annotations

import numpy as np
import pytest

from patchflow.storage.export import (
    PlyWriter,
    depth_preview,
    depth_preview_png,
    normal_preview,
    ply_vertex_count,
    read_colmap_bin,
    read_pfm,
    read_ply,
    resize_nearest,
    write_colmap_bin,
    write_pfm,
    write_ply,
    write_png,
)


def test_colmap_bin_layout_and_roundtrip(tmp_path):
    # (H=2, W=3, C=2): COLMAP stores plane by plane, each plane row-major
    a = np.arange(12, dtype=np.float32).reshape(2, 3, 2)
    p = write_colmap_bin(tmp_path / "n.bin", a)
    raw = p.read_bytes()
    assert raw.startswith(b"3&2&2&")
    body = np.frombuffer(raw[len(b"3&2&2&"):], dtype="<f4")
    np.testing.assert_array_equal(body, np.concatenate([a[:, :, 0].ravel(), a[:, :, 1].ravel()]))
    np.testing.assert_array_equal(read_colmap_bin(p), a)
    # a depth map round-trips bit-exactly (including odd float values)
    rng = np.random.default_rng(0)
    d = (rng.random((7, 5)) * 10).astype(np.float32)
    d[0, 0] = 0.0
    d[1, 1] = np.float32(1e-38)
    back = read_colmap_bin(write_colmap_bin(tmp_path / "d.bin", d))
    assert back.shape == (7, 5) and back.dtype == np.float32
    assert back.tobytes() == d.tobytes()
    with pytest.raises(ValueError):
        (tmp_path / "junk.bin").write_bytes(b"hello")
        read_colmap_bin(tmp_path / "junk.bin")


def test_pfm_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    d = rng.random((5, 7)).astype(np.float32)
    n = rng.standard_normal((5, 7, 3)).astype(np.float32)
    assert read_pfm(write_pfm(tmp_path / "d.pfm", d)).tobytes() == d.tobytes()
    assert read_pfm(write_pfm(tmp_path / "n.pfm", n)).tobytes() == n.tobytes()
    raw = (tmp_path / "d.pfm").read_bytes()
    assert raw.startswith(b"Pf\n7 5\n-1.0\n")
    # bottom row first, as the format says
    first = np.frombuffer(raw[len(b"Pf\n7 5\n-1.0\n"):][:28], dtype="<f4")
    np.testing.assert_array_equal(first, d[-1])
    # a big-endian file (scale > 0) reads the same
    (tmp_path / "be.pfm").write_bytes(b"Pf\n7 5\n1.0\n" + d[::-1].astype(">f4").tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "be.pfm"), d)


def test_ply_roundtrip_and_open3d(tmp_path):
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(2)
    pts = rng.standard_normal((1000, 3)).astype(np.float32)
    nrm = rng.standard_normal((1000, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    col = rng.integers(0, 256, (1000, 3)).astype(np.uint8)
    # streamed without a known count (body behind the header on close)
    with PlyWriter(tmp_path / "a.ply") as w:
        for s in range(0, 1000, 300):
            w.write(pts[s:s + 300], nrm[s:s + 300], col[s:s + 300])
    write_ply(tmp_path / "b.ply", pts, nrm, col)
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    assert not list(tmp_path.glob("*.part")) and not list(tmp_path.glob("*.body"))
    assert ply_vertex_count(tmp_path / "a.ply") == 1000
    back = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(back["points"], pts)
    np.testing.assert_array_equal(back["normals"], nrm)
    np.testing.assert_array_equal(back["colors"], col)
    pc = o3d.io.read_point_cloud(str(tmp_path / "a.ply"))
    assert len(pc.points) == 1000 and pc.has_normals() and pc.has_colors()
    np.testing.assert_allclose(np.asarray(pc.points), pts, atol=1e-6)
    np.testing.assert_allclose(np.asarray(pc.colors), col / 255.0, atol=1e-6)
    # a wrong promised count is an error and leaves no file behind
    with pytest.raises(ValueError):
        with PlyWriter(tmp_path / "c.ply", count=5) as w:
            w.write(pts[:3])
            w.close()
    assert not (tmp_path / "c.ply").exists()


def test_previews_and_resize():
    d = np.tile(np.linspace(1, 2, 40, dtype=np.float32), (30, 1))
    d[:5, :5] = 0
    img = depth_preview(d, (1.0, 2.0))
    assert img.dtype == np.uint8 and img.shape[0] == 30 and img.shape[1] > 40  # colour bar
    assert np.all(img[:5, :5] == 0)
    # near (left) and far (right) get different colours
    assert np.abs(img[15, 6].astype(int) - img[15, 39].astype(int)).sum() > 100
    n = np.zeros((4, 4, 3), np.float32)
    n[..., 2] = -1
    n[0, 0] = 0
    rgb = normal_preview(n)
    assert rgb[1, 1].tolist() == [127, 127, 0] and rgb[0, 0].tolist() == [0, 0, 0]
    a = np.arange(6).reshape(2, 3)
    np.testing.assert_array_equal(resize_nearest(a, (4, 6)), np.kron(a, np.ones((2, 2), int)))


def test_depth_preview_png_is_the_preview_encoded(tmp_path):
    """One encoder for the export's preview files and the REST API's PNG bytes."""
    import cv2

    d = np.tile(np.linspace(1, 2, 40, dtype=np.float32), (30, 1))
    d[3:9, 4:7] = 0
    png = depth_preview_png(d, (1.2, 1.8))
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, depth_preview(d, (1.2, 1.8)))
    assert write_png(tmp_path / "p" / "d.png", depth_preview(d, (1.2, 1.8))).read_bytes() == png
    assert depth_preview_png(d) != png  # None: the map's own percentile range
    with pytest.raises(OSError, match="could not write PNG"):
        write_png(tmp_path / "p", depth_preview(d))  # a folder


# ------------------------------------------------------------------------- store + CLI
@pytest.fixture()
def job_store(tmp_path):
    """A real JobStore holding the synthetic demo scene (6 views, working 72 x 96, originals
    144 x 192) with exact final-stage maps (stage 1, scale 1.0) for every view."""
    import json

    from patchflow.pipeline.synthetic import make_scene
    from patchflow.pipeline.types import StageMaps
    from patchflow.service.job.spec import spec_from_dict
    from patchflow.storage.store import JobStore
    from tests.test_fusion import synthetic_meta

    sc = make_scene("demo", num_views=6, height=72, width=96, seed=1, num_surface_points=2000)
    meta = synthetic_meta(sc)
    meta.original_sizes = np.tile([144, 192], (sc.num_views, 1))
    spec = spec_from_dict({"name": "t", "scene": {"type": "colmap", "path": str(tmp_path / "scene")},
                           "output": {"store": str(tmp_path / "job.zarr")},
                           "patchmatch": {"scales": [0.5, 1.0], "iterations_per_scale": [1, 1]}})
    store = JobStore.create(tmp_path / "job.zarr", json.dumps(spec.model_dump(mode="json")))
    store.write_scene(meta)
    for v in range(sc.num_views):
        store.write_image(v, sc.images[v])
        S = len(meta.sources(v))
        store.write_maps(1, v, StageMaps(depth=sc.depth[v], normal=np.ascontiguousarray(sc.normal[v].transpose(2, 0, 1)),
                                         visibility=np.ones((S, 72, 96), np.float32),
                                         score=np.zeros((72, 96), np.float32)))
    return spec, store, sc


def test_fusion_step_parts_and_ply(job_store, tmp_path):
    from patchflow.service.job.fusion_step import default_ply_path, fusion_step, write_ply as store_ply

    spec, store, sc = job_store
    r0 = fusion_step(spec, store, [0, 1, 2], 0)
    assert r0["computed"] and r0["points"] > 1000
    r1 = fusion_step(spec, store, [3, 4, 5], 1)
    assert r1["computed"] and r1["part"] == 1
    assert fusion_step(spec, store, [0, 1, 2], 0)["computed"] is False  # resumable: skipped
    assert store.fused_parts() == [0, 1]
    assert store.marker("fused", 0)["views"] == [0, 1, 2]
    total = store.fused_count()
    assert total == r0["points"] + r1["points"]
    res = store_ply(store, overwrite=False)
    assert res["ply"] == str(default_ply_path(store)) and res["points"] == total and res["computed"]
    assert store_ply(store, overwrite=False)["computed"] is False
    back = read_ply(res["ply"])
    pts0, _, col0 = store.read_fused_part(0)
    np.testing.assert_array_equal(back["points"][: len(pts0)], pts0)
    np.testing.assert_array_equal(back["colors"][: len(pts0)], col0)
    # overwrite recomputes the same part deterministically
    again = fusion_step(spec, store, [0, 1, 2], 0, overwrite=True)
    assert again["computed"] and again["points"] == r0["points"]


def test_export_cli(job_store, tmp_path, capsys):
    o3d = pytest.importorskip("open3d")
    import cv2

    from patchflow.service import cli
    from patchflow.service.job.fusion_step import fusion_step

    spec, store, sc = job_store
    fusion_step(spec, store, [0, 1, 2, 3, 4, 5], 0)
    out = tmp_path / "export"
    rc = cli.main(["export", str(store.path), "--out", str(out), "--quiet"])
    assert rc == 0
    assert "exported 6 views" in capsys.readouterr().out
    pc = o3d.io.read_point_cloud(str(out / "fused.ply"))
    assert len(pc.points) == store.fused_count() > 0
    assert pc.has_normals() and pc.has_colors()
    for v, name in enumerate(sc.names):
        stem = name.rsplit(".", 1)[0]
        raw = np.load(out / "depth_raw" / f"{stem}.npy")
        filt = np.load(out / "depth" / f"{stem}.npy")
        nrm = np.load(out / "normal" / f"{stem}.npy")
        assert raw.shape == filt.shape == (144, 192) and nrm.shape == (144, 192, 3)
        assert raw.dtype == filt.dtype == np.float32
        np.testing.assert_array_equal(raw[::2, ::2], sc.depth[v])  # nearest 2x, exact values
        assert 0 < (filt > 0).sum() < (raw > 0).sum()
        assert np.all((filt == 0) | (raw > 0))
        assert read_pfm(out / "depth" / f"{stem}.pfm").tobytes() == filt.tobytes()
        assert read_pfm(out / "normal_raw" / f"{stem}.pfm").shape == (144, 192, 3)
        geo = read_colmap_bin(out / "colmap" / "stereo" / "depth_maps" / f"{name}.geometric.bin")
        assert geo.tobytes() == filt.tobytes()
        pho = read_colmap_bin(out / "colmap" / "stereo" / "depth_maps" / f"{name}.photometric.bin")
        assert pho.tobytes() == raw.tobytes()
        nb = read_colmap_bin(out / "colmap" / "stereo" / "normal_maps" / f"{name}.geometric.bin")
        assert nb.tobytes() == nrm.tobytes()
        prev = cv2.imread(str(out / "preview" / f"{stem}_depth.png"))
        assert prev is not None and prev.shape[0] == 144 and prev.shape[1] > 192
        assert cv2.imread(str(out / "colmap" / "images" / name)).shape == (144, 192, 3)
    cams = (out / "colmap" / "sparse" / "cameras.txt").read_text().splitlines()
    assert sum(1 for line in cams if "PINHOLE 192 144" in line) == 6
    assert (out / "colmap" / "stereo" / "fusion.cfg").read_text().split() == sc.names
    # pycolmap reads the exported sparse model with the same poses
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction(str(out / "colmap" / "sparse"))
    assert rec.num_images() == 6
    img = rec.image(1)
    T = np.eye(4)
    T[:3] = img.cam_from_world().matrix()
    np.testing.assert_allclose(T, store.read_scene().cam_T_world[0], atol=1e-9)
    # COLMAP's own fusion takes over from the exported workspace and lands on our surface
    opts = pycolmap.StereoFusionOptions()
    opts.min_num_pixels = 3
    pycolmap.stereo_fusion(str(tmp_path / "colmap_fused.ply"), str(out / "colmap"), input_type="geometric",
                           options=opts, output_type="PLY")
    theirs = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "colmap_fused.ply")).points)
    assert len(theirs) > 1000
    from patchflow.pipeline.evaluation import nearest_distances

    ours = np.concatenate([p for p, _, _ in store.iter_fused()])
    assert np.median(nearest_distances(theirs, ours)) < 0.03  # pixel footprint here ~0.04
    # only the ply, and bad input
    rc = cli.main(["export", str(store.path), "--out", str(tmp_path / "e2"), "--formats", "ply", "--quiet"])
    assert rc == 0 and (tmp_path / "e2" / "fused.ply").exists() and not (tmp_path / "e2" / "depth").exists()
    assert cli.main(["export", str(store.path), "--out", str(tmp_path / "e3"), "--formats", "obj"]) == 2
    assert cli.main(["export", str(tmp_path / "nope.zarr"), "--out", str(tmp_path / "e4")]) == 2
    assert "error:" in capsys.readouterr().err


def test_confidence_export_and_eval_raw_vs_filtered(tmp_path, capsys):
    """Maps with a wrong depth on a random quarter of the pixels: the fusion step stores each
    view's confidence and masks (done-marker), the export writes them next to the raw and
    filtered maps, and `patchflow eval --depth-dir EXPORT` scores both: filtering loses
    completeness and gains accuracy."""
    import json

    from patchflow.pipeline.synthetic import make_scene
    from patchflow.pipeline.types import StageMaps
    from patchflow.service import cli
    from patchflow.service.job.fusion_step import fusion_step
    from patchflow.service.job.spec import spec_from_dict
    from patchflow.storage.store import JobStore
    from tests.test_fusion import synthetic_meta

    sc = make_scene("demo", num_views=6, height=72, width=96, seed=1, num_surface_points=2000)
    meta = synthetic_meta(sc)
    spec = spec_from_dict({"name": "t", "scene": {"type": "colmap", "path": str(tmp_path / "scene")},
                           "output": {"store": str(tmp_path / "job.zarr")},
                           "patchmatch": {"scales": [0.5, 1.0], "iterations_per_scale": [1, 1]}})
    store = JobStore.create(tmp_path / "job.zarr", json.dumps(spec.model_dump(mode="json")))
    store.write_scene(meta)
    rng = np.random.default_rng(0)
    gt_dir = tmp_path / "gt"
    gt_dir.mkdir()
    for v in range(sc.num_views):
        store.write_image(v, sc.images[v])
        bad = rng.random((72, 96)) < 0.25
        depth = np.where(bad, sc.depth[v] * rng.uniform(0.7, 1.3, (72, 96)), sc.depth[v]).astype(np.float32)
        smax = spec.patchmatch.score_max
        score = np.where(bad, 0.75 * smax, 0.1 * smax).astype(np.float32)  # confidence 0.25 / 0.9
        store.write_maps(1, v, StageMaps(depth=depth, normal=np.ascontiguousarray(sc.normal[v].transpose(2, 0, 1)),
                                         visibility=np.ones((len(meta.sources(v)), 72, 96), np.float32),
                                         score=score))
        np.save(gt_dir / f"{sc.names[v].rsplit('.', 1)[0]}.npy", sc.depth[v])
    assert not store.confidence_done(0) and store.marker("confidence", 0) is None
    fusion_step(spec, store, list(range(6)), 0)
    for v in range(6):
        assert store.confidence_done(v) and store.marker("confidence", v)["stage"] == 1
        c = store.read_confidence(v)
        valid = sc.depth[v] > 0
        assert set(c) == {"confidence", "cost_confidence", "consistent_views", "keep"}
        np.testing.assert_array_equal(c["keep"].astype(bool), c["consistent_views"] >= 2)
        cc = c["cost_confidence"][valid & (c["cost_confidence"] > 0)]
        assert np.all(np.isclose(cc, 0.25, atol=1e-6) | np.isclose(cc, 0.9, atol=1e-6))
        assert np.all(c["confidence"] <= c["cost_confidence"] + 1e-6)
    assert store.completed()["confidence"] == list(range(6))

    out = tmp_path / "export"
    assert cli.main(["export", str(store.path), "--out", str(out), "--quiet", "--formats", "npy"]) == 0
    printed = capsys.readouterr().out
    assert "pixels with depth: raw" in printed and "filtered" in printed
    for v, name in enumerate(sc.names):
        stem = name.rsplit(".", 1)[0]
        conf = np.load(out / "confidence" / f"{stem}.npy")
        filt = np.load(out / "depth" / f"{stem}.npy")
        np.testing.assert_array_equal(conf, store.read_confidence(v)["confidence"])
        np.testing.assert_array_equal(filt > 0, store.read_confidence(v)["keep"].astype(bool) & (filt > 0))
        assert conf.dtype == np.float32 and 0 <= conf.min() and conf.max() <= 1

    js = tmp_path / "m.json"
    rc = cli.main(["eval", "--depth-dir", str(out), "--gt-depth-dir", str(gt_dir), "--json", str(js),
                   "--depth-thresholds", "0.01,0.05"])
    assert rc == 0
    table = capsys.readouterr().out
    assert "raw" in table and "filtered" in table and "accuracy < 0.01 %" in table
    m = json.loads(js.read_text())
    raw, filt = m["depth_raw"], m["depth"]
    assert raw["num_views"] == filt["num_views"] == 6
    assert raw["completeness"] > filt["completeness"] > 0.3
    assert filt["abs_rel"] < 0.5 * raw["abs_rel"]
    # accuracy: the share of predicted pixels within 5 cm rises with filtering (within 1 cm the
    # 5x5 median fusion applies moves the exact pixels next to outliers)
    assert filt["within"]["0.05"] / filt["completeness"] > raw["within"]["0.05"] / raw["completeness"] + 0.1
    # the depth/ folder next to depth_raw/ scores both too; a plain folder only itself
    assert cli.main(["eval", "--depth-dir", str(out / "depth"), "--gt-depth-dir", str(gt_dir),
                     "--json", str(js)]) == 0
    assert set(json.loads(js.read_text())) == {"depth", "depth_raw"}
    assert cli.main(["eval", "--depth-dir", str(out / "depth_raw"), "--gt-depth-dir", str(gt_dir),
                     "--json", str(js)]) == 0
    assert set(json.loads(js.read_text())) == {"depth"}
