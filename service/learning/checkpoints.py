"""Training checkpoints on disk: written atomically (a crash mid-write never leaves a torn file),
and the supervised pre-training checkpoint that `patchflow train --pretrain-steps` and
`patchflow adapt` both resume from."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from patchflow.pipeline.networks import PatchflowModel
from patchflow.pipeline.pretrain import PretrainOptions


def atomic_torch_save(obj: Any, path: Path) -> None:
    """torch.save into `path.tmp`, then rename over `path`."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, str(tmp))
    os.replace(tmp, path)


def save_pretrain_checkpoint(path: Path, model: PatchflowModel, optimizer: torch.optim.Optimizer, step: int,
                             options: PretrainOptions, extra: dict) -> None:
    """Model config and weights (on CPU), Adam state, step, options and `extra` (history, wall time)."""
    atomic_torch_save({"config": dict(model.config),
                       "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                       "optimizer": optimizer.state_dict(), "step": int(step),
                       "options": options.model_dump(mode="json"), "extra": extra}, path)


def load_pretrain_checkpoint(path: Path, device: Any = "cpu", extra_default: dict | None = None
                             ) -> tuple[PretrainOptions, PatchflowModel, torch.optim.Adam, int, dict]:
    """(options, model on `device`, Adam with its state, step, extra) of a `save_pretrain_checkpoint` file."""
    state = torch.load(str(path), map_location="cpu", weights_only=True)
    options = PretrainOptions(**state["options"])
    model = PatchflowModel(**state["config"]).to(device)
    model.load_state_dict(state["state_dict"])
    optimizer = torch.optim.Adam(model.parameters(), lr=options.learning_rate)
    optimizer.load_state_dict(state["optimizer"])
    extra = dict(state.get("extra") or (extra_default or {}))
    return options, model, optimizer, int(state["step"]), extra
