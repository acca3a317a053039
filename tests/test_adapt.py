"""`patchflow adapt`: pseudo-labels from a quality ncc run of the job's own scene, resumable
fine-tuning into the job store, the spec field that selects the adapted weights, and the
errors for a tiny scene and missing weights."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from patchflow.pipeline.networks import load_pretrained, model_from_file
from patchflow.service.job.spec import load_spec
from tests.test_dag_local import write_tiny_scene

REPO = Path(__file__).resolve().parents[1]


def _cli(*args, cwd=None, timeout=2400):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "patchflow", *args], capture_output=True, text=True,
                          env=env, cwd=cwd, timeout=timeout)


def _job(tmp: Path, scene: Path, **over) -> Path:
    d = {"name": "adapt-test", "scene": {"type": "colmap", "path": str(scene)}, "num_source_views": 4,
         "max_image_size_px": 80, "output": {"store": str(tmp / "job.zarr")},
         "compute": {"mode": "local", "num_cpus": 2},
         "patchmatch": {"scorer": "learned", "scales": [0.125, 0.25, 0.5], "iterations_per_scale": [2, 1, 1]}, **over}
    p = tmp / "job.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.fixture(scope="module")
def scene5(tmp_path_factory) -> Path:
    return write_tiny_scene(tmp_path_factory.mktemp("adapt5"), num_views=5, height=60, width=80)


def test_adapt_tiny_scene_is_a_clear_error(tmp_path):
    scene = write_tiny_scene(tmp_path, num_views=3, height=48, width=64)
    r = _cli("adapt", str(_job(tmp_path, scene)), "--minutes", "0.1", "--no-progress")
    assert r.returncode == 2, r.stderr
    assert "at least 4" in r.stderr and "scene" in r.stderr
    assert not (tmp_path / "job.zarr" / "adapt" / "weights.pt").exists()


def test_adapted_weights_missing_is_a_clear_error(tmp_path, scene5):
    spec = _job(tmp_path, scene5, learned_weights="adapted")
    r = _cli("run", str(spec), "--no-progress")
    assert r.returncode == 2, r.stderr
    assert "patchflow adapt" in r.stderr and "learned_weights" in r.stderr


def test_adapt_resumes_writes_weights_and_run_uses_them(tmp_path, scene5):
    spec = _job(tmp_path, scene5, learned_weights="adapted")
    work = tmp_path / "job.zarr" / "adapt"
    r = _cli("adapt", str(spec), "--minutes", "5", "--max-steps", "3", "--crop", "48x64", "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    assert (work / "weights.pt").is_file() and (work / "pseudo.zarr").is_dir()
    labels = sorted((work / "pseudo").glob("*.npz"))
    assert len(labels) == 5
    with np.load(labels[0]) as z:
        assert (z["depth"] > 0).any() and z["normal"].shape[0] == 3
    state = torch.load(work / "checkpoint.pt", weights_only=True)
    assert state["step"] == 3
    adapted = model_from_file(work / "weights.pt")
    shipped = load_pretrained()
    diff = max(float((a - b).abs().max()) for a, b in zip(adapted.state_dict().values(), shipped.state_dict().values()))
    assert diff > 0
    # a second invocation continues from the checkpoint
    r = _cli("adapt", str(spec), "--minutes", "5", "--max-steps", "5", "--crop", "48x64", "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming" in r.stderr
    assert torch.load(work / "checkpoint.pt", weights_only=True)["step"] == 5
    log = [json.loads(x) for x in (work / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in log] == [1, 2, 3, 4, 5]
    # the job runs with them (the store folder already holds adapt/ before the first run)
    r = _cli("run", str(spec), "--no-progress", "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    assert load_spec(spec).learned_weights == "adapted"
    from patchflow.service.job.steps import resolve_weights

    assert resolve_weights(load_spec(spec)) == work / "weights.pt"
    # inspect still reads the store with adapt/ inside it
    r = _cli("inspect", str(tmp_path / "job.zarr"))
    assert r.returncode == 0, r.stderr[-2000:]


def test_label_sigma_sets_the_candidate_targets(tmp_path, scene5):
    """`--label-sigma` narrows the candidate likelihood (finest scale; 2x and 4x coarser), the
    default keeps the pre-training sigmas, and an out-of-range value is a clear error."""
    from patchflow.pipeline.pretrain import PretrainOptions
    from patchflow.service.learning.adaptation import AdaptConfig, _start

    run = _start(tmp_path / "a.pt", AdaptConfig(minutes=1, label_sigma=0.0025, progress=False))
    assert run.options.sigma_depth_rel == pytest.approx((0.01, 0.005, 0.0025))
    run = _start(tmp_path / "b.pt", AdaptConfig(minutes=1, progress=False))
    assert run.options.sigma_depth_rel == PretrainOptions().sigma_depth_rel
    for bad in ("0", "0.5"):
        r = _cli("adapt", str(_job(tmp_path, scene5)), "--minutes", "1", "--label-sigma", bad, "--no-progress")
        assert r.returncode == 2 and "--label-sigma" in r.stderr, r.stderr
    assert not (tmp_path / "job.zarr").exists()
