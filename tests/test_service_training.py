"""service/learning/training.py called as a library (no argparse): REINFORCE and pre-training for a
couple of tiny steps, resuming, and the supervised loop's stop rule and checkpoints."""
from __future__ import annotations

import json

import pytest
import torch

from patchflow.pipeline.networks import model_from_file
from patchflow.service.errors import PatchflowInputError
from patchflow.service.learning.training import TrainConfig, int_list, start_supervised, supervised_loop, train

TINY = dict(height=32, width=48, iterations=(1, 1, 1), train_seeds="0-1", val_seeds="50", val_samples=1,
            checkpoint_every=1)


def test_train_two_steps_then_resume_one_more(tmp_path):
    out = tmp_path / "run"
    first = train(TrainConfig(out=out, steps=2, **TINY))
    assert first.steps == 2 and first.target == 2 and not first.stopped_early
    assert first.weights == out / "weights.pt" and first.pretrain_weights is None and first.wall_s > 0
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in log] == [1, 2] and all("loss" in x and "reward" in x for x in log)
    history = json.loads((out / "validation.json").read_text())
    assert [h["step"] for h in history] == [0, 2]  # initial and final
    blob = torch.load(out / "weights.pt", weights_only=True)
    assert blob["meta"]["steps"] == 2 and blob["meta"]["train_seeds"] == "0-1"
    again = train(TrainConfig(out=out, steps=3, **TINY))
    assert again.steps == 3 and again.wall_s >= first.wall_s
    assert [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()] == [1, 2, 3]
    assert torch.load(out / "checkpoint.pt", weights_only=True)["step"] == 3
    model_from_file(out / "weights.pt")  # loadable


def test_train_refuses_bad_config(tmp_path):
    with pytest.raises(PatchflowInputError, match="overlap"):
        train(TrainConfig(out=tmp_path / "a", steps=1, **{**TINY, "val_seeds": "1"}))
    with pytest.raises(PatchflowInputError, match=">= 1"):
        train(TrainConfig(out=tmp_path / "b", steps=0, **TINY))
    with pytest.raises(ValueError):
        TrainConfig(out=tmp_path, stepz=3)  # a typo is an error, not a silent default
    assert int_list("0-2,7", "--x") == [0, 1, 2, 7]
    with pytest.raises(PatchflowInputError, match="not a list"):
        int_list("a-b", "--x")


def test_pretraining_only_and_the_shared_supervised_loop(tmp_path):
    out = tmp_path / "pre"
    cfg = TrainConfig(out=out, steps=0, pretrain_steps=2, crop="32x48", pretrain_pixels=32, pretrain_sources=2,
                      pretrain_val_every=1, **TINY)
    outcome = train(cfg)
    assert outcome.weights is None and outcome.pretrain_weights == out / "pretrain_weights.pt"
    log = [json.loads(x) for x in (out / "pretrain_log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in log] == [1, 2]
    assert all(x["source"].startswith("synthetic") and x["step_s"] >= 0 and "candidate_ce" in x for x in log)
    assert torch.load(out / "pretrain_checkpoint.pt", weights_only=True)["step"] == 2
    # the same loop adapt runs: resumed from the checkpoint, stopped by its rule after 1 step
    run = start_supervised(out / "pretrain_checkpoint.pt", lambda: pytest.fail("not resumed"),
                           restart=False, extra={})
    assert run.resumed and run.step == 2
    from patchflow.service.learning.datasets import SyntheticPretrainSource
    from patchflow.pipeline.pretrain import random_crop
    import numpy as np

    src = SyntheticPretrainSource([0], 32, 48, 2)
    seen = []
    supervised_loop(run, lambda step: (random_crop(src.sample(step, 0), 32, 48, np.random.default_rng(step)), {}),
                    log_path=tmp_path / "loop.jsonl", stop=lambda step, s: step >= 3, checkpoint_every=100,
                    on_step=lambda parts, fields: seen.append(run.step))
    assert seen == [3] and run.extra["wall_s"] > 0
    assert [json.loads(x)["step"] for x in (tmp_path / "loop.jsonl").read_text().splitlines()] == [3]
    assert torch.load(out / "pretrain_checkpoint.pt", weights_only=True)["step"] == 3  # saved at the end
