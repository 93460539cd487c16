"""Training that survives an interruption: the state after every finished epoch in one file
(`TrainConfig.resume_file`), picked up by a training started again with the same settings.

The file holds what the next epoch depends on: the weights and the optimiser's moments,
the best epoch so far and its weights, the early-stopping count, the history, and both
random streams (the shuffling generator of the training loader and torch's global one,
which dropout draws from). Restored, the epochs that follow are those an uninterrupted
run would have trained, bit for bit at the same thread count (tests/test_train_resume.py).

The file is read with `torch.load(weights_only=True)` (torch >= 2.6, whose restricted
unpickler has no known way to run code), and every field is checked (types, ranges, the
network's tensor names, shapes and dtypes, the optimiser's parameters, the generators'
state sizes) before anything is restored. One written for other settings (`key`: the
architecture, the data's content, split, preprocessing and hyper-parameters), one that
does not fit, or one that cannot be read is set aside and the training starts from its
first epoch. CPU training only: on another device dropout draws from a generator the
file does not hold, so there the file is not used.
"""

from __future__ import annotations

import json
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mac_runtime.atomic import atomic_file
from training.curves import EpochRecord
from training.train_config import TrainConfig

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


def resume_key(
    config: TrainConfig,
    kwargs: dict[str, Any],
    tub_hashes: list[str],
    sequences: tuple[int, int],
    optimiser_name: str,
    learning_rate: float,
    threads: int,
) -> dict[str, Any]:
    """What a saved state must have been trained with to be continued: the network, the
    data's content and split, the preprocessing and every hyper-parameter (plain types
    only, as they read back from the file)."""
    return {
        "arch": config.arch,
        "kwargs": json.loads(json.dumps(kwargs)),
        "data": list(tub_hashes),
        "depth_clip_m": [float(value) for value in config.depth_clip_m],
        "val_split": config.val_split,
        "val_block_frames": config.val_block_frames,
        "device": config.device,
        "train_sequences": sequences[0],
        "val_sequences": sequences[1],
        "seed": config.seed,
        "optimiser": optimiser_name,
        "learning_rate": learning_rate,
        "batch_size": config.batch_size,
        "epochs": config.epochs,
        "patience": config.patience,
        "min_delta": config.min_delta,
        "threads": threads,
    }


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


def _plain(value: Any) -> bool:
    """JSON-like: what a key may hold (a tensor there would make `==` raise)."""
    if value is None or isinstance(value, (str, int, float, bool)):
        return True
    if isinstance(value, (list, tuple)):
        return all(_plain(item) for item in value)
    if isinstance(value, dict):
        return all(isinstance(name, str) and _plain(item) for name, item in value.items())
    return False


def _check_tensors(found: Any, expected: dict[str, torch.Tensor], what: str) -> None:
    if not isinstance(found, dict) or found.keys() != expected.keys():
        raise ValueError(f"{what}: other tensors than the network's")
    for name, tensor in expected.items():
        value = found[name]
        if not isinstance(value, torch.Tensor) or value.shape != tensor.shape:
            raise ValueError(f"{what}: {name} has another shape")
        if value.dtype != tensor.dtype:
            raise ValueError(f"{what}: {name} has another dtype")


def _check_optimiser(found: Any, optimiser: torch.optim.Optimizer) -> None:
    if not isinstance(found, dict) or not isinstance(found.get("state"), dict):
        raise ValueError("optimiser: not an optimiser state")
    groups = found.get("param_groups")
    parameters = [p for group in optimiser.param_groups for p in group["params"]]
    if not isinstance(groups, list) or len(groups) != len(optimiser.param_groups):
        raise ValueError("optimiser: other parameter groups")
    indices = [index for group in groups for index in group.get("params", [])]
    if indices != list(range(len(parameters))):
        raise ValueError("optimiser: other parameters")
    for index, state in found["state"].items():
        if not isinstance(index, int) or not 0 <= index < len(parameters):
            raise ValueError("optimiser: state of an unknown parameter")
        if not isinstance(state, dict):
            raise ValueError("optimiser: state is not a mapping")
        for name, value in state.items():
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"optimiser: {name} is not a tensor")
            if value.ndim and value.shape != parameters[index].shape:
                raise ValueError(f"optimiser: {name} of parameter {index} has another shape")


def _check_rng(found: Any, expected: torch.Tensor, what: str) -> None:
    if (
        not isinstance(found, torch.Tensor)
        or found.dtype != torch.uint8
        or found.shape != expected.shape
    ):
        raise ValueError(f"{what}: not a random generator state")


def _check(
    document: dict[str, Any],
    model: nn.Module,
    optimiser: torch.optim.Optimizer,
    shuffle: torch.Generator | None,
    epochs: int,
) -> FitState:
    """Everything the file holds, checked before anything is restored; raises ValueError."""
    epoch, waited, best_epoch = document["epoch"], document["waited"], document["best_epoch"]
    for name, value in (("epoch", epoch), ("waited", waited), ("best_epoch", best_epoch)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} is not an integer")
    if not 0 <= epoch <= epochs or not 0 <= waited <= epoch or not 0 <= best_epoch <= epoch:
        raise ValueError(f"epoch {epoch}, waited {waited}, best {best_epoch} out of range")
    history = document["history"]
    if not isinstance(history, list) or len(history) != epoch + 1:
        raise ValueError("the history does not match the epoch")
    records = []
    for row in history:
        if not isinstance(row, list) or len(row) != 5:
            raise ValueError("a history row is not 5 numbers")
        records.append(EpochRecord(int(row[0]), *(float(value) for value in row[1:])))
    best_val = float(document["best_val"])
    if epoch and not math.isfinite(best_val):
        raise ValueError(f"best validation loss {best_val}")
    expected = model.state_dict()
    _check_tensors(document["model"], expected, "model")
    _check_tensors(document["best_state"], expected, "best weights")
    _check_optimiser(document["optimiser"], optimiser)
    _check_rng(document["torch_rng"], torch.get_rng_state(), "torch_rng")
    if shuffle is not None:
        _check_rng(document["shuffle"], shuffle.get_state(), "shuffle")
    return FitState(epoch, records, best_val, best_epoch, dict(document["best_state"]), waited)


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
        with warnings.catch_warnings():  # a hostile file's pickle protocol: its own message
            warnings.simplefilter("ignore", UserWarning)
            document = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unreadable file: start over
        return None, f"{path}: unreadable ({type(error).__name__}); starting from epoch 1"
    if not isinstance(document, dict) or document.get("format") != RESUME_FORMAT:
        return None, f"{path}: not a resume file of this version; starting from epoch 1"
    saved_key = document.get("key")
    if not _plain(saved_key) or saved_key != key:
        return None, f"{path}: written for other settings; starting from epoch 1"
    try:
        state = _check(document, model, optimiser, shuffle, int(key.get("epochs", 0)))
    except (KeyError, TypeError, ValueError) as error:
        return None, f"{path}: does not fit this training ({error}); starting from epoch 1"
    model.load_state_dict(document["model"])
    optimiser.load_state_dict(document["optimiser"])
    if shuffle is not None:
        shuffle.set_state(document["shuffle"])
    torch.set_rng_state(document["torch_rng"])
    return state, None
