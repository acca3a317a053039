"""Shared pytest fixtures: real data location, device option."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def pytest_addoption(parser):
    parser.addoption("--device", default="cpu", help="torch device for kernel tests (cpu, cuda)")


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
