"""A real two-node Ray cluster on 127.0.0.1 (two `ray start` processes, token auth on, one
CPU each): a job submitted through the Jobs API with the `patchflow` CLI runs on both nodes
and gives the same depth maps as local mode. The fixture stops only the processes it
started, by PID."""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import yaml

from service.cluster import LocalCluster
from service.runner import run_job
from storage.store import JobStore
from tests.test_cli import run_cli
from tests.test_dag_local import tiny_spec, write_tiny_scene

pytestmark = pytest.mark.cluster


@pytest.fixture(scope="module")
def cluster():
    with LocalCluster(num_nodes=2, num_cpus_per_node=1) as c:
        yield c


def _write_job(path, spec) -> None:
    path.write_text(yaml.safe_dump(spec.model_dump(mode="json"), sort_keys=False))


def _wait_status(cluster, job_id: str, timeout_s: float = 300) -> dict:
    res = run_cli("status", job_id, "--address", cluster.dashboard_url, "--wait", "--json",
                  env=cluster.env, timeout=timeout_s)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_submitted_job_uses_both_nodes_and_matches_local_mode(cluster, tmp_path):
    scene = write_tiny_scene(tmp_path)
    spec = tiny_spec(scene, tmp_path / "cluster.zarr", num_source_views=3,
                     compute={"mode": "ray", "address": "auto", "num_cpus_per_task": 1})
    job = tmp_path / "job.yaml"
    _write_job(job, spec)
    res = run_cli("submit", str(job), "--address", cluster.dashboard_url, env=cluster.env)
    assert res.returncode == 0, res.stderr
    job_id = res.stdout.strip().splitlines()[-1]
    assert job_id.startswith("raysubmit_")
    info = _wait_status(cluster, job_id)
    logs = run_cli("logs", job_id, "--address", cluster.dashboard_url, env=cluster.env).stdout
    assert info["status"] == "SUCCEEDED", logs
    assert "job tiny: done" in logs
    assert info["metadata"]["store"] == str(spec.output.store)

    store = JobStore.open(spec.output.store)
    assert store.get_state() == "done"
    meta = store.read_scene()
    nodes = set()
    for k in range(3):
        for v in range(meta.num_views):
            m = store.marker("maps", k, v)
            assert m is not None, (k, v)
            nodes.add(m["node_id"])
    assert len(nodes) == 2, f"stage tasks ran on {len(nodes)} node(s), expected both"

    # the same job in local mode (embedded Ray in this process) gives identical maps
    local = tiny_spec(scene, tmp_path / "local.zarr", num_source_views=3)
    assert run_job(local, progress=False)["state"] == "done"
    ls = JobStore.open(local.output.store)
    for k in range(3):
        for v in range(meta.num_views):
            a, b = store.read_maps(k, v), ls.read_maps(k, v)
            np.testing.assert_array_equal(a.depth.numpy(), b.depth.numpy())
            np.testing.assert_array_equal(a.normal.numpy(), b.normal.numpy())
    assert ls.fused_count() == store.fused_count() > 0


def test_cancel_and_unknown_job(cluster, tmp_path):
    scene = write_tiny_scene(tmp_path)
    spec = tiny_spec(scene, tmp_path / "c.zarr")
    job = tmp_path / "job.yaml"
    _write_job(job, spec)
    res = run_cli("submit", str(job), "--address", cluster.dashboard_url, env=cluster.env)
    assert res.returncode == 0, res.stderr
    job_id = res.stdout.strip().splitlines()[-1]
    t0 = time.monotonic()
    res = run_cli("cancel", job_id, "--address", cluster.dashboard_url, env=cluster.env)
    assert res.returncode == 0, res.stderr
    info = _wait_status(cluster, job_id, timeout_s=60)
    if "stop requested" in res.stdout:
        assert info["status"] == "STOPPED"
    else:  # finished before the stop arrived (only on a very fast machine)
        assert time.monotonic() - t0 < 60 and info["status"] == "SUCCEEDED"
    res = run_cli("status", "raysubmit_doesnotexist", "--address", cluster.dashboard_url,
                  env=cluster.env)
    assert res.returncode == 2 and "no Ray job" in res.stderr, res.stderr
