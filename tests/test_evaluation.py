"""Tests of pipeline/evaluation.py: depth metrics with hand-computed values, cloud accuracy /
completeness / F1 on constructed clouds, and the `patchflow eval` command end to end."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from patchflow.pipeline.evaluation import DepthMetrics, cloud_metrics, depth_metrics


def test_depth_metrics_known_values():
    gt = np.array([[1.0, 2.0], [4.0, 0.0]])  # 3 valid gt pixels
    pred = np.array([[1.1, 0.0], [4.4, 9.0]])  # one miss, one prediction without gt
    m = depth_metrics(pred, gt, thresholds=(0.2, 0.5), rel_thresholds=(0.05, 0.15))
    assert m["num_gt_pixels"] == 3 and m["num_predicted_pixels"] == 2
    assert m["completeness"] == pytest.approx(2 / 3)
    assert m["abs_rel"] == pytest.approx((0.1 / 1 + 0.4 / 4) / 2)  # 0.1
    assert m["mean_abs_error"] == pytest.approx(0.25)
    assert m["median_abs_error"] == pytest.approx(0.25)
    assert m["rmse"] == pytest.approx(np.sqrt((0.01 + 0.16) / 2))
    assert m["within"]["0.2"] == pytest.approx(1 / 3)  # only 1.1 vs 1.0; the miss counts
    assert m["within"]["0.5"] == pytest.approx(2 / 3)
    assert m["within_rel"]["0.05"] == pytest.approx(0.0)
    assert m["within_rel"]["0.15"] == pytest.approx(2 / 3)


def test_depth_metrics_pooling_and_errors():
    acc = DepthMetrics(thresholds=(0.5,))
    acc.add(np.array([[1.0, 3.0]]), np.array([[1.0, 2.0]]))
    acc.add(np.array([[0.0]]), np.array([[5.0]]))
    r = acc.result()
    assert r["num_views"] == 2 and r["num_gt_pixels"] == 3
    assert r["completeness"] == pytest.approx(2 / 3)
    assert r["median_abs_error"] == pytest.approx(0.5)
    assert r["within"]["0.5"] == pytest.approx(1 / 3)
    with pytest.raises(ValueError):
        depth_metrics(np.zeros((2, 2)), np.zeros((2, 3)))
    empty = depth_metrics(np.zeros((2, 2)), np.zeros((2, 2)), (0.1,))
    assert empty["completeness"] == 0.0 and np.isnan(empty["abs_rel"])


def test_cloud_metrics_known_values():
    gt = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    # 3 points near gt (offsets 0.01, 0.03, 0.01), 1 far outlier; gt point 3 not covered
    pred = np.array([[0.01, 0, 0], [1, 0.03, 0], [2, 0, 0.01], [10, 10, 10]])
    m = cloud_metrics(pred, gt, thresholds=(0.02, 0.05))
    a, b = m["thresholds"]["0.02"], m["thresholds"]["0.05"]
    assert a["accuracy"] == pytest.approx(0.5) and a["completeness"] == pytest.approx(0.5)
    assert a["f1"] == pytest.approx(0.5)
    assert b["accuracy"] == pytest.approx(0.75) and b["completeness"] == pytest.approx(0.75)
    assert b["f1"] == pytest.approx(0.75)
    assert m["num_pred"] == 4 and m["num_gt"] == 4
    same = cloud_metrics(gt, gt, (0.001,))
    assert same["thresholds"]["0.001"]["f1"] == 1.0
    none = cloud_metrics(np.zeros((0, 3)), gt, (0.1,))
    assert none["thresholds"]["0.1"]["f1"] == 0.0


def test_eval_command_cloud_and_depth(tmp_path, capsys):
    from patchflow.service.commands import eval as eval_cmd
    from patchflow.storage.export import write_ply

    rng = np.random.default_rng(0)
    gt = (0.2 * np.stack(np.meshgrid(*[np.arange(10)] * 3), -1).reshape(-1, 3)).astype(np.float32)  # 0.2 apart
    pred = gt[:750] + 0.003 * rng.standard_normal((750, 3)).astype(np.float32)
    write_ply(tmp_path / "fused.ply", pred, np.zeros_like(pred), np.zeros((750, 3), np.uint8))
    write_ply(tmp_path / "gt.ply", gt)
    out = tmp_path / "m.json"
    args = eval_cmd.build_parser().parse_args(
        ["--cloud", str(tmp_path / "fused.ply"), "--gt-cloud", str(tmp_path / "gt.ply"),
         "--thresholds", "0.02,0.05", "--json", str(out)])
    assert eval_cmd.main(args) == 0
    res = json.loads(out.read_text())
    c = res["cloud"]["thresholds"]["0.05"]
    assert c["accuracy"] > 0.99 and c["completeness"] == pytest.approx(0.75)
    assert "F1" in capsys.readouterr().out

    # depth: predictions in metres as .npy, gt uint16 millimetres as PNG (HoloLens layout)
    (tmp_path / "pred").mkdir()
    (tmp_path / "gt").mkdir()
    g = np.full((6, 8), 2000, np.uint16)
    g[0, 0] = 0
    cv2.imwrite(str(tmp_path / "gt" / "00003.png"), g)
    p = np.full((3, 4), 2.01, np.float32)  # half resolution: resized by nearest
    p[2, 3] = 0
    np.save(tmp_path / "pred" / "00003.npy", p)
    args = eval_cmd.build_parser().parse_args(
        ["--depth-dir", str(tmp_path / "pred"), "--gt-depth-dir", str(tmp_path / "gt"), "--gt-scale", "0.001",
         "--depth-thresholds", "0.02", "--json", str(out)])
    assert eval_cmd.main(args) == 0
    d = json.loads(out.read_text())["depth"]
    assert d["num_gt_pixels"] == 47
    assert d["completeness"] == pytest.approx(43 / 47)
    assert d["abs_rel"] == pytest.approx(0.005, rel=1e-4)
    assert d["within"]["0.02"] == pytest.approx(43 / 47)


def test_eval_cli_hololens_depth_gt(shared_data, tmp_path, capsys):
    """Real HoloLens depth_gt (uint16 mm): predictions 1% too far (metres, .npy) with every
    second row missing give AbsRel 0.01 and completeness 1/2 through `patchflow eval`."""
    import shutil

    from patchflow.service import cli
    from tests.conftest import require_scene

    scene = require_scene(shared_data, "hololens_000_dev")
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    valid_rows = 0
    total = 0
    for stem in ("00003", "00004", "00005"):
        shutil.copy(scene / "depth_gt" / f"{stem}.png", gt_dir / f"{stem}.png")
        g = cv2.imread(str(gt_dir / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert g.dtype == np.uint16
        p = (g.astype(np.float64) * 0.001 * 1.01).astype(np.float32)
        p[1::2] = 0
        valid_rows += int((g[0::2] > 0).sum())
        total += int((g > 0).sum())
        np.save(pred_dir / f"{stem}.npy", p)
    out = tmp_path / "d.json"
    rc = cli.main(["eval", "--depth-dir", str(pred_dir), "--gt-depth-dir", str(gt_dir), "--gt-scale", "0.001",
                   "--rel-thresholds", "0.005,0.02", "--json", str(out)])
    assert rc == 0
    assert "AbsRel" in capsys.readouterr().out
    d = json.loads(out.read_text())["depth"]
    assert d["num_views"] == 3 and d["num_gt_pixels"] == total
    assert d["completeness"] == pytest.approx(valid_rows / total)
    assert d["abs_rel"] == pytest.approx(0.01, rel=1e-4)
    assert d["within_rel"]["0.02"] == pytest.approx(valid_rows / total)
    assert d["within_rel"]["0.005"] == 0.0
    # user errors exit 2 with a message naming the problem
    assert cli.main(["eval", "--depth-dir", str(pred_dir)]) == 2
    assert cli.main(["eval", "--cloud", str(tmp_path / "missing.ply"), "--gt-cloud", str(tmp_path / "x.ply")]) == 2
    err = capsys.readouterr().err
    assert "--gt-depth-dir" in err and "missing.ply" in err
