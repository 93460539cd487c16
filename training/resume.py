"""Training that survives an interruption: the state after every finished epoch in one file
(`TrainConfig.resume_file`), picked up by a training started again with the same settings.

The file holds what the next epoch depends on: the weights and the optimiser's moments,
the best epoch so far and its weights, the early-stopping count, the history, and both
random streams (the shuffling generator of the training loader and torch's global one,
which dropout draws from). Restored, the epochs that follow are those an uninterrupted
run would have trained, bit for bit at the same thread count (tests/test_train_resume.py).

The file is read with `torch.load(weights_only=True)`, so it never runs code. One written
for other settings (`key`: the architecture, data, split and hyper-parameters), or one
that cannot be read (a crash while it was written is ruled out by the atomic write, a
damaged disk is not), is set aside and the training starts from its first epoch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mac_runtime.atomic import atomic_file
from training.curves import EpochRecord

RESUME_FORMAT = 1


@dataclass
class FitState:
    """Where the epoch loop stands after `epoch` epochs (0: none trained yet)."""

    epoch: int
    history: list[EpochRecord]
    best_val: float = math.inf
    best_epoch: int = 0
    best_state: dict[str, torch.Tensor] = field(default_factory=dict)
    waited: int = 0


def save_fit_state(
    path: Path,
    key: dict[str, Any],
    state: FitState,
    model: nn.Module,
    optimiser: torch.optim.Optimizer,
    shuffle: torch.Generator | None,
) -> None:
    """Write the state after an epoch (atomically: the previous file stays until then)."""
    document = {
        "format": RESUME_FORMAT,
        "key": key,
        "epoch": state.epoch,
        "history": [
            [record.epoch, record.train_loss, record.val_loss, record.seconds, record.samples_per_s]
            for record in state.history
        ],
        "best_val": state.best_val,
        "best_epoch": state.best_epoch,
        "best_state": state.best_state,
        "waited": state.waited,
        "model": model.state_dict(),
        "optimiser": optimiser.state_dict(),
        "shuffle": None if shuffle is None else shuffle.get_state(),
        "torch_rng": torch.get_rng_state(),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, "wb") as stream:
        torch.save(document, stream)


def load_fit_state(
    path: Path,
    key: dict[str, Any],
    model: nn.Module,
    optimiser: torch.optim.Optimizer,
    shuffle: torch.Generator | None,
) -> tuple[FitState | None, str | None]:
    """The saved state restored into `model`, `optimiser` and the random streams, or
    (None, why not) when there is none to use (then nothing was changed)."""
    if not path.is_file():
        return None, None
    try:
        document = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unreadable file: start over
        return None, f"{path}: unreadable ({type(error).__name__}); starting from epoch 1"
    if not isinstance(document, dict) or document.get("format") != RESUME_FORMAT:
        return None, f"{path}: not a resume file of this version; starting from epoch 1"
    if document.get("key") != key:
        return None, f"{path}: written for other settings; starting from epoch 1"
    try:
        history = [EpochRecord(int(row[0]), *map(float, row[1:])) for row in document["history"]]
        state = FitState(
            epoch=int(document["epoch"]),
            history=history,
            best_val=float(document["best_val"]),
            best_epoch=int(document["best_epoch"]),
            best_state=dict(document["best_state"]),
            waited=int(document["waited"]),
        )
        previous_model = {name: value.clone() for name, value in model.state_dict().items()}
        model.load_state_dict(document["model"])
        try:
            optimiser.load_state_dict(document["optimiser"])
        except Exception:
            model.load_state_dict(previous_model)
            raise
    except Exception as error:  # noqa: BLE001 - a file that does not fit this network
        return None, f"{path}: does not fit this training ({error}); starting from epoch 1"
    if shuffle is not None and document["shuffle"] is not None:
        shuffle.set_state(document["shuffle"])
    torch.set_rng_state(document["torch_rng"])
    return state, None
