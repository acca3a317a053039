"""Shared pytest fixtures: real data location, device option."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu", help="torch device for kernel tests (cpu, cuda)")
    parser.addoption("--test-order", default="file",
                     help="'file' (as written), 'reverse', or 'random:SEED': run the collected tests "
                     "in that order, to check that no test depends on another having run before it")


def pytest_collection_modifyitems(config, items):
    order = config.getoption("--test-order")
    if order == "file":
        return
    if order == "reverse":
        items.reverse()
    elif order.startswith("random:") and order[7:].isdigit():
        import random

        random.Random(int(order[7:])).shuffle(items)
    else:
        raise pytest.UsageError(f"--test-order must be file, reverse or random:SEED, got {order!r}")


@pytest.fixture(scope="session")
def device(request) -> str:
    return request.config.getoption("--device")


def shared_data_dir() -> Path:
    env = os.environ.get("PATCHFLOW_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data; skipped where absent (a user's clone) but a failure under CI=true."""
    root = shared_data_dir()
    if not root.is_dir():
        msg = f"real scenes not found at {root} (set PATCHFLOW_SHARED_DATA)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return root


def require_scene(root: Path, name: str) -> Path:
    """Path of one scene folder under shared data, with the same skip/fail rule."""
    path = root / name
    if not path.is_dir():
        msg = f"scene {name} not found under {root}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="module")
def shared_ray():
    """One embedded 2-CPU Ray for a module's tests (run_job reuses a connection it finds)."""
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


# ----------------------------------------------------------------------------- S3 test server
S3_BUCKET = "patchflow-test"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3_env():
    """A moto S3 server on 127.0.0.1 with one bucket; the AWS variables that reach it (set in
    os.environ for this module, so subprocesses and Ray workers inherit them)."""
    import boto3

    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "testing",
           "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                boto3.client("s3", endpoint_url=env["AWS_ENDPOINT_URL"]).create_bucket(Bucket=S3_BUCKET)
                break
            except Exception:  # noqa: BLE001 - server still starting
                assert proc.poll() is None, "moto server exited"
                assert time.monotonic() < deadline, "moto server did not come up"
                time.sleep(0.2)
        yield env
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
