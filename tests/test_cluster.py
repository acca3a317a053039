"""A real two-node Ray cluster on 127.0.0.1 (two `ray start` processes, token auth on, one
CPU each, the client's virtualenv not on the nodes' PATH): a job submitted through the Jobs
API with the `patchflow` CLI and its default entrypoint runs on both nodes and gives the same
depth maps as local mode; `status` exit codes per state; a stop through Ray leaves the store
'cancelled' (as a REST cancel does); auth failures are one line, exit 1. The fixture stops
only the processes it started, by PID."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from patchflow.service.cluster import LocalCluster
from patchflow.service.commands.submit import STATUS_EXIT
from patchflow.service.job.runner import run_job
from patchflow.storage.store import JobStore
from tests.test_cli import assert_client_error, run_cli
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
    info = json.loads(res.stdout)
    assert res.returncode == STATUS_EXIT[info["status"]], (res.returncode, info, res.stderr)
    return info


def test_nodes_do_not_have_the_client_venv_on_path(cluster):
    bindir = str(Path(sys.executable).parent)
    assert bindir not in cluster.env["PATH"].split(os.pathsep)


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
    # the default entrypoint names the submitting interpreter: no `patchflow` on PATH needed
    info = _wait_status(cluster, job_id)
    assert sys.executable in info["entrypoint"]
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
    assert run_job(local, progress=False).state == "done"
    ls = JobStore.open(local.output.store)
    for k in range(3):
        for v in range(meta.num_views):
            a, b = store.read_maps(k, v), ls.read_maps(k, v)
            np.testing.assert_array_equal(a.depth.numpy(), b.depth.numpy())
            np.testing.assert_array_equal(a.normal.numpy(), b.normal.numpy())
    assert ls.fused_count() == store.fused_count() > 0


def test_cancel_and_unknown_job(cluster, tmp_path):
    scene = write_tiny_scene(tmp_path)
    # long enough (a minute or more on one CPU per node) to be stopped while it runs
    spec = tiny_spec(scene, tmp_path / "c.zarr", patchmatch={"scales": [0.125, 0.25, 0.5], "iterations_per_scale": [12, 12, 12]})
    store = Path(spec.output.store)
    job = tmp_path / "job.yaml"
    _write_job(job, spec)
    res = run_cli("submit", str(job), "--address", cluster.dashboard_url, env=cluster.env)
    assert res.returncode == 0, res.stderr
    job_id = res.stdout.strip().splitlines()[-1]
    res = run_cli("status", job_id, "--address", cluster.dashboard_url, env=cluster.env)
    assert res.returncode == 5 and ("PENDING" in res.stdout or "RUNNING" in res.stdout), res
    # stop it once its driver runs the job (the store says 'running')
    deadline = time.monotonic() + 240
    state = None
    while time.monotonic() < deadline and state != "running":
        if (store / "zarr.json").is_file():
            try:
                state = JobStore.open(store, read_only=True).get_state()
            except Exception:  # noqa: BLE001 - being created right now
                state = None
        if state in ("done", "failed"):
            break
        time.sleep(0.1)
    t0 = time.monotonic()
    res = run_cli("cancel", job_id, "--address", cluster.dashboard_url, env=cluster.env)
    assert res.returncode == 0, res.stderr
    info = _wait_status(cluster, job_id, timeout_s=90)
    store_state = JobStore.open(store, read_only=True).get_state()
    if state == "running" and "stop requested" in res.stdout:
        assert info["status"] == "STOPPED"
        # the same end state as a job cancelled through REST (tests/test_api.py)
        assert store_state == "cancelled", store_state
    else:  # finished before the stop arrived (only on a very fast machine)
        assert time.monotonic() - t0 < 90 and info["status"] == "SUCCEEDED"
        assert store_state == "done"
    res = run_cli("status", "raysubmit_doesnotexist", "--address", cluster.dashboard_url,
                  env=cluster.env)
    assert res.returncode == 2 and "no Ray job" in res.stderr, res.stderr


def test_failed_job_exit_code_and_auth_errors(cluster, tmp_path):
    scene = write_tiny_scene(tmp_path)
    job = tmp_path / "job.yaml"
    _write_job(job, tiny_spec(scene, tmp_path / "f.zarr"))
    res = run_cli("submit", str(job), "--address", cluster.dashboard_url,
                  "--entrypoint-command", "false", env=cluster.env)  # `false run ...`: exits 1
    assert res.returncode == 0, res.stderr
    job_id = res.stdout.strip().splitlines()[-1]
    info = _wait_status(cluster, job_id, timeout_s=120)
    assert info["status"] == "FAILED"
    res = run_cli("status", job_id, "--address", cluster.dashboard_url, env=cluster.env)
    assert res.returncode == 3 and "FAILED" in res.stdout, res
    res = run_cli("submit", str(job), "--address", cluster.dashboard_url, "--wait",
                  "--entrypoint-command", "false", env=cluster.env, timeout=120)
    assert res.returncode == 3 and "FAILED" in res.stdout, res

    # token auth: no token, then a wrong one -> one line naming what to set, exit 1
    no_token = {k: v for k, v in cluster.env.items() if not k.startswith("RAY_AUTH")}
    no_token["RAY_AUTH_MODE"] = "disabled"
    wrong = {**cluster.env, "RAY_AUTH_TOKEN": "0" * 32}
    for env in (no_token, wrong):
        for cmd in ("status", "cancel", "logs"):
            assert_client_error(run_cli(cmd, job_id, "--address", cluster.dashboard_url, env=env),
                                "RAY_AUTH_TOKEN")
        assert_client_error(run_cli("submit", str(job), "--address", cluster.dashboard_url,
                                    env=env), "RAY_AUTH_TOKEN")
