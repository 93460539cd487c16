"""`model.pt`: a trained pilot on disk, safe to load.

The file is a plain dict saved with `torch.save` and read with
`torch.load(weights_only=True)`, so opening a checkpoint never runs code from the file:

    {"format": CHECKPOINT_FORMAT, "arch": "cnn3d_res", "arch_kwargs": {...},
     "state_dict": {...tensors...}, "contract": ModelContract.to_dict() without provenance,
     "training": {"dataset_id": ..., epochs, losses, ...}}

`arch` + `arch_kwargs` rebuild the network (`training.architectures.build_model`); the
contract draft says how camera frames become its input; export adds the provenance.
"""

from __future__ import annotations

import pickle
import re
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mac_runtime.atomic import atomic_file
from mac_runtime.contract import (
    CHANNEL_SETS,
    DEFAULT_DEPTH_CLIP_M,
    ArchSpec,
    ContractError,
    ModelContract,
    OutputSpec,
    make_input_spec,
)
from mac_runtime.errors import UserError
from training.architectures import arch_info, build_model, model_kwargs

CHECKPOINT_FORMAT = 1
_KEYS = ("format", "arch", "arch_kwargs", "state_dict", "contract", "training")
_ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive


class CheckpointError(UserError):
    """A checkpoint that cannot be used; the message is one line naming what is wrong."""


@dataclass
class Checkpoint:
    format: int
    arch: str
    arch_kwargs: dict[str, Any]
    state_dict: dict[str, Any]
    contract: dict[str, Any]
    training: dict[str, Any]

    @property
    def channel_set(self) -> str:
        """ "rgbd" or "rgb": the contract's channel letters as the name users type."""
        return channel_set_name(self.contract["input"]["channels"])


def channel_set_name(channels: Any) -> str:
    letters = tuple(channels)
    for name, members in CHANNEL_SETS.items():
        if members == letters:
            return name
    raise CheckpointError(f"channels {list(letters)} are not one of {sorted(CHANNEL_SETS)}")


def channel_set_for_count(count: int) -> str:
    """4 channels -> "rgbd", 3 -> "rgb" (architectures.CHANNEL_COUNTS)."""
    for name, members in CHANNEL_SETS.items():
        if len(members) == count:
            return name
    raise CheckpointError(f"no channel set has {count} channels; use 4 (rgbd) or 3 (rgb)")


def contract_draft(
    arch: str,
    arch_kwargs: dict[str, Any],
    channels: str = "rgbd",
    depth_clip_m: tuple[float, float] = DEFAULT_DEPTH_CLIP_M,
) -> dict[str, Any]:
    """The model contract of a window-mode network, without provenance (export adds it).

    Input tensor "frames", output tensor "controls" = [steering, throttle]."""
    info = arch_info(arch)
    kwargs = model_kwargs(arch, **arch_kwargs)
    try:
        spec = make_input_spec(
            info.layout,
            kwargs["seq_len"],
            channels=channels,
            height=kwargs["height"],
            width=kwargs["width"],
            name="frames",
            depth_clip_m=tuple(float(value) for value in depth_clip_m),
        )
        if len(spec.channels) != kwargs["channels"]:
            raise ContractError(
                f"channels {channels!r} has {len(spec.channels)} channels but the "
                f"{arch} network is built for {kwargs['channels']}"
            )
        contract = ModelContract(
            arch=ArchSpec(arch, kwargs),
            input=spec,
            outputs=OutputSpec(tensor="controls"),
            mode="window",
            warmup_frames=kwargs["seq_len"],
        )
    except ContractError as error:
        raise UserError(str(error)) from None
    return contract.to_dict()


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    arch: str,
    arch_kwargs: dict[str, Any],
    contract: dict[str, Any],
    training: dict[str, Any],
) -> None:
    """Write `model.pt` atomically: a temporary file beside it, then rename, so a crash
    leaves either the old file or the new one."""
    path = Path(path)
    document = {
        "format": CHECKPOINT_FORMAT,
        "arch": arch,
        "arch_kwargs": model_kwargs(arch, **arch_kwargs),
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "contract": contract,
        "training": dict(training),
    }
    try:
        with atomic_file(path, "wb") as stream:  # on disk before the rename makes it the checkpoint
            torch.save(document, stream)
    except OSError as error:
        raise CheckpointError(f"{path}: cannot write checkpoint ({error.strerror})") from None


def _refuse_pickle(path: Path, error: Exception) -> CheckpointError:
    # weights_only names the first global it refused: "Unsupported global: GLOBAL a.b.Class".
    match = re.search(r"Unsupported global: GLOBAL (\S+)", str(error))
    detail = match.group(1) if match else "a Python object"
    return CheckpointError(
        f"{path}: holds a pickled Python object ({detail}), not a state_dict checkpoint; "
        "loading it would run code from the file: re-save it with "
        "training.checkpoint.save_checkpoint, or pass --trust-pickle if you trust its source"
    )


def _load_trusted(path: Path) -> Any:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as error:  # noqa: BLE001 - an arbitrary pickle fails arbitrarily
        first_line = (str(error).splitlines() or [""])[0]
        raise CheckpointError(
            f"{path}: cannot unpickle ({type(error).__name__}: {first_line})"
        ) from None


def _from_module(path: Path, module: nn.Module) -> Checkpoint:
    """A whole pickled network (trusted by the user): keep its weights and registry name."""
    arch = getattr(module, "arch_name", None)
    kwargs = getattr(module, "arch_kwargs", None)
    if not isinstance(arch, str) or not isinstance(kwargs, dict):
        raise CheckpointError(
            f"{path}: a pickled {type(module).__name__} that was not built by "
            "training.architectures.build_model; save a checkpoint with save_checkpoint"
        )
    channels = channel_set_for_count(int(kwargs.get("channels", 4)))
    return Checkpoint(
        format=CHECKPOINT_FORMAT,
        arch=arch,
        arch_kwargs=dict(kwargs),
        state_dict=module.state_dict(),
        contract=contract_draft(arch, kwargs, channels),
        training={},
    )


def load_checkpoint(path: str | Path, trust_pickle: bool = False) -> Checkpoint:
    """Read `model.pt` with `torch.load(weights_only=True)`. Raises CheckpointError (one
    line) for a missing file, a file that is not a checkpoint, a truncated file, an
    unknown format version, or a whole pickled nn.Module (unless `trust_pickle`)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such file")
    if not path.is_file():
        raise CheckpointError(f"{path}: not a file")
    try:
        with path.open("rb") as stream:
            header = stream.read(4)
    except OSError as error:
        raise CheckpointError(f"{path}: cannot read ({error.strerror})") from None
    if not header:
        raise CheckpointError(f"{path}: empty file (truncated?); copy or save it again")
    if header == _ZIP_MAGIC and not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path}: truncated or damaged (the archive has no end); copy the file again"
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # torch warns about pickle protocols it reads
            document = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if trust_pickle:
            document = _load_trusted(path)
        elif "Unsupported global" in str(error):
            raise _refuse_pickle(path, error) from None
        else:
            raise CheckpointError(
                f"{path}: not a checkpoint (a pickle that torch.load cannot read safely); "
                "save one with training.checkpoint.save_checkpoint"
            ) from None
    except Exception as error:  # noqa: BLE001 - torch.load raises many kinds on bad bytes
        if header == _ZIP_MAGIC:
            first_line = (str(error).splitlines() or [type(error).__name__])[0]
            raise CheckpointError(f"{path}: truncated or damaged ({first_line[:120]})") from None
        raise CheckpointError(
            f"{path}: not a checkpoint (not a file written by torch.save); "
            "train one with mac-train or save one with save_checkpoint"
        ) from None
    if isinstance(document, nn.Module):
        return _from_module(path, document)
    return _from_document(path, document)


def _from_document(path: Path, document: Any) -> Checkpoint:
    if not isinstance(document, dict) or "state_dict" not in document:
        kind = type(document).__name__
        hint = (
            " (a bare state_dict: save it with save_checkpoint to record its architecture)"
            if isinstance(document, dict)
            and all(isinstance(v, torch.Tensor) for v in document.values())
            else ""
        )
        raise CheckpointError(f"{path}: not a checkpoint (a {kind} without 'state_dict'){hint}")
    version = document.get("format")
    if version != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{path}: checkpoint format {version!r} is not supported (this version reads "
            f"{CHECKPOINT_FORMAT}); re-save it with the training tools that match"
        )
    missing = [key for key in _KEYS if key not in document]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks field(s) {', '.join(missing)}")
    kinds = {
        "arch": str,
        "arch_kwargs": dict,
        "state_dict": dict,
        "contract": dict,
        "training": dict,
    }
    for key, kind in kinds.items():
        if not isinstance(document[key], kind):
            raise CheckpointError(
                f"{path}: checkpoint field {key!r} is a {type(document[key]).__name__}, "
                f"expected {kind.__name__}"
            )
    return Checkpoint(
        format=version,
        arch=document["arch"],
        arch_kwargs=dict(document["arch_kwargs"]),
        state_dict=dict(document["state_dict"]),
        contract=dict(document["contract"]),
        training=dict(document["training"]),
    )


def build_from_checkpoint(checkpoint: Checkpoint) -> nn.Module:
    """The checkpoint's network with its weights, in eval mode (BatchNorm running
    statistics, no dropout). A state_dict that does not fit raises CheckpointError."""
    model = build_model(checkpoint.arch, **checkpoint.arch_kwargs)
    result = _fit_report(model, checkpoint.state_dict)
    if result:
        raise CheckpointError(
            f"state_dict does not fit architecture {checkpoint.arch!r} "
            f"({_kwargs_text(model.arch_kwargs)}): {result}"
        )
    model.load_state_dict(checkpoint.state_dict, strict=True)
    return model.eval()


def _kwargs_text(kwargs: dict[str, Any]) -> str:
    keys = ("seq_len", "channels", "height", "width")
    return ", ".join(f"{key}={kwargs[key]}" for key in keys if key in kwargs)


def _fit_report(model: nn.Module, state_dict: dict[str, Any]) -> str:
    """'' when the state_dict fits; otherwise the first few mismatches on one line."""
    expected = model.state_dict()
    problems: list[str] = []
    missing = [key for key in expected if key not in state_dict]
    unexpected = [key for key in state_dict if key not in expected]
    if missing:
        problems.append(f"{len(missing)} missing key(s) e.g. {missing[0]!r}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s) e.g. {unexpected[0]!r}")
    for key, value in state_dict.items():
        if key not in expected:
            continue
        if not isinstance(value, torch.Tensor):
            problems.append(f"{key!r} is a {type(value).__name__}, not a tensor")
            break
        if tuple(value.shape) != tuple(expected[key].shape):
            problems.append(
                f"{key!r} has shape {tuple(value.shape)}, the network needs "
                f"{tuple(expected[key].shape)}"
            )
            break
    return "; ".join(problems)
