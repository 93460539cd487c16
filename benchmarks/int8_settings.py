"""Which static-INT8 settings keep a pilot driving like its fp32 twin, and what they gain.

    .venv/bin/python benchmarks/int8_settings.py --tub TUB [--model models/pilot.onnx]
        [--calibration-frames 300] [--runs 40]

For each combination of: the dense head in fp32 or int8, weights per output channel or per
tensor, weights in 8 bits or 7 (`reduce_range`), activations uint8 or int8, MinMax or
Percentile ranges, the model is quantized in QDQ form, calibrated on the tub's first
frames through the runtime's own pilot
(`export.calibration`, as `mac-export --quantize int8` does), and checked on the held-out
rest: max and mean |fp32 - int8| of steering and throttle, and the speedup (fp32 / int8
median onnxruntime latency on one thread, timed alternately on a held-out window). The
settings `mac-export --quantize int8` uses (`export.quantize.SETTINGS`) came from this
table (docs/int8.md).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import sys
import tempfile
from pathlib import Path

import onnx
from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from export.calibration import (  # noqa: E402
    PilotCalibrationReader,
    TubPlayback,
    check_split,
    parity_on_held_out,
)
from export.quantize import dense_head_nodes, paired_median_ms, quiet_quantizer  # noqa: E402
from mac_runtime.cpu_features import read_int8_support  # noqa: E402
from mac_runtime.pilot import load_pilot  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tub", type=Path, required=True, help="calibration tub")
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "pilot.onnx")
    parser.add_argument("--calibration-frames", type=int, default=300)
    parser.add_argument("--runs", type=int, default=40, help="timed runs per latency")
    options = parser.parse_args(argv)
    fp32 = load_pilot(options.model, resize=True)
    playback = TubPlayback(options.tub)
    frames = options.calibration_frames
    held_out = check_split(playback, fp32, frames)
    print(
        f"{options.model.name} on {playback.path.name}: {playback.records} frames, calibrated "
        f"on the first {frames}, {held_out} held-out windows; {read_int8_support().describe()}"
    )
    header = (
        f"{'head':<5} {'weights':<12} {'bits':<4} {'activations':<11} {'ranges':<10} | "
        f"{'steering max':>12} "
        f"{'mean':>7} | {'throttle max':>12} {'mean':>7} | {'speedup':>7}"
    )
    print(header + "\n" + "-" * len(header))
    with tempfile.TemporaryDirectory(prefix="mac_int8_settings_") as scratch:
        prepared = Path(scratch) / "prepared.onnx"
        quantized = Path(scratch) / "quantized.onnx"
        with quiet_quantizer():
            quant_pre_process(str(options.model), str(prepared))
        head = dense_head_nodes(onnx.load(str(prepared)))
        combinations = itertools.product(
            (True, False),
            (True, False),
            (True, False),  # 7-bit weights (reduce_range): no saturation without VNNI
            (QuantType.QUInt8, QuantType.QInt8),
            (CalibrationMethod.MinMax, CalibrationMethod.Percentile),
        )
        for head_fp32, per_channel, reduce_range, activations, ranges in combinations:
            reader = PilotCalibrationReader(fp32, playback, frames, progress=False)
            # the Percentile calibrator prints its progress on stdout
            with quiet_quantizer(), contextlib.redirect_stdout(io.StringIO()):
                quantize_static(
                    str(prepared),
                    str(quantized),
                    reader,
                    quant_format=QuantFormat.QDQ,
                    per_channel=per_channel,
                    reduce_range=reduce_range,
                    activation_type=activations,
                    weight_type=QuantType.QInt8,
                    calibrate_method=ranges,
                    nodes_to_exclude=head if head_fp32 else None,
                )
            int8 = load_pilot(quantized, resize=True)
            parity, sample = parity_on_held_out(fp32, int8, playback, frames, held_out, False)
            fp32_ms, int8_ms = paired_median_ms(fp32.session, int8.session, sample, options.runs)
            print(
                f"{'fp32' if head_fp32 else 'int8':<5} "
                f"{'per channel' if per_channel else 'per tensor':<12} "
                f"{7 if reduce_range else 8:<4} "
                f"{'uint8' if activations is QuantType.QUInt8 else 'int8':<11} {ranges.name:<10} "
                f"| {parity.steering_max:>12.4f} {parity.steering_mean:>7.4f} "
                f"| {parity.throttle_max:>12.4f} {parity.throttle_mean:>7.4f} "
                f"| {fp32_ms / int8_ms:>7.2f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
