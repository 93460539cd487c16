"""Checkpoints on disk and `mac-export`: parity, the embedded contract, every bad input."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from export.cli import main
from mac_runtime.contract import CONTRACT_KEY, ModelContract, read_contract
from mac_runtime.onnx_session import create_session
from mac_runtime.tub import TubWriter
from training.architectures import ARCHITECTURES, build_model, input_shape
from training.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    build_from_checkpoint,
    contract_draft,
    load_checkpoint,
    save_checkpoint,
)

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"height": 60, "width": 80}


def trained_like(name: str, seed: int = 0, **kwargs: object) -> torch.nn.Module:
    """A network whose BatchNorm statistics are not the identity, as after training."""
    torch.manual_seed(seed)
    model = build_model(name, **kwargs)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 2.0)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.1, 0.1)
    return model.eval()


def write_checkpoint(
    path: Path, name: str, channels: str = "rgbd", seed: int = 0, **kwargs: object
) -> torch.nn.Module:
    model = trained_like(name, seed, **kwargs)
    save_checkpoint(
        path,
        model,
        name,
        model.arch_kwargs,
        contract_draft(name, model.arch_kwargs, channels),
        {"dataset_id": "mini_monaco-test", "epochs": 1},
    )
    return model


def run_export(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    status = main([*args, "--latency-runs", "2"])
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def onnx_outputs(path: Path, window: np.ndarray) -> np.ndarray:
    session = create_session(path, threads=1)
    return session.run(None, {"frames": window})[0]


# --- checkpoint -------------------------------------------------------------------------------


def test_checkpoint_round_trip_is_a_plain_weights_only_dict(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    model = write_checkpoint(path, "cnn3d", **SMALL)
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]  # no temporary left
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == CHECKPOINT_FORMAT and raw["arch"] == "cnn3d"
    checkpoint = load_checkpoint(path)
    assert checkpoint.arch_kwargs == model.arch_kwargs
    assert checkpoint.training["dataset_id"] == "mini_monaco-test"
    assert checkpoint.channel_set == "rgbd"
    contract = ModelContract.from_dict(checkpoint.contract)
    assert contract.input.name == "frames" and contract.outputs.tensor == "controls"
    assert contract.input.shape == input_shape("cnn3d", model.arch_kwargs)
    assert contract.provenance == {}
    rebuilt = build_from_checkpoint(checkpoint)
    assert not rebuilt.training
    x = torch.rand(input_shape("cnn3d", model.arch_kwargs))
    with torch.no_grad():
        assert torch.equal(rebuilt(x), model(x))


def test_contract_draft_records_the_channel_set() -> None:
    rgb = contract_draft("rnn_gru", {"channels": 3, "seq_len": 5}, channels="rgb")
    assert rgb["input"]["channels"] == ("r", "g", "b")
    assert rgb["input"]["layout"] == "NTCHW" and rgb["input"]["seq_len"] == 5
    assert rgb["warmup_frames"] == 5 and rgb["mode"] == "window"
    with pytest.raises(CheckpointError.__mro__[1], match="has 4 channels but"):
        contract_draft("rnn_gru", {"channels": 3}, channels="rgbd")


def test_save_into_a_missing_folder_is_a_checkpoint_error(tmp_path: Path) -> None:
    model = build_model("cnn3d", **SMALL)
    with pytest.raises(CheckpointError, match="cannot write checkpoint"):
        save_checkpoint(tmp_path / "no" / "model.pt", model, "cnn3d", model.arch_kwargs, {}, {})


# --- mac-export: every architecture ---------------------------------------------------------


@pytest.mark.parametrize("name", sorted(ARCHITECTURES))
def test_every_architecture_exports_with_parity_and_a_readable_contract(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    checkpoint = tmp_path / "model.pt"
    model = write_checkpoint(checkpoint, name)  # default input: RGB-D 120x160, T = 3
    status, out, err = run_export([str(checkpoint)], capsys)
    assert status == 0, err
    output = tmp_path / "model.onnx"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx", "model.pt"]
    for label in ("arch", "input", "params", "MACs", "parity", "latency", "MB"):
        assert label in out
    contract = read_contract(output)  # the runtime's torch-free reader
    assert contract.arch.name == name and contract.arch.kwargs == model.arch_kwargs
    assert contract.input.shape == input_shape(name, model.arch_kwargs)
    provenance = contract.provenance
    assert provenance["checkpoint_sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert provenance["dataset_id"] == "mini_monaco-test"
    assert provenance["parity_max_abs_diff"] <= 1e-4
    for key in ("torch_version", "onnx_version", "onnxruntime_version", "export_time", "opset"):
        assert provenance[key]
    # Independent parity on a fresh window, through the runtime's session options.
    window = np.random.default_rng(7).random(contract.input.shape, dtype=np.float32)
    with torch.no_grad():
        expected = model(torch.from_numpy(window)).numpy()
    actual = onnx_outputs(output, window)
    assert actual.shape == (1, 2)
    assert np.abs(actual - expected).max() <= 1e-4


def test_untrained_probe_takes_seq_len_and_channels(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / "probe.onnx"
    args = ["--arch", "rnn_lstm", "--untrained", "--seq-len", "5", "--channels", "rgb"]
    status, out, err = run_export(
        [*args, "--height", "60", "--width", "80", "-o", str(output)], capsys
    )
    assert status == 0, err
    contract = read_contract(output)
    assert contract.input.channels == ("r", "g", "b")
    assert contract.input.shape == (1, 5, 3, 60, 80) and contract.input.layout == "NTCHW"
    assert contract.provenance["trained"] is False
    assert contract.provenance["checkpoint_sha256"] is None
    assert "(1, 5, 3, 60, 80)" in out


def test_dynamic_batch_is_optional(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fixed, dynamic = tmp_path / "fixed.onnx", tmp_path / "dynamic.onnx"
    base = ["--arch", "rnn_gru", "--untrained", "--height", "60", "--width", "80"]
    assert run_export([*base, "-o", str(fixed)], capsys)[0] == 0
    assert run_export([*base, "--dynamic-batch", "-o", str(dynamic)], capsys)[0] == 0
    batch = np.random.default_rng(1).random((3, 3, 4, 60, 80), dtype=np.float32)
    assert onnx_outputs(dynamic, batch).shape == (3, 2)
    single = onnx_outputs(dynamic, batch[:1])
    assert np.allclose(onnx_outputs(dynamic, batch)[:1], single, atol=1e-5)
    with pytest.raises(Exception, match="(?i)dimension|shape"):
        onnx_outputs(fixed, batch)


def test_export_is_deterministic(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    checkpoint = tmp_path / "model.pt"
    write_checkpoint(checkpoint, "cnn3d_res_minus", **SMALL)
    graphs = []
    for name in ("a.onnx", "b.onnx"):
        assert run_export([str(checkpoint), "-o", str(tmp_path / name)], capsys)[0] == 0
        model = onnx.load(tmp_path / name)
        del model.metadata_props[:]  # the contract holds the export time
        graphs.append(model.SerializeToString())
    assert graphs[0] == graphs[1]


def write_tub(path: Path, count: int, depth: bool, height: int = 60, width: int = 80) -> None:
    inputs, types = (
        ["cam/image_array", "user/angle", "user/throttle"],
        ["image_array", "float", "float"],
    )
    if depth:
        inputs, types = [*inputs, "cam/depth_array"], [*types, "depth_array"]
    generator = np.random.default_rng(3)
    with TubWriter(path, inputs, types) as writer:
        for index in range(count):
            record = {
                "cam/image_array": generator.integers(0, 255, (height, width, 3), dtype=np.uint8),
                "user/angle": 0.1 * index,
                "user/throttle": 0.3,
            }
            if depth:
                record["cam/depth_array"] = generator.uniform(0.2, 8.0, (height, width)).astype(
                    np.float32
                )
            writer.write(record)


def test_sample_data_checks_parity_on_real_frames(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tub = tmp_path / "tub"
    write_tub(tub, count=6, depth=True, height=120, width=160)  # resized to 60x80 by preprocess
    checkpoint = tmp_path / "model.pt"
    write_checkpoint(checkpoint, "cnn3d_res", **SMALL)
    output = tmp_path / "model.onnx"
    status, _, err = run_export(
        [str(checkpoint), "--sample-data", str(tub), "-o", str(output)], capsys
    )
    assert status == 0, err
    provenance = read_contract(output).provenance
    assert provenance["parity_real_windows"] == 4  # 6 consecutive frames hold 4 windows of 3


# --- mac-export: every bad input -> one line, exit 2, nothing written -------------------------


def assert_refused(
    args: list[str], capsys: pytest.CaptureFixture[str], folder: Path, pattern: str
) -> str:
    before = sorted(p.name for p in folder.iterdir())
    status, out, err = run_export(args, capsys)
    assert status == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert pattern in lines[0], lines[0]
    assert "Traceback" not in err
    assert sorted(p.name for p in folder.iterdir()) == before  # no output, no temporary
    return lines[0]


def test_missing_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "model.pt"
    line = assert_refused([str(missing)], capsys, tmp_path, "no such file")
    assert str(missing) in line


def test_not_a_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = tmp_path / "notes.pt"
    text.write_text("steering notes, not weights\n")
    assert_refused([str(text)], capsys, tmp_path, "not a checkpoint")
    bare = tmp_path / "bare.pt"
    torch.save(build_model("cnn3d", **SMALL).state_dict(), bare)
    assert_refused([str(bare)], capsys, tmp_path, "bare state_dict")


def test_truncated_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    whole = tmp_path / "whole.pt"
    write_checkpoint(whole, "cnn3d", **SMALL)
    data = whole.read_bytes()
    truncated = tmp_path / "model.pt"
    truncated.write_bytes(data[: len(data) // 2])
    assert_refused([str(truncated)], capsys, tmp_path, "truncated")
    truncated.write_bytes(b"")
    assert_refused([str(truncated)], capsys, tmp_path, "empty file")


def test_unknown_architecture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.pt"
    write_checkpoint(good, "cnn3d", **SMALL)
    document = torch.load(good, weights_only=True)
    document["arch"] = "resnet9000"
    bad = tmp_path / "model.pt"
    torch.save(document, bad)
    line = assert_refused([str(bad)], capsys, tmp_path, "unknown architecture 'resnet9000'")
    assert str(bad) in line
    assert_refused(
        ["--arch", "resnet9000", "--untrained", "-o", str(tmp_path / "p.onnx")],
        capsys,
        tmp_path,
        "unknown architecture",
    )


def test_unknown_format_version(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.pt"
    write_checkpoint(good, "cnn3d", **SMALL)
    document = torch.load(good, weights_only=True)
    document["format"] = 99
    bad = tmp_path / "model.pt"
    torch.save(document, bad)
    assert_refused([str(bad)], capsys, tmp_path, "format 99 is not supported")


def test_state_dict_that_does_not_fit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.pt"
    write_checkpoint(good, "cnn3d", **SMALL)
    document = torch.load(good, weights_only=True)
    rgb = build_model("cnn3d", channels=3, **SMALL)
    document["state_dict"] = rgb.state_dict()  # weights for 3 channels, kwargs say 4
    bad = tmp_path / "model.pt"
    torch.save(document, bad)
    line = assert_refused([str(bad)], capsys, tmp_path, "does not fit architecture 'cnn3d'")
    assert "shape" in line
    document["state_dict"] = build_model("rnn_gru", **SMALL).state_dict()
    torch.save(document, bad)
    assert_refused([str(bad)], capsys, tmp_path, "missing key")


def test_pickled_module_is_refused_unless_trusted(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pickled = tmp_path / "model.pt"
    model = trained_like("cnn3d", **SMALL)
    torch.save(model, pickled)
    line = assert_refused([str(pickled)], capsys, tmp_path, "pickled Python object")
    assert "--trust-pickle" in line and "Cnn3dPilot" in line
    status, _, err = run_export([str(pickled), "--trust-pickle"], capsys)
    assert status == 0, err
    contract = read_contract(tmp_path / "model.onnx")
    assert contract.arch.name == "cnn3d" and contract.input.shape == (1, 4, 3, 60, 80)


def test_unwritable_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    checkpoint = tmp_path / "model.pt"
    write_checkpoint(checkpoint, "cnn3d", **SMALL)
    assert_refused(
        [str(checkpoint), "-o", str(tmp_path / "no" / "m.onnx")], capsys, tmp_path, "does not exist"
    )
    folder = tmp_path / "folder.onnx"
    folder.mkdir()
    assert_refused([str(checkpoint), "-o", str(folder)], capsys, tmp_path, "is a directory")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert_refused(
        [str(checkpoint), "-o", str(blocker / "m.onnx")], capsys, tmp_path, "does not exist"
    )


def test_parity_failure_keeps_the_previous_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    checkpoint = tmp_path / "model.pt"
    model = trained_like("cnn3d", **SMALL)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.mul_(3.0)  # large activations: float32 rounding differs between engines
    save_checkpoint(
        checkpoint,
        model,
        "cnn3d",
        model.arch_kwargs,
        contract_draft("cnn3d", model.arch_kwargs),
        {},
    )
    previous = tmp_path / "model.onnx"
    previous.write_bytes(b"previous export")
    line = assert_refused(
        [str(checkpoint), "--atol", "1e-12"], capsys, tmp_path, "parity check failed"
    )
    assert str(checkpoint) in line and "nothing written" in line
    assert previous.read_bytes() == b"previous export"


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        ([], "give a checkpoint"),
        (["--untrained"], "--untrained needs --arch"),
        (["--arch", "cnn3d"], "only with --untrained"),
        (["model.pt", "--arch", "cnn3d", "--untrained"], "not both"),
        (["model.pt", "--seq-len", "5"], "--seq-len applies to --untrained only"),
        (["--arch", "cnn3d", "--untrained", "--opset", "3"], "--opset 3"),
        (["--arch", "cnn3d", "--untrained", "--channels", "depth"], "invalid choice"),
        (["--arch", "cnn3d", "--untrained", "--frobnicate"], "unrecognized arguments"),
    ],
)
def test_bad_usage(
    args: list[str],
    pattern: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    assert_refused(args, capsys, tmp_path, pattern)


def test_tub_without_depth_for_an_rgbd_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tub = tmp_path / "tub"
    write_tub(tub, count=4, depth=False)
    checkpoint = tmp_path / "model.pt"
    write_checkpoint(checkpoint, "cnn3d", **SMALL)
    assert_refused([str(checkpoint), "--sample-data", str(tub)], capsys, tmp_path, "no depth")


def test_console_entry_point_reports_one_line(tmp_path: Path) -> None:
    missing = tmp_path / "absent.pt"
    result = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from export.cli import main; sys.exit(main())",
            str(missing),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr == f"error: {missing}: no such file\n"
    assert list(tmp_path.iterdir()) == []


def test_contract_key_is_the_runtimes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    output = tmp_path / "probe.onnx"
    args = ["--arch", "cnn3d", "--untrained", "--height", "60", "--width", "80", "-o", str(output)]
    assert run_export(args, capsys)[0] == 0
    keys = [entry.key for entry in onnx.load(output).metadata_props]
    assert keys == [CONTRACT_KEY]


def test_checkpoint_contract_must_describe_its_network(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good = tmp_path / "good.pt"
    write_checkpoint(good, "cnn3d", **SMALL)
    document = torch.load(good, weights_only=True)
    document["contract"] = contract_draft("cnn3d", {"channels": 3, **SMALL}, channels="rgb")
    bad = tmp_path / "model.pt"
    torch.save(document, bad)
    assert_refused([str(bad)], capsys, tmp_path, "does not match the network's")
    document["contract"] = {"format": 1}
    torch.save(document, bad)
    assert_refused([str(bad)], capsys, tmp_path, "checkpoint contract")


def test_trusted_pickle_of_a_foreign_module_is_still_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pickled = tmp_path / "model.pt"
    torch.save(torch.nn.Linear(3, 2), pickled)
    assert_refused(
        [str(pickled), "--trust-pickle"], capsys, tmp_path, "not built by training.architectures"
    )
