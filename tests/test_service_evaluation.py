"""service/learning/evaluation.py called as a library: depth maps of several formats matched by stem,
an export folder's raw and filtered maps, clouds and their input errors."""
from __future__ import annotations

import numpy as np
import pytest

from patchflow.service.errors import PatchflowInputError
from patchflow.service.learning.evaluation import depth_dirs, eval_cloud, eval_depth, parse_thresholds, read_depth
from patchflow.storage.export import write_colmap_bin, write_pfm


def test_eval_depth_matches_stems_across_formats(tmp_path):
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir()
    gt.mkdir()
    g = np.full((4, 6), 2.0, np.float32)
    np.save(gt / "a.npy", g)
    np.save(gt / "b.npy", g)
    np.save(gt / "c.npy", g)  # no prediction: a miss, and listed
    write_pfm(pred / "a.pfm", np.full((4, 6), 2.1, np.float32))
    write_colmap_bin(pred / "b.png.photometric.bin", np.full((4, 6), 9.0, np.float32))
    write_colmap_bin(pred / "b.png.geometric.bin", np.full((4, 6), 2.0, np.float32))  # preferred
    np.testing.assert_array_equal(read_depth(pred / "a.pfm"), np.full((4, 6), np.float32(2.1), np.float64))
    res = eval_depth(pred, gt, depth_thresholds="0.05,0.2", rel_thresholds="0.01")
    assert res["num_views"] == 2 and res["num_gt_pixels"] == 48  # c has no prediction
    assert res["missing_predictions"] == ["c"]
    assert res["within"]["0.2"] == pytest.approx(1.0) and res["within"]["0.05"] == pytest.approx(0.5)
    assert res["abs_rel"] == pytest.approx(0.025, rel=1e-5)  # (0.05 + 0) / 2
    scaled = eval_depth(pred, gt, pred_scale=2.0, gt_scale=2.0, depth_thresholds="0.05,0.2", rel_thresholds="0.01")
    assert scaled["abs_rel"] == pytest.approx(res["abs_rel"], rel=1e-6)
    with pytest.raises(PatchflowInputError, match="no file stem in common"):
        eval_depth(pred, tmp_path)


def test_depth_dirs_of_an_export_folder(tmp_path):
    (tmp_path / "depth").mkdir()
    (tmp_path / "depth_raw").mkdir()
    both = {"raw": tmp_path / "depth_raw", "filtered": tmp_path / "depth"}
    assert depth_dirs(tmp_path) == both and depth_dirs(tmp_path / "depth") == both
    assert depth_dirs(tmp_path / "depth_raw") == {"depth": tmp_path / "depth_raw"}


def test_eval_cloud_and_bad_input(tmp_path):
    gt = np.stack(np.meshgrid(*[np.arange(5.0)] * 3), -1).reshape(-1, 3)
    np.save(tmp_path / "gt.npy", gt)
    np.save(tmp_path / "pred.npy", gt[:100] + 0.01)
    m = eval_cloud(tmp_path / "pred.npy", tmp_path / "gt.npy", thresholds="0.05")
    t = m["thresholds"]["0.05"]
    assert t["accuracy"] == 1.0 and t["completeness"] == pytest.approx(100 / 125)
    sub = eval_cloud(tmp_path / "pred.npy", tmp_path / "gt.npy", thresholds="0.05", max_points=50)
    assert sub["num_pred"] == 50 and sub["num_gt"] == 50
    with pytest.raises(PatchflowInputError, match="file not found"):
        eval_cloud(tmp_path / "missing.npy", tmp_path / "gt.npy")
    np.save(tmp_path / "flat.npy", np.zeros(5))
    with pytest.raises(PatchflowInputError, match=r"expected an \(M, 3\) array"):
        eval_cloud(tmp_path / "flat.npy", tmp_path / "gt.npy")
    assert parse_thresholds("0.1, 0.2", "--t") == [0.1, 0.2]
    with pytest.raises(PatchflowInputError, match="positive"):
        parse_thresholds("0.1,-1", "--t")
