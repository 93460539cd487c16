"""The settings of one training run (`TrainConfig`), their defaults and their checks."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mac_runtime.contract import CHANNEL_SETS
from mac_runtime.errors import UserError
from training.architectures import arch_info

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
    # The training state after every epoch (training.resume); a training with the same
    # settings continues from it. Removed once the checkpoint is written.
    resume_file: str | Path | None = None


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


def check_config(config: TrainConfig) -> None:
    """Bad values -> UserError naming the setting, before any work is done."""
    arch_info(config.arch)  # unknown architecture -> UserError listing the names
    if config.channels not in CHANNEL_SETS:
        raise UserError(f"channels {config.channels!r}: use {' or '.join(CHANNEL_SETS)}")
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


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """The config as plain JSON types (for logs and experiment records)."""
    document = asdict(config)
    for key, value in document.items():
        if isinstance(value, Path):
            document[key] = str(value)
    data = [config.data] if isinstance(config.data, (str, Path)) else config.data
    document["data"] = [str(path) for path in data]
    return document
