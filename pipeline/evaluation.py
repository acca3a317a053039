"""Evaluation of depth maps and fused clouds against ground truth.

Owns the metrics only (numpy + scipy cKDTree); file reading lives in `service/evaluation.py`,
table printing in `service/commands/eval.py`. Depth metrics count a ground-truth pixel without
a prediction as a miss; cloud metrics follow ETH3D: accuracy = fraction of reconstructed points
within t of the ground truth, completeness = fraction of ground-truth points within t of the
reconstruction, F1 = their harmonic mean.
"""
from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
from scipy.spatial import cKDTree


def _key(t: float) -> str:
    return f"{float(t):g}"


class DepthMetrics:
    """Accumulates depth errors over many views; `result()` gives the pooled metrics.

    Per view: `add(pred, gt)` with pred, gt (H, W) float, same scene units, 0 (or non-finite)
    = no value. Pixels count where gt is valid; a missing prediction counts as a miss in
    completeness and in the threshold fractions; AbsRel / errors use pixels with both valid.
    """

    def __init__(self, thresholds: Sequence[float] = (), rel_thresholds: Sequence[float] = ()):
        self.thresholds = [float(t) for t in thresholds]
        self.rel_thresholds = [float(t) for t in rel_thresholds]
        self.num_gt = 0
        self.num_both = 0
        self.sum_abs_rel = 0.0
        self.sum_abs = 0.0
        self.sum_sq = 0.0
        self.within = np.zeros(len(self.thresholds), dtype=np.int64)
        self.within_rel = np.zeros(len(self.rel_thresholds), dtype=np.int64)
        self._errors: list[np.ndarray] = []
        self.num_views = 0

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        pred = np.asarray(pred, dtype=np.float64)
        gt = np.asarray(gt, dtype=np.float64)
        if pred.shape != gt.shape or pred.ndim != 2:
            raise ValueError(f"pred {pred.shape} and gt {gt.shape} must be equal (H, W) shapes")
        g_ok = np.isfinite(gt) & (gt > 0)
        p_ok = np.isfinite(pred) & (pred > 0)
        both = g_ok & p_ok
        err = np.abs(pred[both] - gt[both])
        rel = err / gt[both]
        self.num_views += 1
        self.num_gt += int(g_ok.sum())
        self.num_both += int(both.sum())
        self.sum_abs_rel += float(rel.sum())
        self.sum_abs += float(err.sum())
        self.sum_sq += float((err**2).sum())
        for i, t in enumerate(self.thresholds):
            self.within[i] += int((err < t).sum())
        for i, t in enumerate(self.rel_thresholds):
            self.within_rel[i] += int((rel < t).sum())
        self._errors.append(err.astype(np.float32))

    def result(self) -> dict:
        nb = max(self.num_both, 1)
        ng = max(self.num_gt, 1)
        errs = np.concatenate(self._errors) if self._errors else np.zeros(0, np.float32)
        return {
            "num_views": self.num_views,
            "num_gt_pixels": self.num_gt,
            "num_predicted_pixels": self.num_both,
            "completeness": self.num_both / ng if self.num_gt else 0.0,
            "abs_rel": self.sum_abs_rel / nb if self.num_both else float("nan"),
            "mean_abs_error": self.sum_abs / nb if self.num_both else float("nan"),
            "rmse": float(np.sqrt(self.sum_sq / nb)) if self.num_both else float("nan"),
            "median_abs_error": float(np.median(errs)) if len(errs) else float("nan"),
            "within": {_key(t): int(c) / ng if self.num_gt else 0.0 for t, c in zip(self.thresholds, self.within)},
            "within_rel": {
                _key(t): int(c) / ng if self.num_gt else 0.0 for t, c in zip(self.rel_thresholds, self.within_rel)
            },
        }


def depth_metrics(pred: np.ndarray, gt: np.ndarray, thresholds: Sequence[float] = (),
                  rel_thresholds: Sequence[float] = ()) -> dict:
    """Metrics of one predicted depth map against ground truth.

    pred, gt: (H, W) float, scene units, 0 = no value. thresholds: absolute errors (scene units);
    rel_thresholds: relative errors |pred - gt| / gt. Returns a dict: completeness (fraction of
    valid gt pixels with a prediction), abs_rel, mean_abs_error, rmse, median_abs_error (pixels
    with both), within[t] / within_rel[t] (fraction of valid gt pixels predicted within t; a
    missing prediction is a miss), num_gt_pixels, num_predicted_pixels.
    """
    acc = DepthMetrics(thresholds, rel_thresholds)
    acc.add(pred, gt)
    return acc.result()


def nearest_distances(query: np.ndarray, reference: np.ndarray, max_distance: float = np.inf,
                      chunk: int = 1 << 18, workers: int = 1) -> np.ndarray:
    """Distance (M,) float64 from each query point (M, 3) to its nearest reference point (P, 3);
    inf beyond max_distance (or when reference is empty). Queries run in chunks."""
    query = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    reference = np.asarray(reference, dtype=np.float64).reshape(-1, 3)
    out = np.full(len(query), np.inf)
    if len(reference) == 0 or len(query) == 0:
        return out
    tree = cKDTree(reference)
    for s in range(0, len(query), chunk):
        d, _ = tree.query(query[s:s + chunk], k=1, distance_upper_bound=max_distance, workers=workers)
        out[s:s + chunk] = d
    return out


def cloud_metrics(pred_pts: np.ndarray, gt_pts: np.ndarray, thresholds: Iterable[float] = (0.02, 0.05),
                  workers: int = 1) -> dict:
    """ETH3D-style accuracy / completeness / F1 of a reconstructed cloud.

    pred_pts: (M, 3) reconstructed points, gt_pts: (P, 3) ground-truth points, same frame and
    units; thresholds in those units. Returns {'num_pred', 'num_gt', 'thresholds': {t: {'accuracy',
    'completeness', 'f1'}}} with fractions in [0, 1], plus median distances each way (within the
    largest threshold x 4; inf when farther).
    """
    thresholds = sorted(float(t) for t in thresholds)
    if not thresholds:
        raise ValueError("cloud_metrics needs at least one threshold")
    cap = 4 * thresholds[-1]
    d_pred = nearest_distances(pred_pts, gt_pts, cap, workers=workers)
    d_gt = nearest_distances(gt_pts, pred_pts, cap, workers=workers)
    res = {}
    for t in thresholds:
        acc = float(np.mean(d_pred < t)) if len(d_pred) else 0.0
        comp = float(np.mean(d_gt < t)) if len(d_gt) else 0.0
        f1 = 2 * acc * comp / (acc + comp) if acc + comp > 0 else 0.0
        res[_key(t)] = {"accuracy": acc, "completeness": comp, "f1": f1}
    return {
        "num_pred": int(len(d_pred)),
        "num_gt": int(len(d_gt)),
        "median_pred_to_gt": float(np.median(d_pred)) if len(d_pred) else float("inf"),
        "median_gt_to_pred": float(np.median(d_gt)) if len(d_gt) else float("inf"),
        "thresholds": res,
    }
