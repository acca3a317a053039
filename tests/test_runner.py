"""service/job/runner.py: `run_job` returns a RunResult on success and on cancel, and its
summary dict keeps the keys `patchflow run --json` and the REST API have always shown."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest

from patchflow.service.job.runner import RunResult, run_job
from patchflow.storage.store import JobStore
from tests.test_dag_local import tiny_spec, write_tiny_scene

DONE_KEYS = ["state", "name", "run_id", "store", "ply", "mesh", "num_views", "ref_views", "timings",
             "computed", "skipped", "counts", "ray", "warnings"]
CANCELLED_KEYS = ["state", "name", "run_id", "store", "ply", "timings", "computed", "skipped", "counts",
                  "warnings"]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return write_tiny_scene(tmp_path_factory.mktemp("runner_scene"))


def test_run_job_returns_a_done_result_then_a_resumed_one(scene_dir, tmp_path, shared_ray):
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr")
    result = run_job(spec, progress=False)
    assert isinstance(result, RunResult) and result.done and result.state == "done"
    assert result.name == "tiny" and result.store == str(spec.output.store) and len(result.run_id) == 12
    assert Path(result.ply).is_file() and result.mesh is None
    assert result.num_views == 4 and result.ref_views == [0, 1, 2, 3]
    assert result.counts == {"stage0": 4, "stage1": 4, "stage2": 4, "fusion": 2}
    assert result.computed == result.counts and result.skipped == {}
    assert set(result.timings) == {"stage0", "stage1", "stage2", "fusion", "import", "total",
                                   "engine_task_seconds", "stage_task_seconds"}
    assert 0 < result.timings["stage0"] <= result.timings["fusion"] < result.timings["total"]
    assert result.ray["units"] >= 1 and 1 <= result.ray["max_in_flight"] <= result.ray["window"]
    summary = result.to_summary()
    assert list(summary) == DONE_KEYS
    assert json.loads(json.dumps(summary)) == summary  # what the REST API stores
    summary["computed"]["stage0"] = 0  # a copy: the result stays as it was
    assert result.computed["stage0"] == 4
    again = run_job(spec, progress=False)
    assert again.done and again.computed == {} and again.skipped == result.counts
    assert again.ray == {} and again.run_id != result.run_id  # no task ran in Ray
    assert JobStore.open(spec.output.store).get_state() == "done"


def test_run_job_returns_a_cancelled_result(scene_dir, tmp_path, shared_ray):
    spec = tiny_spec(scene_dir, tmp_path / "job.zarr")
    ev = threading.Event()
    ev.set()
    result = run_job(spec, progress=False, cancel_event=ev)
    assert isinstance(result, RunResult) and not result.done and result.state == "cancelled"
    assert result.ply is None and result.num_views is None and result.ref_views is None
    assert list(result.timings) == ["total"] and result.timings["total"] > 0
    assert result.computed == result.skipped == result.counts == {} and result.warnings == []
    summary = result.to_summary()
    assert list(summary) == CANCELLED_KEYS and summary["state"] == "cancelled"
    assert JobStore.open(spec.output.store).get_state() == "cancelled"

