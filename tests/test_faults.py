"""Faults in real runs of `patchflow run` (subprocess, embedded Ray): a Ray worker killed in
the middle of a stage task is retried and the job's maps equal an undisturbed run's; a
killed driver leaves complete outputs that a rerun keeps (same run ids) while it finishes
the rest, again with identical maps. Only processes this module started are killed."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from patchflow.service.cluster import _alive, descendants
from patchflow.storage.store import JobStore
from tests.test_cli import PATCHFLOW
from tests.test_dag_local import tiny_spec, write_tiny_scene

REPO = Path(__file__).resolve().parents[1]
STAGES = 3


def _write(spec, path: Path) -> Path:
    path.write_text(yaml.safe_dump(spec.model_dump(mode="json"), sort_keys=False))
    return path


def _start(job: Path, **env_over: str) -> subprocess.Popen:
    cmd = [str(PATCHFLOW)] if PATCHFLOW.exists() else [sys.executable, "-m", "patchflow"]
    env = {**os.environ, **env_over}
    return subprocess.Popen(cmd + ["run", str(job), "--no-progress"], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def _kill_tree(proc: subprocess.Popen) -> None:
    """SIGKILL a process we started and every descendant (its embedded Ray included)."""
    seen: set[int] = set()
    for _ in range(3):
        pids = [proc.pid] + descendants(proc.pid) if proc.poll() is None else list(seen)
        seen.update(pids)
        for p in list(seen):
            try:
                os.kill(p, signal.SIGKILL)
            except OSError:
                pass
        time.sleep(0.2)
    proc.wait(timeout=30)
    deadline = time.monotonic() + 20
    while any(_alive(p) for p in seen) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(p) for p in seen), "processes survived SIGKILL"


def _all_depths(store: JobStore, views: int) -> dict:
    return {(k, v): store.read_maps(k, v).depth.numpy() for k in range(STAGES) for v in range(views)}


def _markers(store: JobStore, views: int) -> dict:
    return {(k, v): store.marker("maps", k, v) for k in range(STAGES) for v in range(views)}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An undisturbed run of the job: its folder, scene and depth maps."""
    root = tmp_path_factory.mktemp("faults")
    scene = write_tiny_scene(root)
    job = _write(tiny_spec(scene, root / "ref.zarr"), root / "ref.yaml")
    proc = _start(job)
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    store = JobStore.open(root / "ref.zarr")
    n = store.read_scene().num_views
    return {"root": root, "scene": scene, "views": n, "depths": _all_depths(store, n)}


def test_killed_worker_is_retried_and_result_unchanged(reference, tmp_path):
    job = _write(tiny_spec(reference["scene"], tmp_path / "job.zarr"), tmp_path / "job.yaml")
    pid_dir = tmp_path / "pids"
    proc = _start(job, PATCHFLOW_TASK_PID_DIR=str(pid_dir), PATCHFLOW_TASK_DELAY_S="1.5")
    try:
        target = pid_dir / "stage1_view1.pid"
        deadline = time.monotonic() + 180
        while not target.exists():
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < deadline, "stage 1 never started"
            time.sleep(0.05)
        pid = int(target.read_text())
        assert _alive(pid)
        os.kill(pid, signal.SIGKILL)  # the worker dies inside the task's 1.5 s window
        out, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            _kill_tree(proc)
    assert proc.returncode == 0, out
    store = JobStore.open(tmp_path / "job.zarr")
    m = store.marker("maps", 1, 1)
    assert m is not None and m["pid"] != pid, "the killed task was not recomputed elsewhere"
    got = _all_depths(store, reference["views"])
    for key, ref in reference["depths"].items():
        np.testing.assert_array_equal(got[key], ref, err_msg=str(key))
    assert store.get_state() == "done"


def test_killed_driver_resumes_without_recomputing(reference, tmp_path):
    job = _write(tiny_spec(reference["scene"], tmp_path / "job.zarr"), tmp_path / "job.yaml")
    n = reference["views"]
    proc = _start(job, PATCHFLOW_TASK_DELAY_S="1.0")
    try:
        deadline = time.monotonic() + 180
        store = None
        while True:
            assert proc.poll() is None, "the job ended before it could be interrupted"
            assert time.monotonic() < deadline, "no stage maps appeared"
            if store is None and (tmp_path / "job.zarr" / "zarr.json").exists():
                store = JobStore.open(tmp_path / "job.zarr")
            if store is not None and sum(m is not None for m in _markers(store, n).values()) >= 3:
                break
            time.sleep(0.05)
    finally:
        _kill_tree(proc)
    before = {k: m for k, m in _markers(store, n).items() if m is not None}
    assert 3 <= len(before) < STAGES * n, f"{len(before)} of {STAGES * n} maps complete at kill"
    assert store.get_state() == "running"  # the driver never got to record an end state
    first_run = {m["run_id"] for m in before.values()}
    assert len(first_run) == 1

    proc = _start(job)
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    after = _markers(store, n)
    for key, m in before.items():
        assert after[key] == m, f"{key} was recomputed"
    new = {k: m for k, m in after.items() if k not in before}
    assert new and all(m is not None and m["run_id"] not in first_run for m in new.values())
    got = _all_depths(store, n)
    for key, ref in reference["depths"].items():
        np.testing.assert_array_equal(got[key], ref, err_msg=str(key))
    assert store.get_state() == "done"
