"""Meshing (pipeline/meshing.py, storage/mesh_io.py, service/job/mesh_step.py, `patchflow mesh`,
the spec's `mesh` section, `patchflow eval` with meshes) on the synthetic demo scene, whose
exact surface is known: errors are measured along camera rays by exact ray casting."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from patchflow.pipeline.meshing import MeshOptions, poisson_mesh, sample_mesh, voxel_downsample
from patchflow.pipeline.synthetic import cast_rays, make_scene, sample_surface
from patchflow.storage.mesh_io import read_mesh, read_mesh_meta, write_mesh, write_mesh_obj, write_mesh_ply

REPO = Path(__file__).resolve().parents[1]


def ray_error(scene, points: np.ndarray) -> np.ndarray:
    """Per point (P,) the smallest |camera z - exact surface depth along the same pixel ray| over
    the views that see it (inf where no view's ray hits a surface): the point's distance to the
    exact surface along a viewing ray (>= the Euclidean distance)."""
    X = np.asarray(points, np.float64)
    best = np.full(len(X), np.inf)
    H, W = scene.hw
    for i in range(scene.num_views):
        T = scene.cam_T_world[i]
        x = X @ T[:3, :3].T + T[:3, 3]
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (x @ scene.K[i].T)[:, :2] / z[:, None]
        ok = (z > 0) & (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
        if not ok.any():
            continue
        d, _, pid = cast_rays(scene.primitives, scene.K[i], T, uv[ok])
        err = np.where(pid >= 0, np.abs(d - z[ok]), np.inf)
        best[ok] = np.minimum(best[ok], err)
    return best


@pytest.fixture(scope="module")
def demo():
    return make_scene("demo", num_views=8, height=96, width=128, seed=0)


# Tolerances, scene units (the demo scene is about 6 x 3 x 1.8 units, cameras ~3 units away).
EXACT_MEDIAN_TOL = 0.005  # median ray error of a mesh of exact surface samples
EXACT_AREA_TOL = 0.02  # ... and 85 % of its area within this distance


def test_poisson_mesh_of_exact_demo_surface_is_within_tolerance(demo):
    pts, nrm = sample_surface(demo, 60000, seed=1)
    mesh = poisson_mesh(pts, nrm, None, MeshOptions(depth=8, density_quantile=0.1))
    assert mesh.num_triangles > 10000
    assert mesh.meta["voxel_size_m"] is None and mesh.meta["points_meshed"] == 60000
    err = ray_error(demo, sample_mesh(mesh.vertices, mesh.faces, 30000, seed=0))
    assert np.median(err) < EXACT_MEDIAN_TOL, np.median(err)
    assert np.mean(err < EXACT_AREA_TOL) > 0.85, np.mean(err < EXACT_AREA_TOL)
    # trimming matters: without it Poisson closes the open scene with a large invented surface
    untrimmed = poisson_mesh(pts, nrm, None, MeshOptions(depth=8, density_quantile=0.0))
    err0 = ray_error(demo, sample_mesh(untrimmed.vertices, untrimmed.faces, 30000, seed=0))
    assert np.mean(err0 < EXACT_AREA_TOL) < np.mean(err < EXACT_AREA_TOL) - 0.2


def test_voxel_downsampling_and_simplification_are_recorded(demo):
    pts, nrm = sample_surface(demo, 20000, seed=2)
    col = np.full((len(pts), 3), 200, np.uint8)
    col[:, 0] = 30
    mesh = poisson_mesh(pts, nrm, col, MeshOptions(depth=7, max_points=5000, target_triangles=3000))
    v = mesh.meta["voxel_size_m"]
    assert v is not None and v > 0 and mesh.meta["points_meshed"] <= 5000
    assert mesh.num_triangles <= 3300
    assert mesh.vertex_colors is not None and mesh.vertex_colors.shape == mesh.vertices.shape
    assert abs(float(np.median(mesh.vertex_colors[:, 0])) - 30) <= 3  # colours carried through
    p2, n2, c2 = voxel_downsample(pts, nrm, col, 0.1)
    assert len(p2) < len(pts) and np.allclose(np.linalg.norm(n2, axis=1), 1, atol=1e-5)
    assert (c2[:, 0] == 30).all()


def test_mesh_files_round_trip_with_metadata(tmp_path, demo):
    pts, nrm = sample_surface(demo, 8000, seed=3)
    mesh = poisson_mesh(pts, nrm, np.full((len(pts), 3), 90, np.uint8),
                        MeshOptions(depth=6, voxel_size_m=0.05))
    ply = write_mesh(tmp_path / "m.ply", mesh)
    obj = write_mesh(tmp_path / "m.obj", mesh)
    head = ply.read_bytes()[:2000].decode("latin-1")
    assert "format binary_little_endian 1.0" in head and "comment patchflow voxel_size_m 0.05" in head
    assert f"element face {mesh.num_triangles}" in head
    for path in (ply, obj):
        v, f = read_mesh(path)
        assert f.shape == (mesh.num_triangles, 3)
        # (Open3D's OBJ reader may reorder vertices: compare the sets and the area)
        np.testing.assert_allclose(np.sort(v, axis=0), np.sort(mesh.vertices, axis=0), atol=1e-4)
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
        assert abs(area - mesh.area()) < 1e-3 * mesh.area()
    assert read_mesh_meta(ply)["voxel_size_m"] == 0.05
    (tmp_path / "m.ply.json").unlink()
    assert read_mesh_meta(ply)["voxel_size_m"] == 0.05  # from the header comments
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(ply))
    assert m.has_vertex_colors() and abs(np.asarray(m.vertex_colors).mean() * 255 - 90) < 2
    with pytest.raises(ValueError, match="out of range"):
        write_mesh_ply(tmp_path / "bad.ply", mesh.vertices, mesh.faces + len(mesh.vertices))
    assert not (tmp_path / "bad.ply").exists()
    with pytest.raises(ValueError, match=".ply or .obj"):
        write_mesh(tmp_path / "m.stl", mesh)
    write_mesh_obj(tmp_path / "plain.obj", mesh.vertices, mesh.faces)
    assert read_mesh(tmp_path / "plain.obj")[1].shape[0] == mesh.num_triangles


def test_sample_mesh_is_area_uniform():
    # two triangles of area 1 and 3: samples split 1:3
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [10, 0, 0], [13, 0, 0], [10, 2, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    s = sample_mesh(v, f, 40000, seed=0)
    frac = np.mean(s[:, 0] >= 10)
    assert abs(frac - 0.75) < 0.01
    assert np.all(s[:, 2] == 0)


def _cli(*args, env_extra=None):
    env = {**os.environ, "PYTHONPATH": str(REPO), **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "patchflow", *args], capture_output=True, text=True,
                          env=env, timeout=600)


# A short job at 96 x 128 px fuses a cloud whose median ray error is about 0.05 units; the
# mesh of that cloud must stay within twice the cloud's own median error and 0.15 units.
JOB_MEDIAN_TOL = 0.15
JOB_CLOUD_FACTOR = 2.0


def test_job_ends_with_mesh_and_cli_meshes_and_evaluates(tmp_path):
    from patchflow.service.scenes.demo import write_colmap_scene
    from patchflow.service.job.runner import run_job
    from patchflow.service.job.spec import spec_from_dict
    from patchflow.storage.store import JobStore

    scene = make_scene("demo", num_views=6, height=96, width=128, seed=0)
    write_colmap_scene(scene, tmp_path / "scene")
    spec = spec_from_dict({
        "name": "meshjob",
        "scene": {"type": "colmap", "path": str(tmp_path / "scene")},
        "num_source_views": 3,
        "max_image_size_px": 128,
        "patchmatch": {"scales": [0.125, 0.25, 0.5], "iterations_per_scale": [4, 2, 2], "scorer": "ncc", "fused_kernel": "off"},
        "fusion": {"min_consistent_views": 1},
        "mesh": {"enabled": True, "depth": 8, "density_quantile": 0.2},
        "output": {"store": str(tmp_path / "job.zarr")},
        "compute": {"mode": "local", "num_cpus": 2},
    }, source="<test>")
    summary = run_job(spec, progress=False)
    assert summary.state == "done"
    mesh_path = Path(summary.mesh)
    assert mesh_path == tmp_path / "job.mesh.ply" and mesh_path.is_file()
    meta = read_mesh_meta(mesh_path)
    store = JobStore.open(spec.output.store)
    assert meta["fused_points"] == store.fused_count() and "voxel_size_m" in meta
    v, f = read_mesh(mesh_path)
    err = ray_error(scene, sample_mesh(v, f, 20000, seed=0))
    from patchflow.service.job.mesh_step import read_fused_cloud

    cloud_err = ray_error(scene, read_fused_cloud(store)[0])
    assert np.median(err) < min(JOB_MEDIAN_TOL, JOB_CLOUD_FACTOR * np.median(cloud_err)), (
        np.median(err), np.median(cloud_err))
    # rerun: the mesh is up to date and kept
    mtime = mesh_path.stat().st_mtime_ns
    again = run_job(spec, progress=False)
    assert again.mesh == str(mesh_path) and mesh_path.stat().st_mtime_ns == mtime

    # CLI: OBJ with other options; eval with the mesh as prediction against exact samples
    obj = tmp_path / "cli.obj"
    r = _cli("mesh", str(tmp_path / "job.zarr"), "--out", str(obj), "--obj", "--depth", "7",
             "--target-triangles", "5000", "--json")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["computed"] and res["triangles"] <= 5500 and obj.is_file()
    gt, _ = sample_surface(scene, 30000, seed=5)
    np.save(tmp_path / "gt.npy", gt)
    r = _cli("eval", "--cloud", str(mesh_path), "--gt-cloud", str(tmp_path / "gt.npy"),
             "--thresholds", "0.05", "--json", str(tmp_path / "m.json"))
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "m.json").read_text())["cloud"]
    assert m["num_pred"] >= 30000  # sampled: as many points as the ground truth has
    assert m["thresholds"]["0.05"]["accuracy"] > 0.2  # the sampled mesh is as good as the cloud
    # and the other way round: the mesh as ground truth for the fused cloud
    r = _cli("eval", "--cloud", summary.ply, "--gt-cloud", str(mesh_path), "--thresholds", "0.05",
             "--mesh-samples", "50000", "--json", str(tmp_path / "m2.json"))
    assert r.returncode == 0, r.stderr
    m2 = json.loads((tmp_path / "m2.json").read_text())["cloud"]
    assert m2["num_gt"] == 50000 and m2["thresholds"]["0.05"]["accuracy"] > 0.6
    # bad input: a store with no fused points, an unknown suffix
    r = _cli("mesh", str(tmp_path / "job.zarr"), "--out", str(tmp_path / "x.stl"))
    assert r.returncode == 2 and "ply or .obj" in r.stderr
    empty = JobStore.create(tmp_path / "empty.zarr", json.dumps({"name": "e"}))
    r = _cli("mesh", str(empty.path))
    assert r.returncode == 2 and "no fused points" in r.stderr
