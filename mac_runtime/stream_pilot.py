"""The stream-mode pilot: one frame of network work per tick, state carried tick to tick.

A stream-mode model (`mode = "stream"` in its contract, written by `mac-export --mode stream`)
takes the newest frame and its state tensors and returns the controls and the next state
tensors. Its output equals the window model's on the same frames once `warmup_frames`
frames have been pushed since a reset (docs/streaming.md).

Policies (documented in docs/streaming.md, tested in tests/test_streaming.py):

- State: every state tensor is preallocated twice and bound to the session once
  (onnxruntime IOBinding); each tick reads one copy and writes the other, then the two swap,
  so a tick allocates nothing. A reset zeroes the copy the next tick reads.
- Warm-up: not `ready` until `warmup_frames` frames have been pushed since the last reset;
  the loop keeps the car neutral meanwhile (reason `warmup`), while every pushed frame still
  advances the state.
- Repeated frame (no new camera frame this tick, the same frame object pushed again):
  handled as the window pilot handles it, as one more time-step of the same frame, so the
  stream's output stays equal to the window's. A new frame object with the same sequence
  number is preprocessed again and taken as a time-step too, as the window pilot does.
- Gap: a frame whose sequence number is not the previous pushed frame's + 1 .. +
  `max_sequence_step` (frames dropped, or the source restarted and counts from 0 again)
  resets the state first: it holds frames that are no longer the recent past. The default
  step 1 matches the loop's own gap rule (the loop resets pilots with `resets_on_gap`); a
  camera faster than the loop needs a larger step, and the pilot then applies it alone. A
  stale frame makes the loop call `reset()`.
- Start-up padding (the loop's `pad` policy, or `pad_with_first_frame`): the first frame
  after a reset is stepped `warmup_frames` times, which is exactly the window model on a
  window of copies of it (DonkeyCar's padding).
- Lazy step: `push` preprocesses the frame into a preallocated buffer; the network runs in
  `infer()` (so the loop's inference timing measures it), or in the next `push` when
  `infer()` was not called for this frame (warm-up, or a tick the loop skipped), so no frame
  is ever left out of the state.
- An exception from onnxruntime resets the state (the frame is lost, so the state no longer
  holds the recent past) and propagates; the governor turns it into neutral.

Torch-free. It creates no session itself: `mac_runtime.pilot.load_pilot` builds one with
`mac_runtime.onnx_session.create_session` and picks this class for stream contracts.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import onnxruntime as ort

from mac_runtime.contract import ModelContract
from mac_runtime.errors import UserError
from mac_runtime.messages import RgbdFrame
from mac_runtime.pilot import WARMUP_RUNS, ContractPilot, _dims_match, _shape_text
from mac_runtime.preprocess import preprocess_frame
from mac_runtime.ringbuffer import copy_holding_gil

DEFAULT_MAX_SEQUENCE_STEP = 1


def check_stream_session(
    session: ort.InferenceSession, contract: ModelContract, source: str
) -> None:
    """Names, types and shapes of a stream-mode graph against its contract; UserError (one
    line naming both shapes) on the first mismatch."""
    if contract.mode != "stream":
        raise UserError(
            f"model {source}: StreamPilot runs stream-mode models, not {contract.mode!r}"
        )
    spec = contract.input
    expected_inputs = {spec.name: spec.shape}
    expected_outputs: dict[str, tuple[int, ...] | None] = {contract.outputs.tensor: None}
    for state in contract.states:
        if state.dtype != "float32":
            raise UserError(
                f"model {source}: contract state {state.input!r} has dtype {state.dtype}; "
                "only float32 states are supported"
            )
        expected_inputs[state.input] = tuple(state.shape)
        expected_outputs[state.output] = tuple(state.shape)
    inputs = {node.name: node for node in session.get_inputs()}
    if set(inputs) != set(expected_inputs):
        raise UserError(
            f"model {source}: graph inputs are {sorted(inputs)} but the contract names "
            f"{sorted(expected_inputs)} (the frame and the state inputs); re-export the model"
        )
    for name, shape in expected_inputs.items():
        node = inputs[name]
        if node.type != "tensor(float)":
            raise UserError(f"model {source}: input {name!r} has type {node.type}; need float32")
        if not _dims_match(node.shape, shape):
            raise UserError(
                f"model {source}: input {name!r} has shape {_shape_text(node.shape)} in the "
                f"graph but the contract says {_shape_text(shape)}; re-export the model"
            )
    outputs = {node.name: node for node in session.get_outputs()}
    missing = [name for name in expected_outputs if name not in outputs]
    if missing:
        raise UserError(
            f"model {source}: no output {missing[0]!r} (graph outputs: {sorted(outputs)}); "
            "re-export the model"
        )
    for name, shape in expected_outputs.items():
        if shape is not None and not _dims_match(outputs[name].shape, shape):
            raise UserError(
                f"model {source}: state output {name!r} has shape "
                f"{_shape_text(outputs[name].shape)} but the contract says {_shape_text(shape)}"
            )
    controls_shape = outputs[contract.outputs.tensor].shape
    needed = max(contract.outputs.steering_index, contract.outputs.throttle_index) + 1
    if not _dims_match(controls_shape, (1, needed)) and not (
        len(controls_shape) == 2
        and isinstance(controls_shape[-1], int)
        and controls_shape[-1] >= needed
    ):
        raise UserError(
            f"model {source}: output {contract.outputs.tensor!r} has shape "
            f"{_shape_text(controls_shape)}; the contract reads {needed} columns at batch 1"
        )
    if contract.warmup_frames < 1:
        raise UserError(
            f"model {source}: contract warmup_frames {contract.warmup_frames}; need >= 1"
        )


class StreamPilot(ContractPilot):
    """Stream-mode ONNX pilot (see the module docstring for its policies)."""

    name = "onnx-stream"

    def __init__(
        self,
        session: ort.InferenceSession,
        contract: ModelContract,
        source: str = "model",
        pad_with_first_frame: bool = False,
        resize: bool = False,
        max_sequence_step: int = DEFAULT_MAX_SEQUENCE_STEP,
    ) -> None:
        check_stream_session(session, contract, source)
        if max_sequence_step < 1:
            raise UserError(f"max_sequence_step {max_sequence_step}: need >= 1")
        super().__init__(session, contract, source, resize)
        self.pad_with_first_frame = pad_with_first_frame
        self.max_sequence_step = max_sequence_step
        # With step 1 the loop's gap rule is this pilot's; a larger step the pilot applies.
        self.resets_on_gap = max_sequence_step == 1
        spec = contract.input
        self.warmup_frames = contract.warmup_frames
        # The preprocessed newest frame; its layout view (seq_len 1) is what the graph reads.
        self._frame = np.zeros((len(spec.channels), spec.height, spec.width), dtype=np.float32)
        self._frame_view = self._frame.reshape(spec.shape)
        columns = next(
            node.shape[-1] for node in session.get_outputs() if node.name == contract.outputs.tensor
        )
        self._controls_out = np.zeros((1, columns if isinstance(columns, int) else 2), np.float32)
        # Two copies of every state: tick k reads copy k % 2 and writes the other.
        self._states = [
            [np.zeros(state.shape, dtype=np.float32) for state in contract.states] for _ in range(2)
        ]
        self._bindings = [self._bind(reads, writes) for reads, writes in ((0, 1), (1, 0))]
        self._current = 0  # which copy the next step reads
        self._pushed = 0  # frames pushed since the last reset
        self._pending = False  # a pushed frame the network has not run on yet
        self._last_frame: RgbdFrame | None = None
        self._last_sequence: int | None = None
        self.resets = 0  # resets for gaps, stale frames and errors (summary)
        self.gap_resets = 0
        self.steps = 0
        self.warmup_finite = True

    def _bind(self, reads: int, writes: int) -> Any:
        binding = self.session.io_binding()
        spec = self.contract.input
        binding.bind_ortvalue_input(spec.name, ort.OrtValue.ortvalue_from_numpy(self._frame_view))
        binding.bind_ortvalue_output(
            self.contract.outputs.tensor, ort.OrtValue.ortvalue_from_numpy(self._controls_out)
        )
        for index, state in enumerate(self.contract.states):
            source = ort.OrtValue.ortvalue_from_numpy(self._states[reads][index])
            target = ort.OrtValue.ortvalue_from_numpy(self._states[writes][index])
            binding.bind_ortvalue_input(state.input, source)
            binding.bind_ortvalue_output(state.output, target)
        return binding

    # --- Pilot --------------------------------------------------------------------------
    def reset(self) -> None:
        for value in self._states[self._current]:
            value.fill(0.0)
        self._pushed = 0
        self._pending = False
        self._last_frame = None
        self._last_sequence = None
        self.resets += 1

    def push(self, frame: RgbdFrame) -> None:
        if self._pending:
            self._step()  # the previous frame must enter the state before this one
        if frame is self._last_frame:
            # No new camera frame: one more time-step of the same frame, as the window
            # pilot's ring does (`FrameRing.push_again`); the buffer already holds it.
            self._pending = True
            self._pushed += 1
            return
        step = None if self._last_sequence is None else frame.sequence - self._last_sequence
        # step 0: the same frame again as a new object (a source that re-creates it): a new
        # time-step of the same picture, as the window pilot takes it, not a gap.
        if step is not None and step != 0 and not 0 < step <= self.max_sequence_step:
            self.gap_resets += 1
            self.reset()
        self._check_depth(frame)
        planes = self._prepared_planes(frame)
        if planes is None:
            preprocess_frame(frame.rgb, frame.depth, self.contract.input, out=self._frame)
        else:
            copy_holding_gil(self._frame, planes)
        self._last_frame = frame
        self._last_sequence = frame.sequence
        if self.pad_with_first_frame and self._pushed == 0:
            # DonkeyCar pads its window with copies of the first frame.
            for _ in range(self.warmup_frames - 1):
                self._step()
            self._pushed = self.warmup_frames - 1
        self._pending = True
        self._pushed += 1

    @property
    def ready(self) -> bool:
        return self._pushed >= self.warmup_frames

    @property
    def frames_pushed(self) -> int:
        """Frames pushed since the last reset (the warm-up count)."""
        return self._pushed

    def infer(self) -> tuple[float, float]:
        if not self.ready:
            raise RuntimeError(
                f"infer() during warm-up: {self._pushed} of {self.warmup_frames} frames"
            )
        if self._pending:
            self._step()
        return self._controls(self._controls_out)

    def inference_feeds(self) -> dict[str, np.ndarray]:
        """Copies of the inputs the network gets for the pending frame (the frame and the
        state it reads), so that calibration and parity checks (mac-export --quantize) see
        exactly what the loop feeds it. Only between a `push` and the step it defers."""
        if not self._pending:
            raise RuntimeError("inference_feeds() needs a pushed frame the network has not run on")
        feeds = {self.contract.input.name: self._frame_view.copy()}
        for state, value in zip(self.contract.states, self._states[self._current], strict=True):
            feeds[state.input] = value.copy()
        return feeds

    def _step(self) -> None:
        """Run the network on the pending frame and the current state; swap the copies."""
        self._pending = False
        try:
            self.session.run_with_iobinding(self._bindings[self._current])
        except Exception:
            self.reset()
            raise
        self._current ^= 1
        self.steps += 1

    # --- start-up ------------------------------------------------------------------------
    def warm_up(self, runs: int = WARMUP_RUNS) -> None:
        """Run the graph a few times on a zero frame and zero state so the first real tick
        is not slow; leaves the pilot reset (nothing pushed)."""
        self._frame.fill(0.0)
        for _ in range(runs):
            self.session.run_with_iobinding(self._bindings[self._current])
        if runs:
            self.warmup_finite = all(math.isfinite(v) for v in self._controls_out.reshape(-1)[:2])
        for copy in self._states:
            for value in copy:
                value.fill(0.0)
        self._current = 0
        resets = self.resets
        self.reset()
        self.resets = resets

    def describe(self) -> dict[str, Any]:
        return {
            **super().describe(),
            # the window the stream reproduces (its input's own seq_len is 1)
            "seq_len": int(self.contract.arch.kwargs.get("seq_len", self.contract.input.seq_len)),
            "warmup_frames": self.warmup_frames,
            "states": len(self.contract.states),
            "resets": self.resets,
            "gap_resets": self.gap_resets,
            "steps": self.steps,
        }
