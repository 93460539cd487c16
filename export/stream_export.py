"""Stream form of a sequence pilot: one new frame of work per tick, the rest carried as state.

A window pilot reruns all T frames through the network every tick. The stream form computes
the same function, exactly, with one frame of work per tick:

- RNN pilots (`rnn_lstm`, `rnn_gru`): the per-frame encoder (time-distributed CNN + Dense)
  runs on the new frame only; the encoded features of the last T frames are one state tensor
  (1, T, F); the recurrent head runs over them each tick from a zero recurrent state, as the
  window model does, so the output is the window's.
- Causal 3D CNNs (`training.causal`): every temporal convolution keeps its last k - 1 input
  slices as a state tensor; the trunk's last T output slices feed the dense head.
- DonkeyCar's `cnn3d` and the residual `cnn3d_res*` pad time with 'same' (they look at the
  future) and are refused with a pointer to the causal variants.

The ONNX graph takes `frame` (the contract's layout with seq_len 1) and one input per state,
and returns `controls` and one `<state>_next` per state. The contract says mode="stream",
lists the states, and sets `warmup_frames`: the frames to push after a reset before the
output is the trained function (the window length). The export is checked by driving the
ONNX graph through frame sequences and comparing every warm tick with the torch *window*
model on the same frames. docs/streaming.md describes the design.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import io
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime
import torch
from torch import nn

from export.onnx_export import (
    DEFAULT_OPSET,
    EXPORTER,
    sample_windows_from_tub,
    write_and_read_back,
)
from mac_runtime.contract import (
    ModelContract,
    StateSpec,
    contract_metadata,
)
from mac_runtime.errors import UserError
from mac_runtime.onnx_session import create_session
from training.architectures import count_macs
from training.causal import CausalCnn3dPilot

FRAME_INPUT = "frame"
NEXT_SUFFIX = "_next"
# The issue's equality bound for stream vs window (docs/streaming.md).
DEFAULT_STREAM_ATOL = 1e-5
DEFAULT_RANDOM_SEQUENCES = 2
DEFAULT_EXTRA_TICKS = 4  # warm ticks checked per sequence after the warm-up
SAMPLE_SEQUENCES = 3

__all__ = [
    "DEFAULT_STREAM_ATOL",
    "StreamExportResult",
    "StreamModule",
    "StreamRunner",
    "export_stream",
    "export_stream_file",
    "random_sequences",
    "stream_contract",
    "stream_macs",
    "stream_module",
    "stream_parity",
    "stream_summary",
]


class StreamModule(nn.Module):
    """The exportable stream step: forward(frame, *states) -> (controls, *new states)."""

    layout: str
    window_frames: int  # frames the window model takes (= warm-up frames)

    def state_shapes(self) -> list[tuple[str, tuple[int, ...]]]:
        raise NotImplementedError

    def initial_states(self) -> list[torch.Tensor]:
        return [torch.zeros(shape) for _, shape in self.state_shapes()]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        raise NotImplementedError


class CausalCnnStream(StreamModule):
    """Stream step of a causal 3D CNN: per-layer stream buffers and the trunk history."""

    def __init__(self, model: CausalCnn3dPilot) -> None:
        super().__init__()
        self.model = model
        self.layout = model.layout
        self.window_frames = model.seq_len

    def state_shapes(self) -> list[tuple[str, tuple[int, ...]]]:
        return [(state.name, state.shape) for state in self.model.stream_state_shapes()]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return (1, self.model.channels, 1, self.model.height, self.model.width)

    def forward(self, frame: torch.Tensor, *states: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.model.stream_step(frame, *states)


class RecurrentStream(StreamModule):
    """Stream step of a CNN + RNN pilot: encode the new frame, shift the feature window,
    run the recurrent head over it.

    `encode` maps one frame (1, 1, C, H, W) to its features (1, 1, F); `head` maps the
    feature window (1, T, F) to the controls (1, 2).
    """

    def __init__(
        self,
        encode: Callable[[torch.Tensor], torch.Tensor],
        head: nn.Module,
        encoder: nn.Module,
        seq_len: int,
        frame_shape: tuple[int, ...],
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = head
        self._encode = encode
        self.layout = "NTCHW"
        self.window_frames = seq_len
        self._frame_shape = frame_shape
        with torch.no_grad():
            features = encode(torch.zeros(frame_shape))
        if features.dim() != 3 or tuple(features.shape[:2]) != (1, 1):
            raise UserError(f"encoder output {tuple(features.shape)}, expected (1, 1, F)")
        self.feature_size = int(features.shape[2])

    def state_shapes(self) -> list[tuple[str, tuple[int, ...]]]:
        return [("features", (1, self.window_frames, self.feature_size))]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return self._frame_shape

    def forward(self, frame: torch.Tensor, features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        encoded = self._encode(frame)
        features = torch.cat((features[:, 1:], encoded), dim=1)
        return self.head(features), features


def stream_module(model: nn.Module) -> StreamModule:
    """The stream step of a registry-built window model (put in eval mode), or UserError
    naming why it has none."""
    model.eval()
    name = getattr(model, "arch_name", type(model).__name__)
    kwargs = getattr(model, "arch_kwargs", {})
    if isinstance(model, CausalCnn3dPilot):
        return CausalCnnStream(model).eval()
    encoder = getattr(model, "encoder", None)
    head = getattr(model, "head", None)
    if name.startswith("cnn3d") or not isinstance(encoder, nn.Module):
        raise UserError(
            f"architecture {name!r} has no exact stream form: its temporal convolutions pad "
            "with 'same' and see future frames; train cnn3d_causal or cnn3d_res_causal "
            "for --mode stream, or export it with --mode window"
        )
    if not isinstance(head, nn.Module):
        raise UserError(f"architecture {name!r}: no recurrent 'head' submodule to stream")

    def encode(frame: torch.Tensor) -> torch.Tensor:
        # (N, T, C, H, W) -> fold T into the batch as TimeDistributed does -> (N, T, F)
        batch, steps = frame.shape[0], frame.shape[1]
        return encoder(frame.flatten(0, 1)).reshape(batch, steps, -1)

    shape = (1, 1, int(kwargs.get("channels", 4)), int(kwargs["height"]), int(kwargs["width"]))
    return RecurrentStream(encode, head, encoder, int(kwargs["seq_len"]), shape).eval()


def stream_macs(stream: StreamModule) -> int:
    """Multiply-accumulates of one stream tick (training.architectures.count_macs rules)."""

    class _Tick(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.stream = stream

        def forward(self, frame: torch.Tensor) -> torch.Tensor:
            return self.stream(frame, *self.stream.initial_states())[0]

    # eval(): count_macs restores the probe's mode, and train() would reach the shared layers
    return count_macs(_Tick().eval(), stream.frame_shape)


# --- contract -------------------------------------------------------------------------------
def stream_contract(window_contract: ModelContract, stream: StreamModule) -> ModelContract:
    """The window contract turned stream: a one-frame input, the states, the warm-up."""
    if window_contract.input.seq_len != stream.window_frames:
        raise UserError(
            f"contract input.seq_len {window_contract.input.seq_len} but the network takes "
            f"{stream.window_frames} frames per window"
        )
    states = tuple(
        StateSpec(input=name, output=name + NEXT_SUFFIX, shape=tuple(shape))
        for name, shape in stream.state_shapes()
    )
    return dataclasses.replace(
        window_contract,
        input=dataclasses.replace(window_contract.input, name=FRAME_INPUT, seq_len=1),
        mode="stream",
        states=states,
        warmup_frames=stream.window_frames,
    )


# --- ONNX -----------------------------------------------------------------------------------
def trace_stream(stream: StreamModule, contract: ModelContract, opset: int) -> onnx.ModelProto:
    """Trace the stream step to an ONNX graph (batch 1, fixed shapes) and check it."""
    example = (torch.zeros(contract.input.shape), *stream.initial_states())
    input_names = [contract.input.name, *(state.input for state in contract.states)]
    output_names = [contract.outputs.tensor, *(state.output for state in contract.states)]
    buffer = io.BytesIO()
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the TorchScript exporter's legacy-path notice
            torch.onnx.export(
                stream,
                example,
                buffer,
                input_names=input_names,
                output_names=output_names,
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,  # as export.onnx_export: deterministic, LSTM/GRU as one node
            )
    except Exception as error:  # noqa: BLE001 - exporter failures are many and varied
        first_line = (str(error).splitlines() or [type(error).__name__])[0]
        raise UserError(f"ONNX stream export at opset {opset} failed: {first_line}") from None
    proto = onnx.load_from_string(buffer.getvalue())
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as error:
        first_line = (str(error).splitlines() or ["invalid"])[0]
        raise UserError(f"exported stream graph fails the ONNX checker: {first_line}") from None
    return proto


class StreamRunner:
    """Drives an onnxruntime stream session tick by tick, carrying the states. A plain
    reference driver for export checks and benchmarks; the car uses
    mac_runtime.stream_pilot.StreamPilot."""

    def __init__(self, session: Any, contract: ModelContract) -> None:
        self.session = session
        self.contract = contract
        self.states = {
            state.input: np.zeros(state.shape, dtype=np.float32) for state in contract.states
        }
        self._outputs = [contract.outputs.tensor, *(state.output for state in contract.states)]

    def reset(self) -> None:
        for value in self.states.values():
            value.fill(0.0)

    def step(self, frame: np.ndarray) -> np.ndarray:
        """frame in the contract's input shape -> controls (1, 2)."""
        feeds = {self.contract.input.name: frame, **self.states}
        controls, *new_states = self.session.run(self._outputs, feeds)
        for state, value in zip(self.contract.states, new_states, strict=True):
            self.states[state.input] = value
        return controls


def to_layout(frames: np.ndarray, layout: str) -> np.ndarray:
    """(T, C, H, W) time-major frames -> batch 1 in `layout`, contiguous."""
    if layout == "NTCHW":
        return np.ascontiguousarray(frames[np.newaxis])
    return np.ascontiguousarray(frames.transpose(1, 0, 2, 3)[np.newaxis])


def from_layout(window: np.ndarray, layout: str) -> np.ndarray:
    """Batch-1 window in `layout` -> (T, C, H, W)."""
    if layout == "NTCHW":
        return window[0]
    return window[0].transpose(1, 0, 2, 3)


def stream_parity(
    window_model: nn.Module,
    session: Any,
    contract: ModelContract,
    sequences: Sequence[np.ndarray],
) -> tuple[float, int]:
    """(max |stream ONNX - torch window|, warm ticks compared) over sequences of
    normalised frames (L, C, H, W); the stream is reset at the start of each sequence.
    NaN anywhere gives inf."""
    runner = StreamRunner(session, contract)
    layout = contract.input.layout
    window_frames = contract.warmup_frames
    worst, ticks = 0.0, 0
    window_model.eval()
    for frames in sequences:
        runner.reset()
        for index in range(len(frames)):
            streamed = runner.step(to_layout(frames[index : index + 1], layout))
            if index + 1 < window_frames:
                continue
            window = to_layout(frames[index + 1 - window_frames : index + 1], layout)
            with torch.no_grad():
                expected = window_model(torch.from_numpy(window)).numpy()
            difference = np.abs(streamed.astype(np.float64) - expected.astype(np.float64))
            if not np.all(np.isfinite(difference)):
                return float("inf"), ticks + 1
            worst = max(worst, float(difference.max()))
            ticks += 1
    return worst, ticks


def random_sequences(
    contract: ModelContract,
    count: int = DEFAULT_RANDOM_SEQUENCES,
    extra_ticks: int = DEFAULT_EXTRA_TICKS,
    seed: int = 0,
) -> list[np.ndarray]:
    """Random frame sequences (warm-up + extra_ticks, C, H, W) in [0, 1): the range
    preprocessed frames take."""
    generator = np.random.default_rng(seed)
    spec = contract.input
    shape = (contract.warmup_frames + extra_ticks, len(spec.channels), spec.height, spec.width)
    return [generator.random(shape, dtype=np.float32) for _ in range(count)]


def sample_sequences_from_tub(
    tub_path: str | Path, window_contract: ModelContract, extra_ticks: int = DEFAULT_EXTRA_TICKS
) -> list[np.ndarray]:
    """Runs of real consecutive frames (window + extra_ticks long) from a tub, preprocessed
    as the runtime does (export.onnx_export.sample_windows_from_tub on a longer window)."""
    spec = window_contract.input
    length = spec.seq_len + extra_ticks
    longer = dataclasses.replace(spec, seq_len=length)
    windows = sample_windows_from_tub(tub_path, longer, count=SAMPLE_SEQUENCES)
    return [np.ascontiguousarray(from_layout(window, spec.layout)) for window in windows]


def with_metadata(proto: onnx.ModelProto, contract: ModelContract) -> bytes:
    onnx.helper.set_model_props(proto, contract_metadata(contract))
    return proto.SerializeToString()


@dataclass(frozen=True)
class StreamExportResult:
    """What the stream export produced and measured."""

    onnx_bytes: bytes
    contract: ModelContract
    parity_max_abs_diff: float
    parity_ticks: int
    window_macs: int
    stream_macs: int
    path: Path | None = None
    file_bytes: int = 0
    latency_ms: float = float("nan")  # median onnxruntime latency of one tick
    latency_threads: int = 1


def export_stream(
    window_model: nn.Module,
    window_contract: ModelContract,
    *,
    opset: int = DEFAULT_OPSET,
    atol: float = DEFAULT_STREAM_ATOL,
    sample_sequences: Sequence[np.ndarray] = (),
    random_count: int = DEFAULT_RANDOM_SEQUENCES,
    extra_ticks: int = DEFAULT_EXTRA_TICKS,
    provenance: dict[str, Any] | None = None,
) -> StreamExportResult:
    """Build, trace and check the stream form of `window_model` (in memory).

    `window_contract` describes the window model. Parity against the torch window model
    is checked on `random_count` random sequences plus `sample_sequences` (normalised
    (L, C, H, W) frames, e.g. from a tub or the simulator); UserError when it exceeds `atol`.
    """
    stream = stream_module(window_model)
    contract = stream_contract(window_contract, stream)
    proto = trace_stream(stream, contract, opset)
    session = create_session(with_metadata(proto, contract), threads=1)
    sequences = [*random_sequences(contract, random_count, extra_ticks), *sample_sequences]
    for frames in sequences:
        expected = (len(window_contract.input.channels), contract.input.height)
        if frames.ndim != 4 or tuple(frames.shape[1:3]) != expected:
            raise UserError(f"parity sequence of shape {frames.shape}; frames must be {expected}+W")
    parity, ticks = stream_parity(window_model, session, contract, sequences)
    if not parity <= atol:  # NaN and inf fail too
        raise UserError(
            f"stream parity check failed: max |stream - window| = {parity:.3g} > atol "
            f"{atol:g} over {ticks} ticks; the stream graph does not compute what the window "
            "network does"
        )
    window_macs = count_macs(window_model, window_contract.input.shape)
    stamped = dataclasses.replace(
        contract,
        provenance={
            **window_contract.provenance,
            **(provenance or {}),
            "exporter": EXPORTER,
            "opset": opset,
            "stream_of": {"mode": "window", "seq_len": window_contract.input.seq_len},
            "stream_parity_max_abs_diff": parity,
            "stream_parity_ticks": ticks,
            "parity_real_sequences": len(sample_sequences),
            "macs_per_tick": stream_macs(stream),
            "window_macs_per_tick": window_macs,
            "torch_version": torch.__version__,
            "onnx_version": onnx.__version__,
            "onnxruntime_version": onnxruntime.__version__,
            "export_time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        },
    )
    return StreamExportResult(
        onnx_bytes=with_metadata(proto, stamped),
        contract=stamped,
        parity_max_abs_diff=parity,
        parity_ticks=ticks,
        window_macs=window_macs,
        stream_macs=stamped.provenance["macs_per_tick"],
    )


def median_tick_ms(session: Any, contract: ModelContract, runs: int = 20, warmup: int = 3) -> float:
    runner = StreamRunner(session, contract)
    frame = np.zeros(contract.input.shape, dtype=np.float32)
    for _ in range(warmup):
        runner.step(frame)
    timings = []
    for _ in range(runs):
        start = time.perf_counter_ns()
        runner.step(frame)
        timings.append(time.perf_counter_ns() - start)
    return float(np.median(timings)) / 1e6


def export_stream_file(
    window_model: nn.Module,
    window_contract: ModelContract,
    output: str | Path,
    *,
    opset: int = DEFAULT_OPSET,
    atol: float = DEFAULT_STREAM_ATOL,
    sample_tub: str | Path | None = None,
    random_count: int = DEFAULT_RANDOM_SEQUENCES,
    provenance: dict[str, Any] | None = None,
    latency_threads: int = 1,
    source: str = "model",
) -> StreamExportResult:
    """`mac-export --mode stream`: export, check, and only then move the file into place
    (a temporary file beside `output`, renamed); UserError and no file on any failure."""
    output = Path(output)
    if output.is_dir():
        raise UserError(f"{output}: is a directory; give a file name such as {output}/model.onnx")
    if not output.parent.is_dir():
        raise UserError(f"{output}: cannot write, folder {output.parent} does not exist")
    temporary = output.with_name(f".{output.name}.{os.getpid()}.tmp")
    try:
        samples = (
            sample_sequences_from_tub(sample_tub, window_contract) if sample_tub is not None else ()
        )
        result = export_stream(
            window_model,
            window_contract,
            opset=opset,
            atol=atol,
            sample_sequences=samples,
            random_count=random_count,
            provenance=provenance,
        )
        write_and_read_back(temporary, result.onnx_bytes, result.contract, output)
        session = create_session(result.onnx_bytes, threads=latency_threads)
        latency = median_tick_ms(session, result.contract)
        size = temporary.stat().st_size
        os.replace(temporary, output)
    except UserError as error:
        raise UserError(f"{source}: {error}; nothing written") from None
    finally:
        temporary.unlink(missing_ok=True)
    return dataclasses.replace(
        result, path=output, file_bytes=size, latency_ms=latency, latency_threads=latency_threads
    )


def stream_summary(result: StreamExportResult, atol: float) -> str:
    """The `mac-export --mode stream` summary."""
    contract = result.contract
    spec = contract.input
    states = ", ".join(f"{state.input} {tuple(state.shape)}" for state in contract.states)
    saving = result.window_macs / result.stream_macs if result.stream_macs else float("nan")
    lines = [
        f"wrote       {result.path}  ({result.file_bytes / 1e6:.2f} MB, from "
        f"{contract.provenance.get('source')})",
        f"arch        {contract.arch.name}  seq_len {contract.arch.kwargs.get('seq_len')}, "
        f"channels {''.join(spec.channels)}, mode stream",
        f"input       {spec.name} float32 {spec.shape} {spec.layout}",
        f"states      {states}",
        f"warm-up     {contract.warmup_frames} frames",
        f"MACs        {result.stream_macs / 1e6:,.1f} M per tick (window "
        f"{result.window_macs / 1e6:,.1f} M, {saving:.1f}x less)",
        f"parity      max |stream - window| {result.parity_max_abs_diff:.2e} over "
        f"{result.parity_ticks} ticks (atol {atol:g})",
        f"latency     median {result.latency_ms:.2f} ms per tick (onnxruntime, "
        f"{result.latency_threads} thread{'s' if result.latency_threads > 1 else ''})",
    ]
    return "\n".join(lines)
