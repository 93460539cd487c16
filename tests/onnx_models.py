"""Tiny real ONNX pilots for tests, built with `onnx.helper`, each carrying a real
ModelContract under CONTRACT_KEY.

The models compute something a test can predict from the frames it feeds:

- steering = 2 * mean(channel `channel` of the normalised input) - 1, over the whole
  window or over one time-step (`steering_time`), so a test that knows the frames knows
  the steering; throttle = a constant.
- `nan_above`: steering becomes NaN whenever that mean exceeds the threshold, so a test
  can make the pilot misbehave on chosen frames.

Window mode, layouts NTCHW and NCTHW. Small sizes by default (12 x 16) so sessions load
in milliseconds.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from mac_runtime.contract import (
    ArchSpec,
    ModelContract,
    OutputSpec,
    contract_metadata,
    make_input_spec,
)

OPSET = 17
IR_VERSION = 8  # old enough for every onnxruntime >= 1.17


def make_contract(
    layout: str = "NTCHW",
    seq_len: int = 3,
    channels: str = "rgbd",
    height: int = 12,
    width: int = 16,
    input_name: str = "frames",
    output_name: str = "controls",
    depth_clip_m: tuple[float, float] = (0.0, 10.0),
) -> ModelContract:
    return ModelContract(
        arch=ArchSpec(name="test_mean_channel", kwargs={"layout": layout}),
        input=make_input_spec(
            layout, seq_len, channels, height, width, input_name, depth_clip_m=depth_clip_m
        ),
        outputs=OutputSpec(tensor=output_name),
        mode="window",
        provenance={"source": "tests/onnx_models.py"},
    )


def _constant(name: str, value: np.ndarray) -> onnx.NodeProto:
    return helper.make_node(
        "Constant", [], [name], value=numpy_helper.from_array(np.asarray(value), name)
    )


def build_mean_channel_model(
    contract: ModelContract,
    channel: int = 0,
    throttle: float = 0.25,
    steering_time: int | None = None,
    nan_above: float | None = None,
    input_shape: tuple[int, ...] | None = None,
    embed_contract: bool = True,
) -> onnx.ModelProto:
    """The model described in the module docstring. `input_shape` declares a different
    input shape than the contract's (to test the start-up check); `embed_contract=False`
    leaves the metadata out."""
    spec = contract.input
    channel_axis = 2 if spec.layout == "NTCHW" else 1
    time_axis = 1 if spec.layout == "NTCHW" else 2
    declared = list(input_shape if input_shape is not None else spec.shape)
    nodes = [
        _constant("channel_index", np.array(channel, dtype=np.int64)),
        helper.make_node("Gather", [spec.name, "channel_index"], ["picked"], axis=channel_axis),
    ]
    selected = "picked"
    if steering_time is not None:
        # After Gather removed the channel axis, the time axis of NCTHW moved to 1.
        axis = time_axis if channel_axis > time_axis else time_axis - 1
        nodes += [
            _constant("time_index", np.array(steering_time, dtype=np.int64)),
            helper.make_node("Gather", ["picked", "time_index"], ["picked_time"], axis=axis),
        ]
        selected = "picked_time"
    nodes += [
        helper.make_node("ReduceMean", [selected], ["mean"], keepdims=0),
        _constant("two", np.array(2.0, dtype=np.float32)),
        _constant("one", np.array(1.0, dtype=np.float32)),
        helper.make_node("Mul", ["mean", "two"], ["twice"]),
        helper.make_node("Sub", ["twice", "one"], ["steering_value"]),
    ]
    steering = "steering_value"
    if nan_above is not None:
        nodes += [
            _constant("threshold", np.array(nan_above, dtype=np.float32)),
            _constant("nan", np.array(np.nan, dtype=np.float32)),
            helper.make_node("Greater", ["mean", "threshold"], ["too_bright"]),
            helper.make_node("Where", ["too_bright", "nan", "steering_value"], ["steering_or_nan"]),
        ]
        steering = "steering_or_nan"
    nodes += [
        _constant("shape_1x1", np.array([1, 1], dtype=np.int64)),
        helper.make_node("Reshape", [steering, "shape_1x1"], ["steering_column"]),
        _constant("throttle_column", np.array([[throttle]], dtype=np.float32)),
        helper.make_node(
            "Concat", ["steering_column", "throttle_column"], [contract.outputs.tensor], axis=1
        ),
    ]
    graph = helper.make_graph(
        nodes,
        "mean_channel_pilot",
        [helper.make_tensor_value_info(spec.name, TensorProto.FLOAT, declared)],
        [helper.make_tensor_value_info(contract.outputs.tensor, TensorProto.FLOAT, [1, 2])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    if embed_contract:
        helper.set_model_props(model, contract_metadata(contract))
    onnx.checker.check_model(model)
    return model


def write_model(model: onnx.ModelProto, path: str | Path) -> Path:
    path = Path(path)
    path.write_bytes(model.SerializeToString())
    return path


def mean_channel_model(
    path: str | Path,
    layout: str = "NTCHW",
    seq_len: int = 3,
    channels: str = "rgbd",
    height: int = 12,
    width: int = 16,
    **options: object,
) -> Path:
    """Write a mean-channel pilot to `path` and return the path. `options` go to
    build_mean_channel_model (channel, throttle, steering_time, nan_above, ...)."""
    contract = make_contract(layout, seq_len, channels, height, width)
    return write_model(build_mean_channel_model(contract, **options), path)  # type: ignore[arg-type]


def nan_model(path: str | Path, **options: object) -> Path:
    """A pilot whose steering is always NaN (threshold below any mean)."""
    return mean_channel_model(path, nan_above=-1.0, **options)  # type: ignore[arg-type]


def model_with_contract(path: str | Path, contract: ModelContract, **options: object) -> Path:
    return write_model(build_mean_channel_model(contract, **options), path)  # type: ignore[arg-type]


def with_input(contract: ModelContract, **changes: object) -> ModelContract:
    """A copy of `contract` with some input fields changed."""
    return replace(contract, input=replace(contract.input, **changes))


def expected_steering(normalised_channel_mean: float) -> float:
    """What the mean-channel model answers for a given mean of its channel."""
    return 2.0 * normalised_channel_mean - 1.0
