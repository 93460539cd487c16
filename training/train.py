"""Behaviour cloning: train a pilot architecture on driving logs, in-process or via `mac-train`.

`train(TrainConfig(...)) -> TrainResult` does the whole job:

1. scan the tubs (`training.dataset`), cut T-frame sequences, split them 80/20 by
   contiguous blocks of frames (`training.split`);
2. decode the frames through the runtime's own preprocessing (memory rule in
   `training.dataset`);
3. train with MSE on (steering, throttle) and the optimiser of the architecture's origin
   (DonkeyCar: RMSprop for the RNNs, Adam for the 3D CNNs; REFERENCE.md) unless overridden;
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

import csv
import io
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader
from tqdm import tqdm

from mac_runtime.contract import ModelContract
from mac_runtime.errors import UserError
from training.architectures import arch_info, build_model, model_kwargs
from training.checkpoint import contract_draft, save_checkpoint
from training.dataset import FrameIndex, FrameStore, WindowDataset, keep_batch, scan_tubs
from training.split import Split, temporal_split

# DonkeyCar's training defaults (autorope/donkeycar, donkeycar/templates/cfg_complete.py):
# BATCH_SIZE = 128, TRAIN_TEST_SPLIT = 0.8, MAX_EPOCHS = 100, EARLY_STOP_PATIENCE = 5,
# MIN_DELTA = .0005, LEARNING_RATE = 0.001.
DEFAULT_BATCH_SIZE = 128
DEFAULT_VAL_SPLIT = 0.2
DEFAULT_EPOCHS = 100
DEFAULT_PATIENCE = 5
DEFAULT_MIN_DELTA = 0.0005
DEFAULT_LEARNING_RATE = 1e-3
OPTIMISERS = ("adam", "rmsprop")
TRAINING_INFO_FORMAT = 1
CSV_COLUMNS = ("epoch", "train_loss", "val_loss", "seconds", "samples_per_s")


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs. Paths may be str or Path."""

    data: Sequence[str | Path]
    arch: str
    out: str | Path = "model.pt"
    seq_len: int | None = None  # None: the architecture's default
    channels: str = "rgbd"  # "rgbd" or "rgb"
    height: int = 120
    width: int = 160
    depth_clip_m: tuple[float, float] = (0.0, 10.0)
    hyper: dict[str, Any] = field(default_factory=dict)  # architecture hyper-parameters
    epochs: int = DEFAULT_EPOCHS
    batch_size: int = DEFAULT_BATCH_SIZE
    lr: float | None = None  # None: DEFAULT_LEARNING_RATE
    optimiser: str | None = None  # None: the architecture's origin (arch_info)
    val_split: float = DEFAULT_VAL_SPLIT
    val_block_frames: int | None = None  # None: training.split.auto_block_frames
    patience: int = DEFAULT_PATIENCE
    min_delta: float = DEFAULT_MIN_DELTA
    seed: int = 0
    plot: str | Path | None = None  # None: beside `out`, "<stem>_curves.png"
    curves_csv: str | Path | None = None  # None: the plot path with suffix .csv
    threads: int | None = None  # None: every CPU this process may run on
    cache_bytes: int | None = None  # None: training.dataset.default_cache_bytes()
    device: str = "cpu"
    progress: bool = True


@dataclass(frozen=True)
class EpochRecord:
    epoch: int  # 0 = before training (validation only)
    train_loss: float  # mean MSE over the epoch's batches, train mode; NaN for epoch 0
    val_loss: float  # MSE on the validation sequences, eval mode
    seconds: float  # training time of the epoch (no validation)
    samples_per_s: float  # training windows per second (decode, forward, backward, step)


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

    @property
    def train_losses(self) -> list[float]:
        return [record.train_loss for record in self.history[1:]]

    @property
    def val_losses(self) -> list[float]:
        """Validation loss per epoch, epoch 0 (untrained) first."""
        return [record.val_loss for record in self.history]


def default_threads() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def output_paths(config: TrainConfig) -> tuple[Path, Path, Path]:
    out = Path(config.out)
    plot = Path(config.plot) if config.plot is not None else out.with_name(f"{out.stem}_curves.png")
    curves_csv = (
        Path(config.curves_csv) if config.curves_csv is not None else plot.with_suffix(".csv")
    )
    return out, plot, curves_csv


def _check_config(config: TrainConfig) -> None:
    """Bad values -> UserError naming the setting, before any work is done."""
    arch_info(config.arch)  # unknown architecture -> UserError listing the names
    if config.channels not in ("rgbd", "rgb"):
        raise UserError(f"channels {config.channels!r}: use rgbd or rgb")
    checks = (
        ("epochs", config.epochs, config.epochs >= 1),
        ("batch size", config.batch_size, config.batch_size >= 1),
        ("patience", config.patience, config.patience >= 1),
        ("val split", config.val_split, 0.0 < config.val_split < 1.0),
        ("min delta", config.min_delta, config.min_delta >= 0.0),
        ("seq len", config.seq_len, config.seq_len is None or config.seq_len >= 1),
        ("threads", config.threads, config.threads is None or config.threads >= 1),
        (
            "learning rate",
            config.lr,
            config.lr is None or (config.lr > 0 and math.isfinite(config.lr)),
        ),
    )
    for name, value, ok in checks:
        if not ok:
            raise UserError(f"{name} {value!r} is out of range; see mac-train --help")
    if config.optimiser is not None and config.optimiser not in OPTIMISERS:
        raise UserError(f"optimiser {config.optimiser!r}: use one of {', '.join(OPTIMISERS)}")
    for path in output_paths(config):
        folder = path.parent if str(path.parent) else Path(".")
        if not folder.is_dir():
            raise UserError(f"{path}: folder {folder} does not exist; create it first")
        if not os.access(folder, os.W_OK):
            raise UserError(f"{path}: folder {folder} is not writable")
        if path.is_dir():
            raise UserError(f"{path}: is a folder; give a file name")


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


def _temporary_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.partial{path.suffix}")


def _write_outputs(writers: dict[Path, Any]) -> None:
    """Call each writer(temporary_path), then rename every temporary into place; on any
    failure remove the temporaries, so no output is left half-written."""
    temporaries = {path: _temporary_path(path) for path in writers}
    try:
        for path, write in writers.items():
            write(temporaries[path])
        for path, temporary in temporaries.items():
            os.replace(temporary, path)
    except OSError as error:
        raise UserError(f"cannot write training outputs ({error})") from None
    finally:
        for temporary in temporaries.values():
            temporary.unlink(missing_ok=True)


def write_curves_csv(path: Path, history: Sequence[EpochRecord]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for record in history:
        writer.writerow(
            [
                record.epoch,
                "" if math.isnan(record.train_loss) else f"{record.train_loss:.8g}",
                f"{record.val_loss:.8g}",
                f"{record.seconds:.3f}",
                f"{record.samples_per_s:.2f}" if record.epoch else "",
            ]
        )
    path.write_text(buffer.getvalue())


def write_curves_png(
    path: Path, history: Sequence[EpochRecord], best_epoch: int, baseline: float, title: str
) -> None:
    # A bare Figure renders with Agg and leaves pyplot's global state alone.
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    figure = Figure(figsize=(7, 4.2), dpi=110)
    axes = figure.subplots()
    epochs = [record.epoch for record in history]
    axes.plot(epochs[1:], [r.train_loss for r in history[1:]], "o-", label="training (train mode)")
    axes.plot(epochs, [r.val_loss for r in history], "s-", label="validation")
    axes.axhline(baseline, color="grey", linestyle=":", label="predict the mean")
    axes.axvline(
        best_epoch, color="green", linestyle="--", alpha=0.6, label=f"best (epoch {best_epoch})"
    )
    axes.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes.set_xlabel("epoch (0 = untrained)")
    axes.set_ylabel("MSE (steering, throttle)")
    positive = [
        v for r in history for v in (r.train_loss, r.val_loss) if v > 0 and math.isfinite(v)
    ]
    if positive and max(positive) / min(positive) > 20:
        axes.set_yscale("log")
    axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend()
    figure.tight_layout()
    figure.savefig(path, format="png")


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


def train(config: TrainConfig) -> TrainResult:
    """Train one pilot; see the module docstring. Raises UserError on bad input."""
    began = time.perf_counter()
    _check_config(config)
    out, plot, curves_csv = output_paths(config)
    info = arch_info(config.arch)
    channel_count = 4 if config.channels == "rgbd" else 3
    kwargs = model_kwargs(
        config.arch,
        **{
            **config.hyper,
            "seq_len": config.seq_len,
            "channels": channel_count,
            "height": config.height,
            "width": config.width,
        },
    )
    seq_len = int(kwargs["seq_len"])
    contract = contract_draft(config.arch, kwargs, config.channels, tuple(config.depth_clip_m))
    spec = ModelContract.from_dict(contract).input

    tubs = [config.data] if isinstance(config.data, (str, Path)) else list(config.data)
    index = scan_tubs(tubs, need_depth=spec.uses_depth)
    starts, split = _split_or_error(index, config, seq_len)
    train_starts, val_starts = starts[split.train], starts[split.validation]
    used = np.concatenate([train_starts, val_starts])
    needed = (used[:, None] + np.arange(seq_len)[None, :]).ravel()

    previous_threads = torch.get_num_threads()
    previous_deterministic = torch.are_deterministic_algorithms_enabled()
    previous_warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    threads = config.threads or default_threads()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        store = FrameStore(index, spec, needed, config.cache_bytes, config.progress)
        train_set = WindowDataset(store, train_starts, seq_len, info.layout)
        val_set = WindowDataset(store, val_starts, seq_len, info.layout)
        baseline = float(((val_set.targets - train_set.targets.mean(axis=0)) ** 2).mean())

        device = torch.device(config.device)
        torch.manual_seed(config.seed)
        model = build_model(config.arch, **kwargs).to(device)
        optimiser_name = config.optimiser or info.optimiser
        lr = config.lr if config.lr is not None else DEFAULT_LEARNING_RATE
        optimiser = make_optimiser(optimiser_name, model.parameters(), lr)
        loss_function = nn.MSELoss()
        shuffle = torch.Generator().manual_seed(config.seed)
        # drop_last when a tail batch of 1 would break BatchNorm's training statistics
        drop_last = len(train_set) % config.batch_size == 1 and len(train_set) > 1
        train_loader = DataLoader(
            train_set,
            batch_size=config.batch_size,
            shuffle=True,
            generator=shuffle,
            num_workers=0,
            collate_fn=keep_batch,
            drop_last=drop_last,
        )
        val_loader = DataLoader(
            val_set,
            batch_size=config.batch_size,
            shuffle=False,
            num_workers=0,
            collate_fn=keep_batch,
        )

        initial = evaluate(model, val_loader, device)
        history = [EpochRecord(0, math.nan, initial, 0.0, 0.0)]
        # As Keras's EarlyStopping/ModelCheckpoint: the best of the trained epochs (the first
        # always counts as an improvement); epoch 0 is only the reference point.
        best_val, best_epoch, best_state = math.inf, 0, _copy_state(model)
        waited, stopped_early = 0, False
        epochs_bar = tqdm(
            range(1, config.epochs + 1),
            desc=f"{config.arch}",
            unit="epoch",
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
            history.append(
                EpochRecord(epoch, train_loss, val_loss, seconds, count / max(seconds, 1e-9))
            )
            if val_loss < best_val - config.min_delta:
                best_val, best_epoch, best_state, waited = val_loss, epoch, _copy_state(model), 0
            else:
                waited += 1
            epochs_bar.set_postfix(
                train=f"{train_loss:.4g}", val=f"{val_loss:.4g}", best=best_epoch
            )
            if waited >= config.patience:
                stopped_early = epoch < config.epochs
                break
        epochs_bar.close()
        model.load_state_dict(best_state)
        model.eval()
    finally:
        torch.set_num_threads(previous_threads)
        torch.use_deterministic_algorithms(previous_deterministic, warn_only=previous_warn_only)

    trained = history[1:]
    samples_per_s = float(np.mean([record.samples_per_s for record in trained]))
    training_info = {
        "format": TRAINING_INFO_FORMAT,
        "dataset_id": "+".join(summary.dataset_id for summary in index.summaries),
        "datasets": [summary.to_dict() for summary in index.summaries],
        "frames": index.frame_count,
        "sequences": {
            "train": len(train_starts),
            "validation": len(val_starts),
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
        "learning_rate": lr,
        "batch_size": config.batch_size,
        "epochs_requested": config.epochs,
        "epochs_run": len(trained),
        "best_epoch": best_epoch,
        "stopped_early": stopped_early,
        "patience": config.patience,
        "min_delta": config.min_delta,
        "loss": "mse",
        "train_losses": [record.train_loss for record in trained],
        "val_losses": [record.val_loss for record in history],
        "initial_val_loss": initial,
        "best_val_loss": best_val,
        "baseline_val_loss": baseline,
        "samples_per_s": samples_per_s,
        "epoch_seconds": [record.seconds for record in trained],
        "seed": config.seed,
        "threads": threads,
        "device": str(config.device),
        "frames_preloaded": store.preloaded,
        "torch_version": torch.__version__,
        "config": config_to_dict(config),
        "trained_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    # Round trip through JSON: the checkpoint loads with weights_only=True, which takes
    # plain types only.
    training_info = json.loads(json.dumps(training_info))

    # All three outputs go to temporary files first and are renamed together at the end.
    model.cpu()
    _write_outputs(
        {
            out: lambda target: save_checkpoint(
                target, model, config.arch, kwargs, contract, training_info
            ),
            curves_csv: lambda target: write_curves_csv(target, history),
            plot: lambda target: write_curves_png(
                target,
                history,
                best_epoch,
                baseline,
                f"{config.arch} on {training_info['dataset_id']}",
            ),
        }
    )
    return TrainResult(
        checkpoint=out,
        plot=plot,
        curves_csv=curves_csv,
        arch=config.arch,
        arch_kwargs=kwargs,
        history=tuple(history),
        best_epoch=best_epoch,
        best_val_loss=best_val,
        initial_val_loss=initial,
        baseline_val_loss=baseline,
        stopped_early=stopped_early,
        train_sequences=len(train_starts),
        val_sequences=len(val_starts),
        dropped_sequences=split.dropped,
        samples_per_s=samples_per_s,
        seconds=time.perf_counter() - began,
        training_info=training_info,
    )


def _copy_state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {name: tensor.detach().clone() for name, tensor in model.state_dict().items()}


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """The config as plain JSON types (for logs and experiment records)."""
    document = asdict(config)
    for key, value in document.items():
        if isinstance(value, Path):
            document[key] = str(value)
    data = [config.data] if isinstance(config.data, (str, Path)) else config.data
    document["data"] = [str(path) for path in data]
    return document
