"""An exported fp32 pilot -> an INT8 pilot, calibrated on a tub and checked against its twin.

`quantize_pilot(fp32.onnx, output, calibration_tub)` is `mac-export ... --quantize int8`:

1. onnxruntime's quantization pre-processing (`quant_pre_process`: shape inference and the
   hardware-independent graph optimisations, e.g. batch norm folded into convolutions);
2. static quantization (`quantize_static`) in QDQ form, calibrated with the feeds the
   runtime's own pilot makes from the tub's first `frames` records (`export.calibration`);
3. the contract: `precision = "int8"`, contract format 2, and the calibration's provenance
   (tub identity, frames, settings, the fp32 model's sha256, the parity figures);
4. parity: the fp32 and INT8 files, each loaded as the car loads it, driven side by side
   on the held-out records; max |diff| of steering or throttle above `atol` fails;
5. only then the file is moved into place (a temporary file beside it, renamed).

The settings were chosen by measurement on the shipped pilot (docs/int8.md): weights int8
in a 7-bit range (no saturation on x86 CPUs without VNNI) per output channel, activations
uint8 with MinMax ranges, and the dense head (the first Gemm/MatMul and everything after
it) left in fp32: quantizing the output layer clipped
steering to the calibration's range and cost up to 0.14 of steering on held-out frames,
while the convolutions carry almost all of the work.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from export.calibration import (
    Int8Parity,
    PilotCalibrationReader,
    TubPlayback,
    check_split,
    parity_on_held_out,
)
from export.onnx_export import file_sha256, writable_temporary, write_and_read_back
from mac_runtime.contract import CONTRACT_FORMAT, ModelContract, contract_metadata
from mac_runtime.errors import UserError
from mac_runtime.pilot import ContractPilot, load_pilot

PRECISION = "int8"
DEFAULT_CALIBRATION_FRAMES = 300  # 15 s of driving at 20 Hz
# max |fp32 - int8| of steering or throttle (units of the [-1, 1] command) on held-out
# windows; from measurement on the shipped pilot (docs/int8.md, "The tolerance").
DEFAULT_INT8_ATOL = 0.05
MAX_INT8_ATOL = 2.0  # the whole command range: beyond it the check checks nothing
DENSE_OPS = ("Gemm", "MatMul")
# 7-bit weights: x86 CPUs without VNNI (AVX2, AVX-512F) multiply uint8 activations by int8
# weights in pairs summed into a saturating int16 (vpmaddubsw), which overflows with full
# 8-bit weights and wrecks the outputs; one bit less fits the sum. An exported pilot runs on
# whichever CPU the car has, so every export takes the safe range (onnxruntime's
# `reduce_range`; the saturation is described in OpenVINO's "Saturation (overflow) issue"
# note). docs/int8.md has the parity with and without it on such a CPU.
REDUCE_RANGE = True
SETTINGS: dict[str, Any] = {
    "format": "QDQ",
    "weights": "int8 (7-bit range), per output channel",
    "activations": "uint8",
    "calibration": "MinMax",
    "fp32_nodes": "the dense head (first Gemm/MatMul on)",
}
# No CalibMaxIntermediateOutputs: in onnxruntime 1.32 it drops the buffered ranges instead
# of merging them (microsoft/onnxruntime#18893); MinMax keeps only two reductions per tensor
# and window, so memory stays small without it.
LATENCY_RUNS = 30


@dataclass(frozen=True)
class QuantizeResult:
    path: Path
    contract: ModelContract
    parity: Int8Parity
    atol: float
    calibration_windows: int
    file_bytes: int
    fp32_bytes: int
    fp32_ms: float  # median onnxruntime latency on a held-out feed, same machine, same run
    int8_ms: float
    threads: int
    resized_from: tuple[int, int] | None  # the tub's frame size when it is not the model's


def int8_output_path(source: Path) -> Path:
    """The default output: `pilot.onnx` -> `pilot_int8.onnx` beside it."""
    return source.with_name(f"{source.stem}_{PRECISION}.onnx")


def dense_head_nodes(model: onnx.ModelProto) -> list[str]:
    """Names of the nodes from the first dense layer (Gemm/MatMul) on, which stay fp32."""
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in model.graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    chosen: dict[str, None] = {}
    pending = [node for node in model.graph.node if node.op_type in DENSE_OPS]
    while pending:
        node = pending.pop()
        if node.name in chosen:
            continue
        chosen[node.name] = None
        for output in node.output:
            pending.extend(consumers.get(output, ()))
    return list(chosen)


@contextlib.contextmanager
def quiet_quantizer() -> Iterator[None]:
    """onnxruntime's quantizer logs per-tensor notes on the root logger; keep the summary
    readable (errors still raise)."""
    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        yield
    finally:
        logging.disable(previous)


def _first_line(error: Exception) -> str:
    return (str(error).strip().splitlines() or [type(error).__name__])[0][:200]


def static_int8(fp32: str | Path, output: str | Path, reader: CalibrationDataReader) -> None:
    """Pre-process and statically quantize the ONNX graph in the file `fp32` into `output`
    with this module's settings, calibrated on the feeds `reader` gives. UserError (one line)
    when onnxruntime's tools fail. The contract is not touched: callers stamp it."""
    with tempfile.TemporaryDirectory(prefix="mac_int8_") as scratch:
        prepared = Path(scratch) / "prepared.onnx"
        try:
            with quiet_quantizer():
                quant_pre_process(str(fp32), str(prepared))
        except Exception as error:  # noqa: BLE001 - shape inference and optimiser errors vary
            raise UserError(f"quantization pre-processing failed: {_first_line(error)}") from None
        model = onnx.load(str(prepared))
        for number, node in enumerate(model.graph.node):
            if not node.name:  # nodes are excluded by name
                node.name = f"node_{number}"
        onnx.save(model, str(prepared))
        try:
            with quiet_quantizer():
                quantize_static(
                    str(prepared),
                    str(output),
                    reader,
                    quant_format=QuantFormat.QDQ,
                    per_channel=True,
                    reduce_range=REDUCE_RANGE,
                    activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8,
                    calibrate_method=CalibrationMethod.MinMax,
                    nodes_to_exclude=dense_head_nodes(model),
                )
        except UserError:
            raise
        except Exception as error:  # noqa: BLE001 - the quantizer's failures are many
            raise UserError(f"static quantization failed: {_first_line(error)}") from None


def quantize_graph(
    fp32_path: Path, pilot: ContractPilot, playback: TubPlayback, frames: int, progress: bool
) -> tuple[onnx.ModelProto, int]:
    """The INT8 graph of the model at `fp32_path`, calibrated with the feeds `pilot` (the
    same model, loaded as the runtime loads it) makes from the tub's first `frames` records;
    and the number of calibration windows."""
    reader = PilotCalibrationReader(pilot, playback, frames, progress)
    with tempfile.TemporaryDirectory(prefix="mac_int8_") as scratch:
        quantized = Path(scratch) / "quantized.onnx"
        static_int8(fp32_path, quantized, reader)
        return onnx.load(str(quantized)), reader.windows


def int8_contract(
    fp32: ModelContract, provenance: dict[str, Any], parity: Int8Parity | None
) -> ModelContract:
    """The fp32 model's contract, made INT8 (format 2) with the calibration's provenance."""
    calibration = dict(provenance)
    if parity is not None:
        calibration["parity"] = parity.to_dict()
    return dataclasses.replace(
        fp32,
        precision=PRECISION,
        format=CONTRACT_FORMAT,
        provenance={**fp32.provenance, "calibration": calibration},
    )


def paired_median_ms(
    first: onnxruntime.InferenceSession,
    second: onnxruntime.InferenceSession,
    feeds: dict[str, np.ndarray],
    runs: int = LATENCY_RUNS,
) -> tuple[float, float]:
    """Median ms of each session on `feeds`, timed alternately so both see the same load."""
    timings: tuple[list[int], list[int]] = ([], [])
    for round_number in range(runs + 3):
        for session, bucket in ((first, timings[0]), (second, timings[1])):
            started = time.perf_counter_ns()
            session.run(None, feeds)
            if round_number >= 3:  # the first runs pay for memory planning
                bucket.append(time.perf_counter_ns() - started)
    return float(np.median(timings[0])) / 1e6, float(np.median(timings[1])) / 1e6


def check_quantize_options(frames: int, atol: float) -> None:
    if frames < 1:
        raise UserError(f"--calibration-frames {frames}: must be >= 1")
    if not 0.0 < atol <= MAX_INT8_ATOL:  # NaN too
        raise UserError(
            f"--int8-atol {atol}: use a value in (0, {MAX_INT8_ATOL:g}] (a command difference)"
        )


def quantize_pilot(
    fp32_path: str | Path,
    output: str | Path,
    calibration_tub: str | Path,
    *,
    frames: int = DEFAULT_CALIBRATION_FRAMES,
    atol: float = DEFAULT_INT8_ATOL,
    threads: int = 1,
    progress: bool = False,
    fp32_name: str | None = None,
) -> QuantizeResult:
    """Quantize the exported fp32 pilot at `fp32_path` to `output`, or raise UserError and
    leave no file. `fp32_name` names the fp32 model in the provenance (default: its file
    name)."""
    check_quantize_options(frames, atol)
    fp32_path, output = Path(fp32_path), Path(output)
    if output.resolve() == fp32_path.resolve():
        raise UserError(f"{output}: is the fp32 model itself; give another -o path")
    fp32_pilot = load_pilot(fp32_path, threads=threads, resize=True)
    contract = fp32_pilot.contract
    if contract.precision != "fp32":
        raise UserError(f"{fp32_path}: is already {contract.precision}; give the fp32 model")
    playback = TubPlayback(calibration_tub)
    playback.check_pilot(fp32_pilot)
    held_out = check_split(playback, fp32_pilot, frames)
    spec = contract.input
    resized = None if playback.frame_size == (spec.height, spec.width) else playback.frame_size
    graph, windows = quantize_graph(fp32_path, fp32_pilot, playback, frames, progress)
    provenance = {
        **playback.identity(),
        "calibration_frames": frames,
        "calibration_windows": windows,
        "held_out_from": frames,
        "settings": SETTINGS,
        "fp32_model": fp32_name or fp32_path.name,
        "fp32_sha256": file_sha256(fp32_path),
        "atol": atol,
        "onnxruntime_version": onnxruntime.__version__,
        "onnx_version": onnx.__version__,
    }
    temporary = writable_temporary(output)
    try:
        draft = int8_contract(contract, provenance, None)
        onnx.helper.set_model_props(graph, contract_metadata(draft))
        write_and_read_back(temporary, graph.SerializeToString(), draft, output)
        int8_pilot = load_pilot(temporary, threads=threads, resize=True)
        parity, sample = parity_on_held_out(
            fp32_pilot, int8_pilot, playback, frames, held_out, progress
        )
        if not parity.worst <= atol:
            raise UserError(
                f"int8 parity check failed: max |fp32 - int8| steering {parity.steering_max:.3g}"
                f", throttle {parity.throttle_max:.3g} > --int8-atol {atol:g} over "
                f"{parity.windows} held-out windows; calibrate on more varied driving "
                "(--calibration-frames, a longer tub) or keep the fp32 model"
            )
        fp32_ms, int8_ms = paired_median_ms(fp32_pilot.session, int8_pilot.session, sample)
        stamped = int8_contract(contract, provenance, parity)
        onnx.helper.set_model_props(graph, contract_metadata(stamped))
        write_and_read_back(temporary, graph.SerializeToString(), stamped, output)
        size = temporary.stat().st_size
        os.replace(temporary, output)
    except UserError as error:
        raise UserError(f"{fp32_path}: {error}; nothing written") from None
    finally:
        temporary.unlink(missing_ok=True)
    return QuantizeResult(
        path=output,
        contract=stamped,
        parity=parity,
        atol=atol,
        calibration_windows=windows,
        file_bytes=size,
        fp32_bytes=fp32_path.stat().st_size,
        fp32_ms=fp32_ms,
        int8_ms=int8_ms,
        threads=threads,
        resized_from=resized,
    )


def quantize_summary(result: QuantizeResult) -> str:
    """What `mac-export --quantize int8` prints."""
    contract = result.contract
    spec = contract.input
    calibration = contract.provenance["calibration"]
    parity = result.parity
    resized = ""
    if result.resized_from is not None:
        height, width = result.resized_from
        resized = f", {height}x{width} frames resized to {spec.height}x{spec.width}"
    speedup = result.fp32_ms / result.int8_ms if result.int8_ms > 0 else float("nan")
    lines = [
        f"wrote       {result.path}  ({result.file_bytes / 1e6:.2f} MB, fp32 "
        f"{result.fp32_bytes / 1e6:.2f} MB; from {calibration['fp32_model']})",
        f"precision   int8 (QDQ: {SETTINGS['weights']} weights, {SETTINGS['activations']} "
        f"activations, {SETTINGS['fp32_nodes']} fp32), {contract.mode} mode",
        f"calibration {result.calibration_windows} windows from the first "
        f"{calibration['calibration_frames']} frames of {calibration['tub']}{resized}",
        f"parity      {parity.windows} held-out windows: steering max |diff| "
        f"{parity.steering_max:.4f} mean {parity.steering_mean:.4f}, throttle max "
        f"{parity.throttle_max:.4f} mean {parity.throttle_mean:.4f} (atol {result.atol:g})",
        f"latency     median fp32 {result.fp32_ms:.2f} ms, int8 {result.int8_ms:.2f} ms "
        f"({speedup:.2f}x; onnxruntime, {result.threads} thread"
        f"{'s' if result.threads > 1 else ''}, this machine)",
    ]
    return "\n".join(lines)
