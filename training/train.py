"""Behaviour cloning: train a pilot architecture on driving logs, in-process or via `mac-train`.

`train(TrainConfig(...)) -> TrainResult` does the whole job:

1. scan the tubs (`training.dataset`), cut T-frame sequences, split them 80/20 by
   contiguous blocks of frames (`training.split`);
2. decode the frames through the runtime's own preprocessing (memory rule in
   `training.dataset`);
3. train with MSE on (steering, throttle) and the optimiser of the architecture's origin
   (DonkeyCar: RMSprop for the RNNs, Adam for the 3D CNNs; docs/training.md) unless overridden;
   stop early when the validation loss has not improved by `min_delta` for `patience`
   epochs and keep the best epoch's weights (DonkeyCar's defaults);
4. write the checkpoint (with its contract draft and training info) and the training
   curves as PNG and CSV, each to a temporary file renamed into place at the end, so an
   error or Ctrl-C leaves no half-written output.

Deterministic for a given seed on a given machine and thread count: the model's
initialisation, dropout and the shuffling all draw from seeded generators, the DataLoader
runs in-process (num_workers=0), and torch's deterministic algorithms are requested.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from mac_runtime.atomic import atomic_path
from mac_runtime.contract import CHANNEL_SETS, InputSpec, ModelContract
from mac_runtime.errors import UserError
from mac_runtime.tub_files import warn_on_stderr
from training.architectures import arch_info, build_model, model_kwargs
from training.checkpoint import contract_draft, save_checkpoint
from training.curves import EpochRecord, write_curves_csv, write_curves_png
from training.dataset import FrameIndex, FrameStore, WindowDataset, keep_batch, scan_tubs
from training.resume import FitState, load_fit_state, resume_key, save_fit_state
from training.split import Split, temporal_split
from training.train_config import (
    DEFAULT_LEARNING_RATE,
    TrainConfig,
    check_config,
    config_to_dict,
    default_threads,
    output_paths,
)

TRAINING_INFO_FORMAT = 1


@dataclass(frozen=True)
class TrainResult:
    checkpoint: Path
    plot: Path
    curves_csv: Path
    arch: str
    arch_kwargs: dict[str, Any]
    history: tuple[EpochRecord, ...]  # epoch 0 first
    best_epoch: int
    best_val_loss: float
    initial_val_loss: float
    baseline_val_loss: float  # MSE of always predicting the training targets' mean
    stopped_early: bool
    train_sequences: int
    val_sequences: int
    dropped_sequences: int
    samples_per_s: float  # mean over the trained epochs
    seconds: float  # the whole call
    training_info: dict[str, Any]
    resumed_epochs: int = 0  # of the epochs in `history`, those an earlier call trained

    @property
    def earlier_seconds(self) -> float:
        """Time the earlier calls spent in the epochs they trained (resumed here)."""
        return sum(record.seconds for record in self.history[1 : self.resumed_epochs + 1])

    @property
    def train_losses(self) -> list[float]:
        return [record.train_loss for record in self.history[1:]]

    @property
    def val_losses(self) -> list[float]:
        """Validation loss per epoch, epoch 0 (untrained) first."""
        return [record.val_loss for record in self.history]


def make_optimiser(name: str, parameters: Any, lr: float) -> torch.optim.Optimizer:
    # Keras defaults, as DonkeyCar trains with them (keras.optimizers): RMSprop rho 0.9,
    # epsilon 1e-7; Adam betas (0.9, 0.999), epsilon 1e-7.
    if name == "rmsprop":
        return torch.optim.RMSprop(parameters, lr=lr, alpha=0.9, eps=1e-7)
    return torch.optim.Adam(parameters, lr=lr, betas=(0.9, 0.999), eps=1e-7)


def evaluate(model: nn.Module, loader: DataLoader, device: torch.device) -> float:
    """Mean squared error over every (steering, throttle) value, eval mode."""
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for inputs, targets in loader:
            outputs = model(inputs.to(device))
            total += float(((outputs - targets.to(device)) ** 2).sum())
            count += targets.numel()
    return total / max(count, 1)


def write_outputs(writers: dict[Path, Callable[[Path], Any]]) -> None:
    """Call each writer with a temporary path beside its output, then rename every one into
    place; on any failure no output is left, half-written or otherwise."""
    try:
        with contextlib.ExitStack() as stack:
            for path, write in writers.items():
                write(stack.enter_context(atomic_path(path, suffix=path.suffix)))
    except OSError as error:
        raise UserError(f"cannot write training outputs ({error})") from None


def _split_or_error(
    index: FrameIndex, config: TrainConfig, seq_len: int
) -> tuple[np.ndarray, Split]:
    starts = index.sequence_starts(seq_len)
    if len(starts) == 0:
        raise UserError(
            f"{', '.join(str(p) for p in index.tub_paths)}: no run of {seq_len} consecutive "
            "records (deleted records and session changes break runs); record more or "
            "lower --seq-len"
        )
    split = temporal_split(
        index.frame_count, starts, seq_len, config.val_split, config.val_block_frames, config.seed
    )
    if len(split.train) == 0 or len(split.validation) == 0:
        raise UserError(
            f"{', '.join(str(p) for p in index.tub_paths)}: {index.frame_count} frames are too "
            f"few for a {config.val_split:.0%} validation split of {seq_len}-frame sequences; "
            "record more"
        )
    return starts, split


@contextlib.contextmanager
def torch_settings(threads: int) -> Iterator[None]:
    """Run the block with `threads` torch threads and deterministic algorithms requested;
    restore both afterwards, whatever happens in the block."""
    previous_threads = torch.get_num_threads()
    previous_deterministic = torch.are_deterministic_algorithms_enabled()
    previous_warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.set_num_threads(previous_threads)
        torch.use_deterministic_algorithms(previous_deterministic, warn_only=previous_warn_only)


@dataclass(frozen=True)
class FitOutcome:
    history: tuple[EpochRecord, ...]  # epoch 0 first
    best_epoch: int
    best_val_loss: float
    stopped_early: bool
    resumed_epochs: int = 0  # epochs trained by an earlier call (restored from the resume file)


def fit(
    model: nn.Module,
    optimiser: torch.optim.Optimizer,
    train_loader: DataLoader,
    val_loader: DataLoader,
    device: torch.device,
    config: TrainConfig,
    resume_key: dict[str, Any] | None = None,
) -> FitOutcome:
    """The epoch loop: train, validate, keep the best epoch's weights, stop early. Leaves
    `model` holding the best weights, in eval mode. With `config.resume_file`, the state
    after every epoch is saved there and a saved state with the same `resume_key` is
    continued (`training.resume`)."""
    loss_function = nn.MSELoss()
    # CPU only: on another device dropout draws from a generator the file does not hold.
    resume_file = None
    if config.resume_file is not None and device.type == "cpu":
        resume_file = Path(config.resume_file)
    shuffle = getattr(train_loader, "generator", None)
    state = None
    if resume_file is not None:
        state, problem = load_fit_state(resume_file, resume_key or {}, model, optimiser, shuffle)
        if problem is not None:
            warn_on_stderr(f"warning: {problem}")
    if state is None:
        initial = evaluate(model, val_loader, device)
        # As Keras's EarlyStopping/ModelCheckpoint: the best of the trained epochs (the
        # first always counts as an improvement); epoch 0 is only the reference point.
        state = FitState(0, [EpochRecord(0, math.nan, initial, 0.0, 0.0)])
        state.best_state = _copy_state(model)
    resumed_epochs = state.epoch
    stopped_early = False
    if state.waited >= config.patience and state.epoch:  # it had stopped early already
        stopped_early = state.epoch < config.epochs
    epochs_bar = tqdm(
        range(state.epoch + 1, config.epochs + 1) if not stopped_early else range(0),
        desc=f"{config.arch}",
        unit="epoch",
        initial=state.epoch,
        total=config.epochs,
        disable=not config.progress,
    )
    for epoch in epochs_bar:
        model.train()
        total, count = 0.0, 0
        epoch_began = time.perf_counter()
        batches = tqdm(
            train_loader,
            desc=f"epoch {epoch}",
            unit="batch",
            leave=False,
            disable=not config.progress,
        )
        for inputs, targets in batches:
            inputs, targets = inputs.to(device), targets.to(device)
            optimiser.zero_grad(set_to_none=True)
            loss = loss_function(model(inputs), targets)
            loss.backward()
            optimiser.step()
            total += loss.item() * len(targets)
            count += len(targets)
            batches.set_postfix(loss=f"{total / count:.4g}")
        seconds = time.perf_counter() - epoch_began
        train_loss = total / max(count, 1)
        if not math.isfinite(train_loss):
            raise UserError(
                f"{config.arch}: training loss became {train_loss} at epoch {epoch}; lower --lr"
            )
        val_loss = evaluate(model, val_loader, device)
        state.epoch = epoch
        state.history.append(
            EpochRecord(epoch, train_loss, val_loss, seconds, count / max(seconds, 1e-9))
        )
        if val_loss < state.best_val - config.min_delta:
            state.best_val, state.best_epoch = val_loss, epoch
            state.best_state, state.waited = _copy_state(model), 0
        else:
            state.waited += 1
        epochs_bar.set_postfix(
            train=f"{train_loss:.4g}", val=f"{val_loss:.4g}", best=state.best_epoch
        )
        if resume_file is not None:
            save_fit_state(resume_file, resume_key or {}, state, model, optimiser, shuffle)
        if state.waited >= config.patience:
            stopped_early = epoch < config.epochs
            break
    epochs_bar.close()
    model.load_state_dict(state.best_state)
    model.eval()
    return FitOutcome(
        tuple(state.history), state.best_epoch, state.best_val, stopped_early, resumed_epochs
    )


@dataclass(frozen=True)
class PreparedData:
    """The tubs scanned and split, the frames decoded, the two window datasets."""

    index: FrameIndex
    split: Split
    train_starts: np.ndarray
    val_starts: np.ndarray
    store: FrameStore
    train_set: WindowDataset
    val_set: WindowDataset

    @property
    def baseline_val_loss(self) -> float:
        """MSE of always predicting the training targets' mean."""
        mean = self.train_set.targets.mean(axis=0)
        return float(((self.val_set.targets - mean) ** 2).mean())


def prepare_data(config: TrainConfig, spec: InputSpec, seq_len: int, layout: str) -> PreparedData:
    tubs = [config.data] if isinstance(config.data, (str, Path)) else list(config.data)
    index = scan_tubs(tubs, need_depth=spec.uses_depth)
    starts, split = _split_or_error(index, config, seq_len)
    train_starts, val_starts = starts[split.train], starts[split.validation]
    used = np.concatenate([train_starts, val_starts])
    needed = (used[:, None] + np.arange(seq_len)[None, :]).ravel()
    store = FrameStore(index, spec, needed, config.cache_bytes, config.progress)
    return PreparedData(
        index,
        split,
        train_starts,
        val_starts,
        store,
        WindowDataset(store, train_starts, seq_len, layout),
        WindowDataset(store, val_starts, seq_len, layout),
    )


def make_loaders(data: PreparedData, config: TrainConfig) -> tuple[DataLoader, DataLoader]:
    shuffle = torch.Generator().manual_seed(config.seed)
    # drop_last when a tail batch of 1 would break BatchNorm's training statistics
    size = len(data.train_set)
    drop_last = size % config.batch_size == 1 and size > 1
    train_loader = DataLoader(
        data.train_set,
        batch_size=config.batch_size,
        shuffle=True,
        generator=shuffle,
        num_workers=0,
        collate_fn=keep_batch,
        drop_last=drop_last,
    )
    val_loader = DataLoader(
        data.val_set,
        batch_size=config.batch_size,
        shuffle=False,
        num_workers=0,
        collate_fn=keep_batch,
    )
    return train_loader, val_loader


def training_metadata(
    config: TrainConfig,
    data: PreparedData,
    outcome: FitOutcome,
    *,
    seq_len: int,
    optimiser_name: str,
    learning_rate: float,
    threads: int,
) -> dict[str, Any]:
    """The training info stored in the checkpoint: data, split, settings, curves, versions.
    Plain JSON types only, as the checkpoint loads with weights_only=True."""
    history = outcome.history
    trained = history[1:]
    index, split = data.index, data.split
    document = {
        "format": TRAINING_INFO_FORMAT,
        "dataset_id": "+".join(summary.dataset_id for summary in index.summaries),
        "datasets": [summary.to_dict() for summary in index.summaries],
        "frames": index.frame_count,
        "sequences": {
            "train": len(data.train_starts),
            "validation": len(data.val_starts),
            "dropped_at_block_edges": split.dropped,
        },
        "split": {
            "val_fraction": config.val_split,
            "block_frames": split.block_frames,
            "validation_blocks": [list(block) for block in split.validation_blocks],
        },
        "seq_len": seq_len,
        "channels": config.channels,
        "height": config.height,
        "width": config.width,
        "optimiser": optimiser_name,
        "learning_rate": learning_rate,
        "batch_size": config.batch_size,
        "epochs_requested": config.epochs,
        "epochs_run": len(trained),
        "best_epoch": outcome.best_epoch,
        "stopped_early": outcome.stopped_early,
        "patience": config.patience,
        "min_delta": config.min_delta,
        "loss": "mse",
        "train_losses": [record.train_loss for record in trained],
        "val_losses": [record.val_loss for record in history],
        "initial_val_loss": history[0].val_loss,
        "best_val_loss": outcome.best_val_loss,
        "baseline_val_loss": data.baseline_val_loss,
        "samples_per_s": _mean_samples_per_s(outcome),
        "epoch_seconds": [record.seconds for record in trained],
        "seed": config.seed,
        "threads": threads,
        "device": str(config.device),
        "frames_preloaded": data.store.preloaded,
        "torch_version": torch.__version__,
        "config": config_to_dict(config),
        "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    # Round trip through JSON: tuples and numpy scalars become the plain types
    # torch.load(weights_only=True) accepts.
    return json.loads(json.dumps(document))


def _mean_samples_per_s(outcome: FitOutcome) -> float:
    return float(np.mean([record.samples_per_s for record in outcome.history[1:]]))


def resolve_model(config: TrainConfig) -> tuple[Any, dict, int, dict, InputSpec]:
    """What the config asks for, checked: the architecture's info, its full kwargs, the
    window length, the contract draft and the input it describes."""
    info = arch_info(config.arch)
    kwargs = model_kwargs(
        config.arch,
        **{
            **config.hyper,
            "seq_len": config.seq_len,
            "channels": len(CHANNEL_SETS[config.channels]),
            "height": config.height,
            "width": config.width,
        },
    )
    contract = contract_draft(config.arch, kwargs, config.channels, tuple(config.depth_clip_m))
    return info, kwargs, int(kwargs["seq_len"]), contract, ModelContract.from_dict(contract).input


def train(config: TrainConfig) -> TrainResult:
    """Train one pilot; see the module docstring. Raises UserError on bad input."""
    began = time.perf_counter()
    check_config(config)
    out, plot, curves_csv = output_paths(config)
    info, kwargs, seq_len, contract, spec = resolve_model(config)
    threads = config.threads or default_threads()
    optimiser_name = config.optimiser or info.optimiser
    learning_rate = config.lr if config.lr is not None else DEFAULT_LEARNING_RATE

    with torch_settings(threads):
        data = prepare_data(config, spec, seq_len, info.layout)
        device = torch.device(config.device)
        torch.manual_seed(config.seed)
        model = build_model(config.arch, **kwargs).to(device)
        optimiser = make_optimiser(optimiser_name, model.parameters(), learning_rate)
        train_loader, val_loader = make_loaders(data, config)
        key = resume_key(
            config,
            kwargs,
            [summary.sha256 for summary in data.index.summaries],
            (len(data.train_starts), len(data.val_starts)),
            optimiser_name,
            learning_rate,
            threads,
        )
        outcome = fit(model, optimiser, train_loader, val_loader, device, config, key)

    training_info = training_metadata(
        config,
        data,
        outcome,
        seq_len=seq_len,
        optimiser_name=optimiser_name,
        learning_rate=learning_rate,
        threads=threads,
    )
    model.cpu()
    write_outputs(
        {
            out: lambda target: save_checkpoint(
                target, model, config.arch, kwargs, contract, training_info
            ),
            curves_csv: lambda target: write_curves_csv(target, outcome.history),
            plot: lambda target: write_curves_png(
                target,
                outcome.history,
                outcome.best_epoch,
                data.baseline_val_loss,
                f"{config.arch} on {training_info['dataset_id']}",
            ),
        }
    )
    if config.resume_file is not None:
        Path(config.resume_file).unlink(missing_ok=True)  # the checkpoint holds it all now
    return TrainResult(
        checkpoint=out,
        plot=plot,
        curves_csv=curves_csv,
        arch=config.arch,
        arch_kwargs=kwargs,
        history=outcome.history,
        best_epoch=outcome.best_epoch,
        best_val_loss=outcome.best_val_loss,
        initial_val_loss=outcome.history[0].val_loss,
        baseline_val_loss=data.baseline_val_loss,
        stopped_early=outcome.stopped_early,
        train_sequences=len(data.train_starts),
        val_sequences=len(data.val_starts),
        dropped_sequences=data.split.dropped,
        samples_per_s=_mean_samples_per_s(outcome),
        seconds=time.perf_counter() - began,
        training_info=training_info,
        resumed_epochs=outcome.resumed_epochs,
    )


def _copy_state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {name: tensor.detach().clone() for name, tensor in model.state_dict().items()}
