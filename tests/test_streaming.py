"""Stream-mode pilots: the stream form computes exactly the window model's function.

Both families (RNN feature cache, causal 3D CNN stream buffers), random and simulator frames,
torch window vs ONNX stream vs the runtime's window pilot; the runtime stream pilot driven by
the real control loop; reset on a sequence gap and on a stale frame; start-up padding; the
stream export's refusals. Small frames (48 x 64) keep every export under a few seconds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from export.onnx_export import export_onnx
from export.stream_export import export_stream, export_stream_file
from export.stream_modules import stream_module
from export.stream_parity import StreamRunner, random_sequences, to_layout
from mac_runtime.bridge import NullBridge
from mac_runtime.clock import VirtualClock
from mac_runtime.contract import ModelContract, read_contract
from mac_runtime.errors import UserError
from mac_runtime.governor import SafetyLimits
from mac_runtime.loop import ControlLoop, LoopConfig
from mac_runtime.messages import Reason, RgbdFrame
from mac_runtime.onnx_session import create_session
from mac_runtime.pilot import OnnxPilot, load_pilot
from mac_runtime.preprocess import preprocess_frame
from mac_runtime.sources import FrameSource
from mac_runtime.stream_pilot import StreamPilot
from mac_runtime.telemetry import MemoryTelemetry
from training.architectures import build_model
from training.checkpoint import contract_draft
from training.counting import count_parameters

HEIGHT, WIDTH = 48, 64  # the smallest size the RNN encoder's four convolutions accept
TOLERANCE = 1e-5  # the bound for stream vs window
PERIOD_NS = 50_000_000  # 20 Hz

ARCHS = {
    "rnn_lstm": {},
    "rnn_gru": {},
    "cnn3d_causal": {},
    "cnn3d_res_causal": {},
}


def _randomise(model: nn.Module, seed: int) -> nn.Module:
    """Biases and BatchNorm statistics away from their neutral initial values, so every layer
    (BatchNorm included) changes the output and no ReLU stays dead: the equality tests then
    compare outputs that move from tick to tick."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (nn.BatchNorm1d, nn.BatchNorm3d)):
                size = module.num_features
                module.running_mean.copy_(torch.rand(size, generator=generator) - 0.5)
                module.running_var.copy_(torch.rand(size, generator=generator) + 0.5)
                module.weight.copy_(torch.rand(size, generator=generator) + 0.5)
                module.bias.copy_(torch.rand(size, generator=generator) * 0.2)
            elif isinstance(module, (nn.Linear, nn.modules.conv._ConvNd)):
                if module.bias is not None:
                    module.bias.copy_(torch.rand(module.bias.shape, generator=generator) * 0.1)
            elif isinstance(module, nn.RNNBase):
                for name, parameter in module.named_parameters():
                    if name.startswith("bias"):
                        parameter.copy_(torch.rand(parameter.shape, generator=generator) * 0.2)
    return model.eval()


def _window_model(arch: str, seed: int = 0, **hyper: object) -> tuple[nn.Module, ModelContract]:
    torch.manual_seed(seed)
    model = build_model(arch, height=HEIGHT, width=WIDTH, **hyper)
    _randomise(model, seed)
    contract = ModelContract.from_dict(contract_draft(arch, model.arch_kwargs))
    return model, contract


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, object]]:
    """Each architecture once: its torch window model, window ONNX file, stream ONNX file."""
    folder = tmp_path_factory.mktemp("stream_models")
    models: dict[str, dict[str, object]] = {}
    for arch, hyper in ARCHS.items():
        model, contract = _window_model(arch, **hyper)
        window_path = folder / f"{arch}_window.onnx"
        export_onnx(
            model,
            contract,
            window_path,
            parameters=count_parameters(model),
            macs=0,
            random_window_count=1,
            latency_runs=1,
        )
        stream_path = folder / f"{arch}_stream.onnx"
        result = export_stream_file(
            model, contract, stream_path, random_count=1, provenance={"source": "test"}
        )
        models[arch] = {
            "model": model,
            "contract": contract,
            "window": window_path,
            "stream": stream_path,
            "result": result,
        }
    return models


def _random_frames(count: int, seed: int, start_sequence: int = 0) -> list[RgbdFrame]:
    generator = np.random.default_rng(seed)
    return [
        RgbdFrame(
            sequence=start_sequence + index,
            capture_ns=(start_sequence + index) * PERIOD_NS,
            rgb=generator.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8),
            depth=generator.random((HEIGHT, WIDTH), dtype=np.float32) * 12.0,  # past the clip
        )
        for index in range(count)
    ]


def _simulator_frames(count: int) -> list[RgbdFrame]:
    """Frames from the SIL simulator's RGB-D camera, the car driving off the start line."""
    from sim_harness.camera import CameraConfig
    from sim_harness.track_loader import load_track
    from sim_harness.world import World

    world = World(load_track("mini_monaco"), camera_config=CameraConfig(width=WIDTH, height=HEIGHT))
    frames = []
    for index in range(count):
        world.step_command(PERIOD_NS / 1e9, 0.3 * np.sin(index / 3.0), 0.5)
        frames.append(world.render())
    return frames


def _torch_window(model: nn.Module, contract: ModelContract, frames: list[RgbdFrame]) -> np.ndarray:
    """The torch window model on the last seq_len frames, preprocessed as the runtime does."""
    spec = contract.input
    stack = np.stack([preprocess_frame(frame.rgb, frame.depth, spec) for frame in frames])
    with torch.no_grad():
        return model(torch.from_numpy(to_layout(stack[-spec.seq_len :], spec.layout))).numpy()


# --- exactness in torch, both families -------------------------------------------------------
@pytest.mark.parametrize(
    ("arch", "hyper"),
    [
        ("cnn3d_causal", {}),
        ("cnn3d_causal", {"temporal_kernel": 2, "seq_len": 8}),
        ("cnn3d_res_causal", {}),
        ("cnn3d_res_causal", {"temporal_kernels": (2, 2), "seq_len": 10}),
        ("rnn_lstm", {"seq_len": 4}),
        ("rnn_gru", {}),
    ],
)
def test_torch_stream_step_equals_window(arch: str, hyper: dict[str, object]) -> None:
    model, contract = _window_model(arch, seed=3, **hyper)
    stream = stream_module(model)
    window_frames = contract.input.seq_len
    assert stream.window_frames == window_frames
    (frames,) = random_sequences(
        dataclasses.replace(contract, warmup_frames=window_frames), count=1, extra_ticks=5, seed=7
    )
    states = stream.initial_states()
    outputs, worst = [], 0.0
    with torch.no_grad():
        for index in range(len(frames)):
            frame = torch.from_numpy(to_layout(frames[index : index + 1], stream.layout))
            controls, *states = stream(frame, *states)
            if index + 1 >= window_frames:
                window = to_layout(frames[index + 1 - window_frames : index + 1], stream.layout)
                expected = model(torch.from_numpy(window))
                worst = max(worst, float((controls - expected).abs().max()))
                outputs.append(controls.numpy())
    assert worst <= TOLERANCE
    assert np.ptp(np.concatenate(outputs), axis=0).max() > 1e-4  # the outputs really move


def test_causal_geometry() -> None:
    model = build_model("cnn3d_causal", height=HEIGHT, width=WIDTH)
    assert (model.receptive_field, model.seq_len, model.head_steps) == (9, 11, 3)
    residual = build_model("cnn3d_res_causal", seq_len=28, temporal_kernels=(3, 3))
    assert (residual.receptive_field, residual.head_steps) == (17, 12)
    with pytest.raises(UserError, match="receptive field 9"):
        build_model("cnn3d_causal", seq_len=5)


@pytest.mark.parametrize("arch", ["cnn3d_causal", "cnn3d_res_causal"])
def test_causal_trunk_sees_only_the_past(arch: str) -> None:
    """Changing the newest frame changes the newest trunk slice and no earlier one: no slice
    looks at a later frame (DonkeyCar's 'same'-padded cnn3d fails exactly this)."""
    model, contract = _window_model(arch, seed=5)
    (frames,) = random_sequences(
        dataclasses.replace(contract, warmup_frames=11), count=1, extra_ticks=0, seed=1
    )
    changed = frames.copy()
    changed[-1] = 1.0 - changed[-1]

    def trunk(sequence: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(to_layout(sequence, "NCTHW"))
        with torch.no_grad():
            for stage in model.stages:
                x = stage(x)
        return x

    base, moved = trunk(frames), trunk(changed)
    assert base.shape[2] == model.head_steps == 3
    assert torch.equal(base[:, :, :-1], moved[:, :, :-1])
    assert not torch.equal(base[:, :, -1], moved[:, :, -1])


# --- ONNX stream vs torch window and the runtime's window pilot ---------------------------
@pytest.mark.parametrize("arch", list(ARCHS))
def test_exported_stream_contract_and_parity(arch: str, exported: dict) -> None:
    entry = exported[arch]
    contract = read_contract(entry["stream"])
    window = entry["contract"]
    assert contract.mode == "stream"
    assert contract.input.seq_len == 1 and contract.input.name == "frame"
    assert contract.warmup_frames == window.input.seq_len
    assert contract.states and all(
        state.output == state.input + "_next" for state in contract.states
    )
    assert contract.provenance["stream_parity_max_abs_diff"] <= TOLERANCE
    assert contract.provenance["macs_per_tick"] < contract.provenance["window_macs_per_tick"]
    assert isinstance(load_pilot(entry["stream"]), StreamPilot)
    assert isinstance(load_pilot(entry["window"]), OnnxPilot)


def _drive_both(
    entry: dict, frames: list[RgbdFrame], with_torch: bool = True
) -> tuple[list, list, list]:
    """Push the same frames into the runtime's stream and window pilots; (stream, window,
    torch window model) outputs on every tick where both are ready."""
    stream_pilot = load_pilot(entry["stream"])
    window_pilot = load_pilot(entry["window"])
    streamed, windowed, torched = [], [], []
    history: list[RgbdFrame] = []
    for frame in frames:
        stream_pilot.push(frame)
        window_pilot.push(frame)
        history.append(frame)
        assert stream_pilot.ready == window_pilot.ready
        if stream_pilot.ready:
            streamed.append(stream_pilot.infer())
            windowed.append(window_pilot.infer())
            if with_torch:
                torched.append(tuple(_torch_window(entry["model"], entry["contract"], history)[0]))
    return streamed, windowed, torched


@pytest.mark.parametrize("arch", list(ARCHS))
def test_runtime_stream_equals_window_on_random_frames(arch: str, exported: dict) -> None:
    entry = exported[arch]
    frames = _random_frames(entry["contract"].input.seq_len + 5, seed=11)
    # Two ticks without a new camera frame in the middle: the same frame pushed again.
    middle = len(frames) // 2 + 2
    frames = frames[:middle] + [frames[middle - 1]] * 2 + frames[middle:]
    streamed, windowed, torched = _drive_both(entry, frames)
    assert len(streamed) == len(frames) - entry["contract"].input.seq_len + 1
    assert np.max(np.abs(np.array(streamed) - np.array(windowed))) <= TOLERANCE
    assert np.max(np.abs(np.array(streamed) - np.array(torched))) <= TOLERANCE
    assert np.ptp(np.array(streamed), axis=0).max() > 1e-4


@pytest.fixture(scope="module")
def simulator_frames() -> list[RgbdFrame]:
    return _simulator_frames(18)


@pytest.mark.parametrize("arch", list(ARCHS))
def test_runtime_stream_equals_window_on_simulator_frames(
    arch: str, exported: dict, simulator_frames: list[RgbdFrame]
) -> None:
    streamed, windowed, _ = _drive_both(exported[arch], simulator_frames, with_torch=False)
    assert len(streamed) == len(simulator_frames) - exported[arch]["contract"].input.seq_len + 1
    assert np.max(np.abs(np.array(streamed) - np.array(windowed))) <= TOLERANCE


def test_export_checks_parity_on_sample_sequences(exported: dict) -> None:
    """Real (simulator) sequences go through the same parity check as random ones."""
    entry = exported["rnn_gru"]
    spec = entry["contract"].input
    frames = _simulator_frames(6)
    sequence = np.stack([preprocess_frame(f.rgb, f.depth, spec) for f in frames])
    result = export_stream(
        entry["model"], entry["contract"], sample_sequences=[sequence], random_count=0
    )
    assert result.parity_ticks == 6 - 3 + 1
    assert result.parity_max_abs_diff <= TOLERANCE


# --- runtime policies -------------------------------------------------------------------------
def test_gap_in_sequence_resets_and_warms_up_again(exported: dict) -> None:
    entry = exported["cnn3d_causal"]
    warmup = entry["contract"].input.seq_len
    pilot = load_pilot(entry["stream"])
    before = _random_frames(warmup + 1, seed=1)
    for frame in before:
        pilot.push(frame)
    assert pilot.ready
    pilot.infer()
    after = _random_frames(warmup, seed=2, start_sequence=before[-1].sequence + 3)
    pilot.push(after[0])
    assert not pilot.ready and pilot.gap_resets == 1 and pilot.frames_pushed == 1
    for frame in after[1:]:
        pilot.push(frame)
    assert pilot.ready
    expected = _torch_window(entry["model"], entry["contract"], after)[0]
    assert np.max(np.abs(np.array(pilot.infer()) - expected)) <= TOLERANCE
    # the same frame again as a new object (same sequence number) is a time-step, no gap
    pilot.push(dataclasses.replace(after[-1]))
    assert pilot.gap_resets == 1 and pilot.frames_pushed == warmup + 1
    # a source that restarts and counts from 0 again is a gap too
    pilot.push(_random_frames(1, seed=3)[0])
    assert pilot.gap_resets == 2 and not pilot.ready


def test_pad_with_first_frame_is_the_window_padded_with_copies(exported: dict) -> None:
    entry = exported["rnn_lstm"]
    stream_pilot = StreamPilot(
        create_session(entry["stream"]), read_contract(entry["stream"]), pad_with_first_frame=True
    )
    window_pilot = load_pilot(entry["window"], pad_with_first_frame=True)
    for frame in _random_frames(4, seed=9):
        stream_pilot.push(frame)
        window_pilot.push(frame)
        assert stream_pilot.ready and window_pilot.ready
        assert np.allclose(stream_pilot.infer(), window_pilot.infer(), atol=TOLERANCE, rtol=0)


def test_stream_session_checked_against_contract(exported: dict) -> None:
    path = exported["rnn_gru"]["stream"]
    contract = read_contract(path)
    state = contract.states[0]
    wrong = dataclasses.replace(
        contract, states=(dataclasses.replace(state, shape=(1, 7, state.shape[2])),)
    )
    with pytest.raises(UserError, match=r"\[1, 3, 100\].*\[1, 7, 100\]"):
        StreamPilot(create_session(path), wrong, source=str(path))
    renamed = dataclasses.replace(contract, states=(dataclasses.replace(state, input="hidden"),))
    with pytest.raises(UserError, match="graph inputs"):
        StreamPilot(create_session(path), renamed, source=str(path))


class _ScriptedSource(FrameSource):
    """Frames from a list, each available from its capture time on (a camera at 20 Hz);
    `latest()` gives the newest frame whose capture time has come."""

    has_depth = True

    def __init__(self, frames: list[RgbdFrame], clock: VirtualClock) -> None:
        super().__init__("scripted:", clock)
        self.frames = frames

    @property
    def frame_size(self) -> tuple[int, int]:
        return (HEIGHT, WIDTH)

    def _open(self) -> None:
        pass

    def _latest(self) -> RgbdFrame | None:
        now = self.clock.now_ns()
        ready = [frame for frame in self.frames if frame.capture_ns <= now]
        return ready[-1] if ready else None


def _run_loop(
    pilot: object, frames: list[RgbdFrame], ticks: int, start_policy: str = "neutral"
) -> MemoryTelemetry:
    clock = VirtualClock()
    telemetry = MemoryTelemetry()
    loop = ControlLoop(
        LoopConfig(latency_ms=40.0, stale_ms=120.0, start_policy=start_policy),
        pilot,
        _ScriptedSource(frames, clock),
        NullBridge("null://", clock),
        clock,
        SafetyLimits(),
        telemetry=telemetry,
    )
    loop.run(ticks=ticks)
    return telemetry


def test_control_loop_drives_stream_pilot_like_window_pilot(exported: dict) -> None:
    """N ticks of the real loop: neutral `warmup` until the receptive field is full, then the
    stream pilot's raw outputs are the window pilot's, tick for tick, through a gap-free
    sequence with one camera hiccup (a frame arriving a tick late: reused once)."""
    entry = exported["cnn3d_res_causal"]
    warmup = entry["contract"].input.seq_len
    ticks = warmup + 6
    frames = _random_frames(ticks, seed=4)
    late = warmup + 2
    # the camera hiccups once: from frame `late` on every frame comes one period later
    frames = frames[:late] + [
        dataclasses.replace(frame, capture_ns=frame.capture_ns + PERIOD_NS)
        for frame in frames[late:]
    ]
    stream = _run_loop(load_pilot(entry["stream"]), frames, ticks).records
    window = _run_loop(load_pilot(entry["window"]), frames, ticks).records
    reasons = [record.command.reason for record in stream if record.tick < ticks]
    assert reasons[: warmup - 1] == [Reason.WARMUP] * (warmup - 1)
    assert Reason.WARMUP not in reasons[warmup - 1 :]
    assert any(record.frame_reused for record in stream)
    raw_stream = [(r.raw_steering, r.raw_throttle) for r in stream if r.raw_steering is not None]
    raw_window = [(r.raw_steering, r.raw_throttle) for r in window if r.raw_steering is not None]
    assert len(raw_stream) == ticks - warmup + 1
    assert np.max(np.abs(np.array(raw_stream) - np.array(raw_window))) <= TOLERANCE
    assert [r.command.reason for r in stream] == [r.command.reason for r in window]
    sent_stream = [(r.command.steering, r.command.throttle) for r in stream]
    sent_window = [(r.command.steering, r.command.throttle) for r in window]
    assert np.max(np.abs(np.array(sent_stream) - np.array(sent_window))) <= TOLERANCE


def test_control_loop_resets_stream_pilot_on_gap_and_stale_frame(exported: dict) -> None:
    """Frames 5-6 never arrive (a gap), then frames 9-11 do not either, so frame 8 goes
    stale (older than 120 ms) at tick 11; the stream pilot warms up again after each."""
    entry = exported["rnn_lstm"]  # warm-up 3 frames
    frames = [f for f in _random_frames(16, seed=6) if f.sequence not in (5, 6, 9, 10, 11)]
    pilot = load_pilot(entry["stream"])
    records = _run_loop(pilot, frames, 16).records
    drive = {Reason.OK, Reason.SLEW, Reason.CLAMPED}
    observed = [
        "drive" if r.command.reason in drive else r.command.reason.value
        for r in records
        if r.command.reason is not Reason.SHUTDOWN
    ]
    expected = (
        ["warmup"] * 2  # ticks 0-1: frames 0, 1
        + ["drive"] * 5  # ticks 2-6: frames 2-4, then frame 4 reused twice
        + ["warmup"] * 2  # ticks 7-8: frame 7 after the gap resets the state, frame 8
        + ["drive"] * 2  # ticks 9-10: frame 8 reused (one more time-step, as the window)
        + ["stale_frame"]  # tick 11: frame 8 is 150 ms old
        + ["warmup"] * 2  # ticks 12-13: frames 12, 13
        + ["drive"] * 2  # ticks 14-15
    )
    assert observed == expected
    # the window pilot tolerates the gap: it drives through ticks 7-8
    window_records = _run_loop(load_pilot(entry["window"]), frames, 16).records
    assert all(r.command.reason in drive for r in window_records if r.tick in (7, 8))


def test_control_loop_pad_policy_drives_from_the_first_frame(exported: dict) -> None:
    """The loop's `pad` start-up policy (DonkeyCar's padding) works for a stream pilot as for
    a window pilot: no warm-up ticks, the same raw outputs."""
    entry = exported["cnn3d_causal"]
    frames = _random_frames(5, seed=12)
    stream = _run_loop(load_pilot(entry["stream"]), frames, 5, start_policy="pad").records
    window = _run_loop(load_pilot(entry["window"]), frames, 5, start_policy="pad").records
    raw_stream = [(r.raw_steering, r.raw_throttle) for r in stream if r.tick < 5]
    raw_window = [(r.raw_steering, r.raw_throttle) for r in window if r.tick < 5]
    assert None not in [value for pair in raw_stream for value in pair]
    assert np.max(np.abs(np.array(raw_stream) - np.array(raw_window))) <= TOLERANCE


# --- refusals ---------------------------------------------------------------------------------
def test_same_padded_cnn3d_has_no_stream_form() -> None:
    model = build_model("cnn3d", height=HEIGHT, width=WIDTH)
    with pytest.raises(UserError, match="cnn3d_causal"):
        stream_module(model)


def test_failed_stream_export_writes_nothing(tmp_path, exported: dict) -> None:
    entry = exported["rnn_gru"]
    output = tmp_path / "stream.onnx"
    with pytest.raises(UserError, match="parity check failed.*nothing written"):
        export_stream_file(entry["model"], entry["contract"], output, atol=-1.0)
    assert list(tmp_path.iterdir()) == []


def test_stream_runner_matches_pilot(exported: dict) -> None:
    """The export's reference driver and the runtime pilot agree (same graph, two drivers)."""
    entry = exported["cnn3d_causal"]
    contract = read_contract(entry["stream"])
    runner = StreamRunner(create_session(entry["stream"]), contract)
    pilot = load_pilot(entry["stream"])
    frames = _random_frames(contract.warmup_frames + 2, seed=8)
    for frame in frames:
        normalised = preprocess_frame(frame.rgb, frame.depth, contract.input)
        expected = runner.step(to_layout(normalised[np.newaxis], contract.input.layout))
        pilot.push(frame)
    assert np.allclose(pilot.infer(), expected[0], atol=0, rtol=0)


# --- mac-export --mode stream -----------------------------------------------------------------
def test_mac_export_stream_from_checkpoint(
    tmp_path, capsys: pytest.CaptureFixture[str], simulator_frames: list[RgbdFrame]
) -> None:
    """A causal checkpoint -> stream ONNX, parity also checked on a recorded tub of simulator
    frames (`--sample-data`)."""
    from export.cli import main
    from mac_runtime.tub import TubWriter
    from training.checkpoint import save_checkpoint

    tub = tmp_path / "tub"
    inputs = ["cam/image_array", "cam/depth_array", "user/angle", "user/throttle"]
    with TubWriter(tub, inputs, ["image_array", "depth_array", "float", "float"]) as writer:
        for frame in simulator_frames[:16]:
            writer.write(
                {
                    "cam/image_array": frame.rgb,
                    "cam/depth_array": frame.depth,
                    "user/angle": 0.0,
                    "user/throttle": 0.3,
                }
            )

    model, contract = _window_model("cnn3d_res_causal", seed=2)
    checkpoint = tmp_path / "model.pt"
    save_checkpoint(
        checkpoint, model, "cnn3d_res_causal", model.arch_kwargs, contract.to_dict(), {}
    )
    output = tmp_path / "stream.onnx"
    arguments = [str(checkpoint), "--mode", "stream", "--sample-data", str(tub)]
    assert main([*arguments, "-o", str(output)]) == 0
    printed = capsys.readouterr().out
    assert "mode stream" in printed and "warm-up     11 frames" in printed
    written = read_contract(output)
    assert written.mode == "stream" and written.arch.name == "cnn3d_res_causal"
    assert written.provenance["checkpoint_sha256"]
    # 16 consecutive frames hold two runs of window (11) + 4 checked ticks
    assert written.provenance["parity_real_sequences"] == 2
    assert written.provenance["stream_parity_ticks"] == 2 * 5 + 2 * 5
    assert isinstance(load_pilot(output), StreamPilot)


def test_mac_export_stream_refuses_same_padded_cnn3d(
    tmp_path, capsys: pytest.CaptureFixture[str]
) -> None:
    from export.cli import main

    output = tmp_path / "probe.onnx"
    arguments = ["--arch", "cnn3d", "--untrained", "--height", "48", "--width", "64"]
    assert main([*arguments, "--mode", "stream", "-o", str(output)]) == 2
    error = capsys.readouterr().err
    assert error.startswith("error: ") and error.count("\n") == 1 and "cnn3d_causal" in error
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("arch", list(ARCHS)[:1])
def test_stream_pilot_takes_frames_prepared_ahead(arch: str, exported: dict) -> None:
    """Frames preprocessed by a source's thread (`mac_runtime.frame_prep`) give the stream
    pilot exactly the outputs its own preprocessing gives."""
    entry = exported[arch]
    frames = _random_frames(entry["contract"].input.seq_len + 4, seed=5)
    prepared, alone = load_pilot(entry["stream"]), load_pilot(entry["stream"])
    alone.preparer = None
    outputs: dict[str, list] = {"prepared": [], "alone": []}
    for frame in frames:
        prepared.preparer.prepare(frame.rgb, frame.depth)
        for name, pilot in (("prepared", prepared), ("alone", alone)):
            pilot.push(frame)
            if pilot.ready:
                outputs[name].append(pilot.infer())
    assert prepared.preparer.taken == len(frames)
    assert outputs["prepared"] == outputs["alone"] and outputs["alone"]
