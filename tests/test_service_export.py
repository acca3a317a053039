"""service/job/export.py called as a library (no argparse): a real job store exported to a COLMAP
dense workspace, the summary it returns and its input errors."""
from __future__ import annotations

import numpy as np
import pytest

from patchflow.service.errors import PatchflowInputError
from patchflow.service.job.export import export_store, parse_formats
from patchflow.storage.export import read_colmap_bin
from tests.test_export import job_store  # noqa: F401 - the real-store fixture


def test_export_store_writes_a_colmap_workspace(job_store, tmp_path):  # noqa: F811
    from patchflow.service.job.fusion_step import fusion_step

    spec, store, sc = job_store
    fusion_step(spec, store, list(range(sc.num_views)), 0)
    out = tmp_path / "ws"
    summary = export_store(store, out, ["bin"], views=[0, 2, 3], progress=False)
    assert summary["stage"] == 1 and summary["views"] == 3 and summary["warnings"] == []
    assert summary["files"] == {"bin": 12}  # depth + normal, photometric + geometric, per view
    assert 0 < summary["density"]["filtered"] < summary["density"]["raw"] <= 1
    colmap = out / "colmap"
    assert sorted(p.name for p in out.iterdir()) == ["colmap"]  # only what was asked for
    assert (colmap / "stereo" / "fusion.cfg").read_text().split() == [sc.names[v] for v in (0, 2, 3)]
    assert sorted(p.name for p in (colmap / "images").iterdir()) == sorted(sc.names[v] for v in (0, 2, 3))
    for v in (0, 2, 3):
        raw = read_colmap_bin(colmap / "stereo" / "depth_maps" / f"{sc.names[v]}.photometric.bin")
        geo = read_colmap_bin(colmap / "stereo" / "depth_maps" / f"{sc.names[v]}.geometric.bin")
        assert raw.shape == geo.shape == (144, 192)  # the original resolution
        np.testing.assert_array_equal(raw[::2, ::2], sc.depth[v])
        assert np.all((geo == 0) | (raw > 0)) and 0 < (geo > 0).sum() < (raw > 0).sum()
    cameras = [ln for ln in (colmap / "sparse" / "cameras.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(cameras) == sc.num_views and all(" PINHOLE 192 144 " in ln for ln in cameras)
    images = [ln for ln in (colmap / "sparse" / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    # two lines per image (pose, then observations); the exported views observe the tie points
    observed = [images[2 * i + 1] for i in range(sc.num_views)]
    assert all(observed[v].strip() for v in (0, 2, 3))
    assert not any(observed[v].strip() for v in (1, 4, 5))
    points = [ln for ln in (colmap / "sparse" / "points3D.txt").read_text().splitlines() if not ln.startswith("#")]
    assert len(points) > 0


def test_export_store_warns_and_refuses(job_store, tmp_path):  # noqa: F811
    spec, store, sc = job_store
    summary = export_store(store, tmp_path / "a", ["ply"], progress=False)  # nothing fused yet
    assert summary["files"] == {"ply": 0} and "points" not in summary
    assert len(summary["warnings"]) == 1 and "no fused parts" in summary["warnings"][0]
    with pytest.raises(PatchflowInputError, match=r"views \[9\] have no stage 1 maps"):
        export_store(store, tmp_path / "b", ["npy"], views=[0, 9], progress=False)
    summary = export_store(store, tmp_path / "c", ["npy"], stage=0, progress=False)  # no stage 0 maps
    assert summary["files"] == {"npy": 0} and "no view has stage 0 maps" in summary["warnings"][0]
    assert parse_formats(" PLY,.npy ") == ["ply", "npy"]
    with pytest.raises(PatchflowInputError, match="unknown format"):
        parse_formats("ply,jpg")
