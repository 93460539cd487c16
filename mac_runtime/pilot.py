"""Pilots: turn camera frames into raw (steering, throttle).

`Pilot` is the interface the control loop drives; the ONNX pilot and the simulator's expert
driver both implement it. Per tick the loop calls `push(frame)` (a new frame, or the same
frame again when the camera produced none), then `infer()` once `ready`. `infer()` returns
raw values: they may be NaN or out of range, and it may raise; the safety governor deals
with all of that, so a pilot never has to be trusted.

`OnnxPilot` is the window-mode pilot of the model contract: it keeps the last T frames in a
preallocated `FrameRing` and runs the whole window through onnxruntime every tick, as
DonkeyCar does. Other contract modes get their own `Pilot` subclass, listed in
`PILOT_CLASSES`; the loop sees only the interface.
"""

from __future__ import annotations

import importlib
import json
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from mac_runtime.contract import (
    CONTRACT_FORMAT,
    ContractError,
    ModelContract,
    contract_from_session,
)
from mac_runtime.errors import UserError
from mac_runtime.frame_prep import FramePreparer
from mac_runtime.messages import RgbdFrame
from mac_runtime.onnx_session import DEFAULT_PROVIDERS, create_session
from mac_runtime.ringbuffer import FrameRing

WARMUP_RUNS = 3  # first runs pay for memory planning and kernel selection


class Pilot(ABC):
    """Frames in, raw (steering, throttle) out."""

    #: The pilot needs depth; the loop refuses an RGB-only source at start.
    requires_depth: bool = False
    #: (height, width) the pilot wants, or None when it takes any size.
    frame_size: tuple[int, int] | None = None
    #: Forget history when the frame sequence has a gap (stream pilots need it; a window
    #: pilot tolerates the gaps a camera faster than the loop always makes).
    resets_on_gap: bool = False
    #: Shown in the summary.
    name: str = "pilot"
    #: Preprocessing a source may run on its own thread ahead of the tick
    #: (`mac_runtime.frame_prep`); None: the pilot preprocesses in `push`.
    preparer: FramePreparer | None = None

    @abstractmethod
    def reset(self) -> None:
        """Forget history (after a stale frame, a sequence gap, a restart)."""

    @abstractmethod
    def push(self, frame: RgbdFrame) -> None:
        """Add one time-step: a new frame, or the same frame object again."""

    @property
    @abstractmethod
    def ready(self) -> bool:
        """Enough history to infer."""

    @abstractmethod
    def infer(self) -> tuple[float, float]:
        """Raw (steering, throttle); may be non-finite, may raise."""

    def describe(self) -> dict[str, Any]:
        """What the summary says about this pilot."""
        return {"name": self.name}


# --- checks of a session against its contract ----------------------------------------------
def _dims_match(declared: Sequence[Any], expected: Sequence[int]) -> bool:
    """A symbolic dimension (str or None) in the graph matches any size."""
    if len(declared) != len(expected):
        return False
    return all(not isinstance(d, int) or d == e for d, e in zip(declared, expected, strict=True))


def _shape_text(shape: Sequence[Any]) -> str:
    return "[" + ", ".join(str(d) if d is not None else "?" for d in shape) + "]"


def check_window_session(
    session: ort.InferenceSession, contract: ModelContract, source: str
) -> None:
    """Input/output names and shapes of a window-mode graph against its contract."""
    spec = contract.input
    inputs = session.get_inputs()
    names = [node.name for node in inputs]
    if names != [spec.name]:
        raise UserError(
            f"model {source}: graph inputs are {names} but the contract names one input "
            f"{spec.name!r}; re-export the model or fix input.name in the contract"
        )
    node = inputs[0]
    if node.type != "tensor(float)":
        raise UserError(
            f"model {source}: input {spec.name!r} has type {node.type}; the contract says float32"
        )
    if not _dims_match(node.shape, spec.shape):
        raise UserError(
            f"model {source}: input {spec.name!r} has shape {_shape_text(node.shape)} in the "
            f"graph but the contract says {_shape_text(spec.shape)} ({spec.layout}, "
            f"T={spec.seq_len}, channels {''.join(spec.channels)}, {spec.height}x{spec.width}); "
            "re-export the model or fix the contract"
        )
    outputs = {node.name: node for node in session.get_outputs()}
    tensor = contract.outputs.tensor
    if tensor not in outputs:
        raise UserError(
            f"model {source}: no output {tensor!r} (graph outputs: {sorted(outputs)}); "
            "fix outputs.tensor in the contract"
        )
    shape = outputs[tensor].shape
    needed = max(contract.outputs.steering_index, contract.outputs.throttle_index) + 1
    last = shape[-1] if shape else None
    if isinstance(last, int) and last < needed:
        raise UserError(
            f"model {source}: output {tensor!r} has shape {_shape_text(shape)} but the contract "
            f"reads column {needed - 1}; fix outputs.steering_index/throttle_index"
        )


def _to_unit_range(value: float, value_range: tuple[float, float]) -> float:
    low, high = value_range
    if (low, high) == (-1.0, 1.0):
        return value
    return 2.0 * (value - low) / (high - low) - 1.0


class ContractPilot(Pilot):
    """What every ONNX pilot shares: its session and contract, the frame the loop checks
    the source against at start, and the contract's reading of the controls tensor. A
    subclass checks the session against the contract before calling this `__init__`."""

    def __init__(
        self,
        session: ort.InferenceSession,
        contract: ModelContract,
        source: str,
        resize: bool,
    ) -> None:
        self.session = session
        self.contract = contract
        self.source = source
        spec = contract.input
        self.requires_depth = spec.uses_depth
        self.frame_size = None if resize else (spec.height, spec.width)
        self.preparer = FramePreparer(spec)
        outputs = contract.outputs
        self._steering_index = outputs.steering_index
        self._throttle_index = outputs.throttle_index
        self._steering_range = outputs.steering_range
        self._throttle_range = outputs.throttle_range

    def _prepared_planes(self, frame: RgbdFrame) -> np.ndarray | None:
        """The frame as a source's thread preprocessed it (`mac_runtime.frame_prep`), or
        None: then push preprocesses it."""
        preparer = self.preparer  # None: switched off
        return None if preparer is None else preparer.take(frame.rgb)

    def _check_depth(self, frame: RgbdFrame) -> None:
        if self.requires_depth and frame.depth is None:
            raise ValueError(f"model {self.source} needs depth but frame {frame.sequence} has none")

    def _controls(self, controls: np.ndarray) -> tuple[float, float]:
        """The network's controls row (batch 1) -> raw (steering, throttle) in [-1, 1]."""
        flat = controls.reshape(-1)  # (1, columns) at batch 1: a view
        steering = _to_unit_range(float(flat[self._steering_index]), self._steering_range)
        throttle = _to_unit_range(float(flat[self._throttle_index]), self._throttle_range)
        return steering, throttle

    def describe(self) -> dict[str, Any]:
        spec = self.contract.input
        return {
            "name": self.name,
            "model": self.source,
            "arch": self.contract.arch.name,
            "mode": self.contract.mode,
            "layout": spec.layout,
            "seq_len": spec.seq_len,
            "channels": "".join(spec.channels),
            "height": spec.height,
            "width": spec.width,
            "precision": self.contract.precision,
            "providers": list(self.session.get_providers()),
        }


class OnnxPilot(ContractPilot):
    """Window-mode ONNX pilot: the last T frames, whole window through the network each
    tick. Nothing is allocated per tick except what onnxruntime returns (a 1 x 2 array)."""

    name = "onnx-window"

    def __init__(
        self,
        session: ort.InferenceSession,
        contract: ModelContract,
        source: str = "model",
        pad_with_first_frame: bool = False,
        resize: bool = False,
    ) -> None:
        if contract.mode != "window":
            raise UserError(
                f"model {source}: OnnxPilot runs window-mode models, not {contract.mode!r}"
            )
        check_window_session(session, contract, source)
        super().__init__(session, contract, source, resize)
        self.ring = FrameRing(contract.input, pad_with_first_frame=pad_with_first_frame)
        # One feed dict per ring slot, built once: the tick only picks one.
        self._feeds = [{contract.input.name: view} for view in self.ring.views]
        self._output_names = [contract.outputs.tensor]
        self._last_frame: RgbdFrame | None = None
        # The window was inferred on and the units the next push writes (which include its
        # oldest time-step) lent to the preparer: it must not be read again until a push.
        self._consumed = False

    # --- Pilot --------------------------------------------------------------------------
    def reset(self) -> None:
        if self.preparer is not None:
            self.preparer.reclaim(None)
        self.ring.reset()
        self._last_frame = None
        self._consumed = False

    def push(self, frame: RgbdFrame) -> None:
        preparer = self.preparer
        in_place = preparer is not None and preparer.reclaim(frame.rgb)
        self._consumed = False
        if frame is self._last_frame:
            self.ring.push_again()
            return
        self._check_depth(frame)
        if in_place:
            self.ring.push_written()  # the preparer's worker wrote it there
        else:
            planes = self._prepared_planes(frame)
            if planes is None:
                self.ring.push(frame.rgb, frame.depth)
            else:
                self.ring.push_prepared(planes)
        self._last_frame = frame

    @property
    def ready(self) -> bool:
        return self.ring.full

    def _check_readable(self, what: str) -> None:
        if not self.ring.full:
            raise RuntimeError(f"{what} before the window is full")
        if self._consumed:
            raise RuntimeError(
                f"{what} again without a push: the window's oldest frame is being replaced "
                "by the next one; push a frame first"
            )

    def infer(self) -> tuple[float, float]:
        self._check_readable("infer()")
        feed = self._feeds[self.ring.window_slot()]
        controls = self.session.run(self._output_names, feed)[0]
        if self.preparer is not None:
            # The loop reads the window once per push: the units the next push writes
            # (among them this window's oldest time-step) may be written from now on.
            buffers = self.ring.next_buffers()
            if buffers is not None:
                self.preparer.lend(buffers)
                self._consumed = True
        return self._controls(controls)

    def inference_feeds(self) -> dict[str, np.ndarray]:
        """Copies of the inputs the next `infer()` hands the network, so that calibration
        and parity checks (mac-export --quantize) see exactly what the loop feeds it."""
        self._check_readable("inference_feeds()")
        feed = self._feeds[self.ring.window_slot()]
        return {name: np.array(value) for name, value in feed.items()}

    # --- start-up ------------------------------------------------------------------------
    def warm_up(self, runs: int = WARMUP_RUNS) -> bool:
        """Run the graph a few times on a zero window so the first real tick is not slow.
        Leaves the ring empty. Returns whether the outputs were finite (if not, the governor
        will hold neutral; worth knowing at start, not fatal)."""
        controls = None
        for _ in range(runs):
            controls = self.session.run(self._output_names, self._feeds[0])[0]
        return controls is None or bool(np.isfinite(np.asarray(controls)).all())


# contract mode -> "module:Class" of the Pilot that runs it (imported on demand)
PILOT_CLASSES: dict[str, str] = {
    "window": "mac_runtime.pilot:OnnxPilot",
    "stream": "mac_runtime.stream_pilot:StreamPilot",
}


def _merge(base: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def resolve_contract(
    session: ort.InferenceSession, source: str, overrides: dict[str, Any] | None
) -> ModelContract:
    """The model's contract with `overrides` (contract JSON fields) merged over it. A model
    without a contract needs every field in `overrides`."""
    try:
        embedded = contract_from_session(session, source)
    except ContractError as error:
        if not overrides:
            raise UserError(str(error)) from None
        document = {"format": CONTRACT_FORMAT, **overrides}
    else:
        if not overrides:
            return embedded
        document = _merge(json.loads(embedded.to_json()), overrides)
    try:
        return ModelContract.from_dict(document)
    except ContractError as error:
        raise UserError(f"model {source}: contract with overrides: {error}") from None


def check_providers(providers: Sequence[str]) -> None:
    known = set(ort.get_all_providers())
    for name in providers:
        if name not in known:
            raise UserError(
                f"model.providers: unknown execution provider {name!r}; known ones are "
                + ", ".join(sorted(known))
            )


def load_pilot(
    model_path: str | Path,
    threads: int = 1,
    providers: Sequence[str] = DEFAULT_PROVIDERS,
    pad_with_first_frame: bool = False,
    contract_overrides: dict[str, Any] | None = None,
    resize: bool = False,
    warmup_runs: int = WARMUP_RUNS,
) -> OnnxPilot:
    """Open an exported model, check it against its contract and warm it up. Every failure
    is a one-line UserError naming the file and what to do."""
    path = Path(model_path)
    if not path.exists():
        raise UserError(f"model {path}: no such file; give the .onnx file mac-export wrote")
    if path.is_dir():
        raise UserError(f"model {path}: is a folder; give the .onnx file mac-export wrote")
    if threads < 1:
        raise UserError(f"model.threads: {threads}; need at least 1")
    check_providers(providers)
    try:
        session = create_session(path, threads=threads, providers=providers)
    except Exception as error:  # onnxruntime raises its own Fail/InvalidProtobuf/... types
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise UserError(f"model {path}: onnxruntime cannot load it ({reason[:200]})") from None
    contract = resolve_contract(session, str(path), contract_overrides)
    target = PILOT_CLASSES.get(contract.mode)
    if target is None:
        raise UserError(
            f"model {path}: contract mode {contract.mode!r} is not supported by this runtime "
            f"(it runs {', '.join(sorted(PILOT_CLASSES))}); re-export with a supported mode"
        )
    module_name, _, class_name = target.partition(":")
    pilot_class = getattr(importlib.import_module(module_name), class_name)
    pilot = pilot_class(
        session,
        contract,
        source=str(path),
        pad_with_first_frame=pad_with_first_frame,
        resize=resize,
    )
    try:
        pilot.warm_up(warmup_runs)
    except Exception as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise UserError(
            f"model {path}: fails on a zero input at warm-up ({reason[:200]})"
        ) from None
    return pilot
