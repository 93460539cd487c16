"""INT8 pilots: `mac-export --quantize int8`, the contract's precision, parity on held-out
windows of the calibration tub, and the shipped pilot, quantized, lapping mini_monaco."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.calibration import PilotCalibrationReader, TubPlayback, parity_on_held_out
from export.cli import main as export_main
from export.onnx_export import file_sha256
from export.quantize import DEFAULT_INT8_ATOL, dense_head_nodes
from mac_runtime.contract import (
    CONTRACT_FORMAT,
    CONTRACT_KEY,
    ContractError,
    ModelContract,
    read_contract,
)
from mac_runtime.pilot import load_pilot
from sim_harness.cli import main as sil_main
from tests.onnx_models import mean_channel_model
from tests.runtime_fixtures import frame_value, write_replay_tub
from tests.test_export import write_checkpoint

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "models" / "pilot.onnx"
SHIPPED_INT8 = ROOT / "models" / "pilot_int8.onnx"
TUB_FRAMES = 400  # 20 s of mini_monaco: 300 calibrate, 98 held-out windows
STREAM_FRAMES = 140


def record(path: Path, frames: int, seed: int = 0) -> Path:
    """A mini_monaco tub at the shipped pilot's 48 x 64, driven by the expert with noise."""
    status = sil_main(
        ["record", "--track", "mini_monaco", "--frames", str(frames), "--width", "64",
         "--height", "48", "--noise", "0.1", "--seed", str(seed), "--out", str(path), "--quiet"]
    )  # fmt: skip
    assert status == 0
    return path


@pytest.fixture(scope="module")
def monaco_tub(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(tmp_path_factory.mktemp("int8") / "monaco", TUB_FRAMES)


@pytest.fixture(scope="module")
def int8_pilot(monaco_tub: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    output = tmp_path_factory.mktemp("int8_model") / "pilot_int8.onnx"
    args = [str(SHIPPED), "--quantize", "int8", "--calibration-data", str(monaco_tub)]
    status = export_main([*args, "-o", str(output)])
    assert status == 0 and output.is_file()
    return output


def export(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    capsys.readouterr()  # what ran before (recording a tub)
    status = export_main(args)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


# --- the contract ---------------------------------------------------------------------------
def test_format_1_reads_as_fp32_and_int8_needs_format_2() -> None:
    # a format-1 document (what files exported before `precision` carry): the shipped
    # pilot's contract with the format set back and no precision
    document = json.loads(read_contract(SHIPPED).to_json())
    document["format"] = 1
    document.pop("precision")
    shipped = ModelContract.from_json(json.dumps(document))
    assert shipped.format == 1 and shipped.precision == "fp32"
    again = ModelContract.from_json(shipped.to_json())  # re-serialised: still readable
    assert again == shipped
    int8 = dataclasses.replace(shipped, precision="int8", format=CONTRACT_FORMAT)
    assert ModelContract.from_json(int8.to_json()).precision == "int8"
    document = json.loads(int8.to_json())
    for changes, field in (
        ({"format": 1}, "precision"),
        ({"precision": "INT8"}, "precision"),
        ({"precision": 8}, "precision"),
        ({"format": 3}, "format"),
        ({"format": True}, "format"),
    ):
        with pytest.raises(ContractError, match=f"'{field}'"):
            ModelContract.from_dict({**document, **changes})


# --- mac-export --quantize int8 on the shipped pilot ------------------------------------------
def test_shipped_pilot_quantized_carries_its_precision_and_provenance(
    int8_pilot: Path, monaco_tub: Path
) -> None:
    path = int8_pilot
    contract = read_contract(path)
    assert contract.precision == "int8" and contract.format == CONTRACT_FORMAT
    fp32 = read_contract(SHIPPED)
    assert (contract.input, contract.outputs, contract.mode) == (fp32.input, fp32.outputs, "window")
    calibration = contract.provenance["calibration"]
    assert calibration["tub"].startswith("monaco@") and calibration["tub_records"] == TUB_FRAMES
    assert calibration["calibration_frames"] == 300 and calibration["calibration_windows"] == 298
    assert calibration["fp32_sha256"] == file_sha256(SHIPPED)
    parity = calibration["parity"]
    assert parity["windows"] == TUB_FRAMES - 300 - 2
    for output in ("steering", "throttle"):
        worst, mean = parity[f"{output}_max_abs_diff"], parity[f"{output}_mean_abs_diff"]
        assert 0.0 < mean <= worst <= calibration["atol"] == DEFAULT_INT8_ATOL
    assert contract.provenance["checkpoint_sha256"] == fp32.provenance["checkpoint_sha256"]
    # The convolutions run in int8 (QDQ around them), the dense head in fp32.
    graph = onnx.load(str(path)).graph
    ops = [node.op_type for node in graph.node]
    assert ops.count("QuantizeLinear") > 5 and "DequantizeLinear" in ops
    producers = {output: node for node in graph.node for output in node.output}
    for node in graph.node:
        if node.op_type == "Conv":
            assert producers[node.input[1]].op_type == "DequantizeLinear"  # int8 weights
        if node.op_type == "Gemm":
            assert node.input[1] in {init.name for init in graph.initializer}  # fp32 weights
    assert_seven_bit_weights(path)
    # The car loads it like any pilot and says what it is.
    pilot = load_pilot(path)
    assert pilot.describe()["precision"] == "int8"


def test_quantized_shipped_pilot_laps_mini_monaco(int8_pilot: Path) -> None:
    """The INT8 twin drives like the fp32 pilot: 10 laps, lockstep, serial bridge and the
    firmware emulator (what `mac-sil eval --laps 10` runs)."""
    from sim_harness.harness import EvalSettings, load_model_pilot, run_evaluation

    path = int8_pilot
    result = run_evaluation(
        EvalSettings(track="mini_monaco", laps=10, bridge="emu+serial://"), load_model_pilot(path)
    )
    metrics = result.metrics
    assert metrics.laps_completed == 10 and metrics.ended_by == "laps"
    assert metrics.deviations == 0


def assert_seven_bit_weights(path: Path) -> None:
    """Weights in the 7-bit range (export.quantize.REDUCE_RANGE), so that no x86 CPU
    without VNNI saturates the 16-bit sums of its int8 kernels."""
    graph = onnx.load(str(path)).graph
    weights = [
        numpy_helper.to_array(init)
        for init in graph.initializer
        if init.data_type == onnx.TensorProto.INT8 and int(np.prod(init.dims)) > 16
    ]
    assert weights and max(int(np.abs(w.astype(np.int16)).max()) for w in weights) <= 64


def test_the_shipped_int8_pilot_is_the_twin_of_the_shipped_pilot() -> None:
    """models/pilot_int8.onnx (docs/int8.md, "The shipped INT8 pilot") was made from the
    models/pilot.onnx beside it; after a new fp32 pilot, it must be made again."""
    contract = read_contract(SHIPPED_INT8)
    calibration = contract.provenance["calibration"]
    assert contract.precision == "int8" and calibration["fp32_model"] == SHIPPED.name
    assert calibration["fp32_sha256"] == file_sha256(SHIPPED), (
        "models/pilot.onnx changed: rebuild models/pilot_int8.onnx (docs/int8.md)"
    )
    assert calibration["parity"]["windows"] >= 100
    assert (
        max(
            calibration["parity"]["steering_max_abs_diff"],
            calibration["parity"]["throttle_max_abs_diff"],
        )
        <= calibration["atol"]
    )
    assert load_pilot(SHIPPED_INT8).describe()["precision"] == "int8"
    assert_seven_bit_weights(SHIPPED_INT8)


def test_parity_above_atol_fails_and_writes_nothing(
    monaco_tub: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / "strict.onnx"
    status, _, err = export(
        [str(SHIPPED), "--quantize", "int8", "--calibration-data", str(monaco_tub),
         "--int8-atol", "1e-5", "-o", str(output)],
        capsys,
    )  # fmt: skip
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1
    assert "int8 parity check failed" in lines[-1] and "nothing written" in lines[-1]
    assert list(tmp_path.iterdir()) == []  # no output, no temporary file left


# --- calibration and parity, on models whose answers are known ----------------------------
def test_calibration_feeds_are_the_runtime_windows(tmp_path: Path) -> None:
    tub = write_replay_tub(tmp_path / "flat", frames=12, depth_m=2.5)
    model = mean_channel_model(tmp_path / "mean.onnx", layout="NCTHW", seq_len=3)
    pilot = load_pilot(model)
    reader = PilotCalibrationReader(pilot, TubPlayback(tub), frames=8, progress=False)
    feeds = []
    while (feed := reader.get_next()) is not None:
        feeds.append(feed["frames"])
    assert len(feeds) == reader.windows == 8 - 2  # the first two frames only fill the window
    for first, window in enumerate(feeds):
        assert window.shape == (1, 4, 3, 12, 16)
        for step in range(3):
            expected_rgb = np.float32(frame_value(first + step)) * np.float32(1 / 255)
            assert np.all(window[0, :3, step] == expected_rgb)
            assert np.allclose(window[0, 3, step], 0.25)  # 2.5 m of 10 m


def test_parity_reports_the_differences_of_the_outputs(tmp_path: Path) -> None:
    tub = write_replay_tub(tmp_path / "flat", frames=30)
    one = load_pilot(mean_channel_model(tmp_path / "a.onnx", throttle=0.25, seq_len=3))
    other = load_pilot(mean_channel_model(tmp_path / "b.onnx", throttle=0.5, seq_len=3))
    parity, sample = parity_on_held_out(one, other, TubPlayback(tub), 10, 100, False)
    assert parity.windows == 30 - 10 - 2
    assert parity.steering_max == parity.steering_mean == 0.0
    assert parity.throttle_max == pytest.approx(0.25) and parity.throttle_mean == pytest.approx(
        0.25
    )
    assert sample["frames"].shape == one.contract.input.shape


def test_the_dense_head_stays_fp32() -> None:
    def node(op: str, inputs: list[str], output: str) -> onnx.NodeProto:
        return helper.make_node(op, inputs, [output], name=output)

    graph = helper.make_graph(
        [
            node("Conv", ["x", "w"], "c"),
            node("Relu", ["c"], "r"),
            node("Flatten", ["r"], "f"),
            node("Gemm", ["f", "g1"], "d1"),
            node("LeakyRelu", ["d1"], "l1"),
            node("Gemm", ["l1", "g2"], "y"),
            node("Relu", ["r"], "side"),  # from the body, not after a dense layer
        ],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, 4, 4])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2])],
    )
    assert sorted(dense_head_nodes(helper.make_model(graph))) == ["d1", "l1", "y"]


# --- window and stream checkpoints ------------------------------------------------------------
@pytest.mark.parametrize(("arch", "mode"), [("cnn3d", "window"), ("rnn_gru", "stream")])
def test_checkpoints_quantize_in_both_modes(
    arch: str, mode: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tub = record(tmp_path / "tub", STREAM_FRAMES, seed=4)
    checkpoint = tmp_path / "model.pt"
    write_checkpoint(checkpoint, arch, height=48, width=64)
    output = tmp_path / f"{arch}_{mode}_int8.onnx"
    status, out, err = export(
        [str(checkpoint), "--mode", mode, "--quantize", "int8", "--calibration-data", str(tub),
         "--calibration-frames", "100", "-o", str(output)],
        capsys,
    )  # fmt: skip
    assert status == 0, err
    assert out.startswith("fp32        exported from model.pt") and "parity      " in out
    contract = read_contract(output)
    assert (contract.mode, contract.precision) == (mode, "int8")
    assert contract.provenance["calibration"]["fp32_model"] == "model.pt (fp32 export)"
    assert contract.provenance["checkpoint_sha256"] == file_sha256(checkpoint)
    assert sorted(path.name for path in tmp_path.iterdir()) == sorted(
        ["tub", "model.pt", output.name]
    )  # the fp32 export was temporary
    pilot = load_pilot(output)
    assert pilot.describe()["precision"] == "int8" and pilot.describe()["mode"] == mode


# --- usage errors ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["{model}", "--quantize", "int8"], "needs --calibration-data"),
        (["{model}"], "is an exported model"),
        (["{model}", "--calibration-data", "{tub}"], "applies to --quantize int8 only"),
        (["{model}", "--int8-atol", "0.2"], "applies to --quantize int8 only"),
        (["{model}", "--quantize", "int4", "--calibration-data", "{tub}"], "invalid choice"),
        (
            ["{model}", "--quantize", "int8", "--calibration-data", "{tub}", "--int8-atol", "nan"],
            "--int8-atol nan",
        ),
        (
            ["{model}", "--quantize", "int8", "--calibration-data", "{tub}", "--int8-atol", "3"],
            "--int8-atol 3.0",
        ),
        (
            [
                "{model}",
                "--quantize",
                "int8",
                "--calibration-data",
                "{tub}",
                "--calibration-frames",
                "0",
            ],
            "--calibration-frames 0",
        ),
        (
            [
                "{model}",
                "--quantize",
                "int8",
                "--calibration-data",
                "{tub}",
                "--calibration-frames",
                "2",
            ],
            "needs 3 frames for its first window",
        ),
        (
            [
                "{model}",
                "--quantize",
                "int8",
                "--calibration-data",
                "{tub}",
                "--calibration-frames",
                "30",
            ],
            "record a longer tub",
        ),
        (["{model}", "--quantize", "int8", "--calibration-data", "{rgb_tub}"], "needs depth"),
        (["{model}", "--quantize", "int8", "--calibration-data", "{model}"], "not a folder"),
        (
            ["{model}", "--quantize", "int8", "--calibration-data", "{tub}", "--mode", "stream"],
            "quantized as it is",
        ),
        (
            ["{model}", "--quantize", "int8", "--calibration-data", "{tub}", "--dynamic-batch"],
            "calibrated at batch 1",
        ),
        (
            ["{model}", "--quantize", "int8", "--calibration-data", "{tub}", "-o", "{model}"],
            "is the fp32 model itself",
        ),
        (["{int8}", "--quantize", "int8", "--calibration-data", "{tub}"], "is already int8"),
        (["{missing}", "--quantize", "int8", "--calibration-data", "{tub}"], "no such file"),
    ],
)
def test_bad_int8_usage_is_one_line(
    args: list[str], fragment: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = mean_channel_model(tmp_path / "mean.onnx", layout="NCTHW", seq_len=3)
    int8_contract = dataclasses.replace(
        read_contract(model), precision="int8", format=CONTRACT_FORMAT
    )
    int8 = onnx.load(str(model))
    helper.set_model_props(int8, {CONTRACT_KEY: int8_contract.to_json()})
    onnx.save(int8, str(tmp_path / "int8.onnx"))
    names = {
        "model": model,
        "tub": write_replay_tub(tmp_path / "tub", frames=40),
        "rgb_tub": write_replay_tub(tmp_path / "rgb_tub", frames=40, depth=False),
        "int8": tmp_path / "int8.onnx",
        "missing": tmp_path / "missing.onnx",
    }
    before = sorted(tmp_path.iterdir())
    status, out, err = export([arg.format(**names) for arg in args], capsys)
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert fragment in lines[0]
    assert sorted(tmp_path.iterdir()) == before  # nothing written
