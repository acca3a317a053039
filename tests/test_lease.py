"""The store writer lease (storage/lease.py) on a local folder and on a real S3 server (moto's
server mode, tests/conftest.py `s3_env`): a second writer fails at once naming the first, a
stale lease is taken over by exactly one of several simultaneous takers, the lease is released
on an exception, a killed holder's lease is taken over at once, and `run_job` refuses a store
whose lease another job holds without touching the store."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from patchflow.storage.lease import StoreLease, StoreLeaseError, read_lease
from patchflow.storage.store import JobStore, StoreError, inspect_store

from tests.conftest import S3_BUCKET


@pytest.fixture(params=["local", "s3"])
def where(request, tmp_path) -> str:
    """A store location that does not exist yet: a folder, or a fresh prefix on moto S3."""
    if request.param == "local":
        return str(tmp_path / "job.zarr")
    request.getfixturevalue("s3_env")
    return f"s3://{S3_BUCKET}/lease/{request.node.name.replace('[', '-').rstrip(']')}/{time.time_ns()}.zarr"


class FakeClock:
    def __init__(self, t: float = 1.9e9):
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_second_writer_fails_at_once_naming_the_first(where):
    first = StoreLease(where, "job-A", heartbeat_s=60, ttl_s=300).acquire()
    try:
        held = read_lease(where)
        t0 = time.monotonic()
        with pytest.raises(StoreLeaseError) as err:
            StoreLease(where, "job-B", heartbeat_s=60, ttl_s=300).acquire()
        assert time.monotonic() - t0 < 5, "the second writer did not fail at once"
        msg = str(err.value)
        for part in (where, "job job-A", f"host {socket.gethostname()}", f"pid {os.getpid()}", "since ",
                     "last heartbeat"):
            assert part in msg, (part, msg)
        assert err.value.path == where
        assert read_lease(where) == held  # the refused writer changed nothing
        JobStore.create(where, '{"name": "a"}')
        assert f"writer    job job-A (host {socket.gethostname()}" in inspect_store(where)
    finally:
        first.release()
    assert read_lease(where) is None and "writer " not in inspect_store(where)
    StoreLease(where, "job-B", heartbeat_s=60, ttl_s=300).acquire(heartbeat=False).release()


def test_stale_lease_is_taken_over_and_the_old_holder_learns_it(where):
    clock = FakeClock()
    old = StoreLease(where, "job-A", heartbeat_s=1, ttl_s=5, clock=clock).acquire(heartbeat=False)
    clock.t += 4  # not stale yet
    with pytest.raises(StoreLeaseError, match="job-A"):
        StoreLease(where, "job-B", heartbeat_s=1, ttl_s=5, clock=clock).acquire(heartbeat=False)
    assert old.renew()  # heartbeat at +4
    clock.t += 4
    with pytest.raises(StoreLeaseError, match="job-A"):
        StoreLease(where, "job-B", heartbeat_s=1, ttl_s=5, clock=clock).acquire(heartbeat=False)
    clock.t += 2  # 6 s since the last heartbeat > ttl 5 s
    new = StoreLease(where, "job-B", heartbeat_s=1, ttl_s=5, clock=clock).acquire(heartbeat=False)
    assert new.took_over is not None and new.took_over.job_id == "job-A"
    assert new.generation == old.generation + 1
    holder = read_lease(where)
    assert holder.job_id == "job-B" and holder.token == new.token
    assert not old.renew() and old.lost.is_set()
    with pytest.raises(StoreLeaseError, match="lost its writer lease.*job job-B"):
        old.check()
    old.release()  # must not delete the new holder's record
    assert read_lease(where).token == new.token
    new.check()
    new.release()
    assert read_lease(where) is None


def test_simultaneous_takers_of_one_stale_lease_get_one_winner(where):
    clock = FakeClock()
    StoreLease(where, "job-dead", heartbeat_s=1, ttl_s=5, clock=clock).acquire(heartbeat=False)
    clock.t += 60
    n = 6
    barrier = threading.Barrier(n)
    won: list[StoreLease] = []
    refused: list[str] = []

    def take(i: int) -> None:
        lease = StoreLease(where, f"taker-{i}", heartbeat_s=1, ttl_s=5, clock=clock)
        barrier.wait()
        try:
            won.append(lease.acquire(heartbeat=False))
        except StoreLeaseError as err:
            refused.append(str(err))

    threads = [threading.Thread(target=take, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(won) == 1, [w.job_id for w in won]
    assert len(refused) == n - 1
    winner = won[0]
    assert read_lease(where).token == winner.token
    assert all(f"job {winner.job_id} " in m or "could not take" in m for m in refused), refused
    winner.release()


def test_lease_is_released_when_the_body_raises_and_heartbeats_run(where):
    with pytest.raises(RuntimeError, match="boom"):
        with StoreLease(where, "job-A", heartbeat_s=0.2, ttl_s=5) as lease:
            first = read_lease(where).heartbeat_at
            deadline = time.monotonic() + 10
            while read_lease(where).heartbeat_at == first:
                assert time.monotonic() < deadline, "the heartbeat thread never renewed the lease"
                time.sleep(0.05)
            raise RuntimeError("boom")
    assert read_lease(where) is None
    assert lease._thread is None and lease.generation is None
    again = StoreLease(where, "job-B", heartbeat_s=60, ttl_s=300).acquire(heartbeat=False)
    assert again.took_over is None
    again.release()


def test_killed_holder_on_this_machine_is_taken_over_at_once(where, tmp_path):
    """The crash case: a writer killed with SIGKILL left a fresh-looking lease; the same
    machine sees its pid gone and takes over without waiting for the TTL."""
    ready = tmp_path / "ready"
    code = ("import sys, time, pathlib; from patchflow.storage.lease import StoreLease; "
            "StoreLease(sys.argv[1], 'job-crashed', heartbeat_s=30, ttl_s=600).acquire(); "
            "pathlib.Path(sys.argv[2]).write_text('x'); time.sleep(600)")
    proc = subprocess.Popen([sys.executable, "-c", code, where, str(ready)], env=os.environ.copy())
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert proc.poll() is None, "the holder process died"
            assert time.monotonic() < deadline, "the holder never took the lease"
            time.sleep(0.05)
        with pytest.raises(StoreLeaseError, match=f"job-crashed.*pid {proc.pid}"):
            StoreLease(where, "job-B", heartbeat_s=30, ttl_s=600).acquire(heartbeat=False)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    lease = StoreLease(where, "job-B", heartbeat_s=30, ttl_s=600).acquire(heartbeat=False)
    assert lease.took_over.job_id == "job-crashed"
    lease.release()


def test_lease_on_a_file_path_is_a_clear_store_error(tmp_path):
    target = tmp_path / "not-a-folder"
    target.write_text("user data")
    with pytest.raises(StoreError, match="not-a-folder: exists and is not a folder"):
        StoreLease(target, "job-A", heartbeat_s=1, ttl_s=5).acquire()
    assert target.read_text() == "user data"


def test_lease_settings_come_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("PATCHFLOW_LEASE_HEARTBEAT_S", "2.5")
    monkeypatch.setenv("PATCHFLOW_LEASE_TTL_S", "30")
    lease = StoreLease(tmp_path / "s.zarr", "job-A")
    assert (lease.heartbeat_s, lease.ttl_s) == (2.5, 30.0)
    monkeypatch.setenv("PATCHFLOW_LEASE_TTL_S", "soon")
    with pytest.raises(ValueError, match="PATCHFLOW_LEASE_TTL_S='soon'"):
        StoreLease(tmp_path / "s.zarr", "job-A")


def test_store_with_only_a_lease_is_created_as_a_new_store(where):
    """The lease is taken before the store exists; creating the store keeps it."""
    with StoreLease(where, "job-A", heartbeat_s=60, ttl_s=300) as lease:
        store = JobStore.create(where, '{"name": "a"}')
        assert store.get_state() == "created"
        assert read_lease(where).token == lease.token
    assert read_lease(where) is None
    assert JobStore.open(where).get_state() == "created"


def test_jobs_hold_the_lease_and_a_second_writer_is_refused_without_touching_the_store(tmp_path):
    """Through the entry points: `patchflow run` refuses a store another job is writing
    (exit 2, the holder named, nothing created); run_job holds the lease under its job id while
    it runs, releases it at the end, and a refused writer leaves a finished store as it was."""
    from patchflow.service.job.runner import run_job
    from tests.test_dag_local import tiny_spec, write_tiny_scene
    from tests.test_faults import _start, _write

    spec = tiny_spec(write_tiny_scene(tmp_path, num_views=3, height=32, width=48), tmp_path / "job.zarr")
    job = _write(spec, tmp_path / "job.yaml")
    other = StoreLease(spec.output.store, "rest-job-7", heartbeat_s=60, ttl_s=300).acquire()
    try:
        proc = _start(job)
        out, _ = proc.communicate(timeout=120)
        assert proc.returncode == 2, out
        assert "is being written by job rest-job-7" in out and str(spec.output.store) in out, out
        assert not (tmp_path / "job.zarr" / "zarr.json").exists()
    finally:
        other.release()
    seen = []
    result = run_job(spec, progress=False, job_id="job-42",
                     on_plan=lambda plan: seen.append(read_lease(spec.output.store)))
    assert result.state == "done"
    assert seen[0].job_id == "job-42" and seen[0].pid == os.getpid()
    assert read_lease(spec.output.store) is None
    with StoreLease(spec.output.store, "rest-job-8", heartbeat_s=60, ttl_s=300):
        with pytest.raises(StoreLeaseError, match="rest-job-8"):
            run_job(spec, progress=False)
    assert JobStore.open(spec.output.store).get_state() == "done"


def test_a_submitted_jobs_driver_names_its_ray_submission_id(monkeypatch):
    from patchflow.service.cluster import ray_submission_id

    monkeypatch.delenv("RAY_JOB_CONFIG_JSON_ENV_VAR", raising=False)
    assert ray_submission_id() is None
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR",
                       '{"runtime_env": {}, "metadata": {"job_submission_id": "raysubmit_abc"}}')
    assert ray_submission_id() == "raysubmit_abc"


def test_a_job_that_loses_its_lease_fails_and_leaves_the_store_to_the_new_writer(tmp_path):
    """Another job takes the lease over while this one runs (as after a stall longer than
    the TTL): the run fails naming the new holder and does not write the store's state."""
    from patchflow.service.job.runner import run_job
    from tests.test_dag_local import tiny_spec, write_tiny_scene

    spec = tiny_spec(write_tiny_scene(tmp_path, num_views=3, height=32, width=48), tmp_path / "job.zarr")
    taker: list[StoreLease] = []

    def take_over(plan: dict) -> None:
        future = FakeClock(time.time() + 3600)  # the job's heartbeat looks an hour old
        taker.append(StoreLease(spec.output.store, "job-new", heartbeat_s=60, ttl_s=300,
                                clock=future).acquire(heartbeat=False))
        JobStore.open(spec.output.store).set_state("taken")

    try:
        with pytest.raises(StoreLeaseError, match="job job-old lost its writer lease.*job job-new"):
            run_job(spec, progress=False, job_id="job-old", on_plan=take_over)
        assert read_lease(spec.output.store).job_id == "job-new"
        assert JobStore.open(spec.output.store).get_state() == "taken"
    finally:
        for lease in taker:
            lease.release()
