"""Software-in-the-loop: the real runtime loop driving the simulated car.

Short runs, in lockstep (deterministic, far faster than real time) and in real time: the
expert through the loop completes laps on both tracks without deviations; an exported ONNX
pilot drives through the serial bridge, the protocol bytes and the firmware emulator (and
the CAN and direct paths); a real-time run keeps its deadlines and records its latency.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from mac_runtime.bridge import BridgeError, create_bridge
from mac_runtime.calibration import Calibration, ChannelCalibration
from mac_runtime.clock import VirtualClock
from mac_runtime.errors import UserError
from mac_runtime.messages import Command, Reason, RgbdFrame
from mac_runtime.pilot import Pilot, load_pilot
from mac_runtime.sources import create_source
from sim_harness import cli
from sim_harness.expert import ExpertPilot
from sim_harness.harness import EvalSettings, make_world, run_evaluation
from sim_harness.metrics import format_table
from sim_harness.runner import NS_PER_S, RealTimeSimClock, SimRunner
from tests.onnx_models import mean_channel_model
from tests.sim_fixtures import assert_eval_document_keys


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory):
    """A real exported-format ONNX pilot (12 x 16 RGB-D, T = 3) with its contract:
    steering follows the mean red level of the window, throttle 0.25."""
    return mean_channel_model(tmp_path_factory.mktemp("models") / "pilot.onnx", throttle=0.25)


def _expert_run(track: str, **changes: object):
    settings = EvalSettings(track=track, laps=1, **changes)
    return run_evaluation(settings, ExpertPilot)


# --- the expert through the loop ------------------------------------------------------------
def test_expert_laps_generated_through_serial_emulator_in_lockstep() -> None:
    result = _expert_run("generated")
    metrics = result.metrics
    assert metrics.ended_by == "laps"
    assert metrics.laps_completed == 1
    assert metrics.deviations == 0 and metrics.collisions == 0
    # the range for the expert on the generated track
    assert 12.0 <= metrics.lap_time_mean_s <= 16.0
    # every command became the calibration's pulses at the emulator's PWM pins
    assert result.link["pulses_match_calibration"]
    assert result.link["board_crc_errors"] == 0
    # lockstep: far from waiting on the wall clock
    assert result.wall_time_s < metrics.sim_time_s / 2
    # the push after the lap was answered
    assert len(metrics.pushes) == 1 and metrics.response_s is not None
    assert 0.0 < metrics.response_s < 6.0
    loop = metrics.loop
    assert loop["deadline_misses"] == 0 and loop["skipped_ticks"] == 0
    assert loop["inferences"] > 0.9 * loop["ticks"]


def test_expert_laps_mini_monaco_in_lockstep() -> None:
    # ~34 s of simulated driving; a few seconds of CPU
    result = _expert_run("mini_monaco", push_m=0.0)
    metrics = result.metrics
    assert metrics.laps_completed == 1
    assert metrics.deviations == 0
    assert 30.0 <= metrics.lap_time_mean_s <= 40.0
    assert metrics.pushes == () and metrics.response_s is None
    assert result.wall_time_s < metrics.sim_time_s / 2


def test_lockstep_runs_are_deterministic() -> None:
    first = _expert_run("generated:3", duration_s=4.0)
    second = _expert_run("generated:3", duration_s=4.0)
    assert first.metrics.ended_by == "duration"
    assert first.world.log.x == second.world.log.x
    assert first.world.log.cross_track_m == second.world.log.cross_track_m
    assert [c.command for c in first.tap.commands] == [c.command for c in second.tap.commands]


# --- an exported model end to end -----------------------------------------------------------
@pytest.mark.parametrize("bridge", ["serial-emu", "can-emu", "direct"])
def test_onnx_pilot_drives_through_each_bridge(model_path, bridge: str) -> None:
    pilot = load_pilot(model_path)
    settings = EvalSettings(track="generated", bridge=bridge, duration_s=3.0, push_m=0.0)
    result = run_evaluation(settings, pilot)
    metrics, link = result.metrics, result.link
    assert metrics.ended_by in ("duration", "stuck")
    assert metrics.loop["inferences"] > 40  # 3 s at 20 Hz, less the T = 3 warm-up
    # the car moved under the model's commands
    assert metrics.distance_m > 0.5
    # each command reached the actuator side as the calibration's pulse widths
    assert link["commands_sent"] > 50
    assert link["pulses_match_calibration"], link
    driving = [c for c in result.tap.commands if c.command.reason is Reason.OK]
    assert driving, "the governor never passed the pilot's output"
    calibration = Calibration()
    for sent in driving:
        assert sent.output_us == (
            calibration.steering_us(sent.command.steering),
            calibration.throttle_us(sent.command.throttle),
        )
    assert any(sent.output_us[1] > calibration.throttle.centre_us for sent in driving)
    if bridge == "serial-emu":
        # bytes flowed both ways and every COMMAND frame was accepted by the board
        assert link["bytes_to_board"] > 10 * link["frames_sent"]
        assert link["status_frames_received"] > 0
        assert link["board_good_frames"] == link["frames_sent"]
        assert link["board_crc_errors"] == 0 and link["board_sequence_gaps"] == 0
    elif bridge == "can-emu":
        assert link["frames_to_node"] >= link["commands_sent"]
        assert link["node_bad_frames"] == 0 and link["frames_from_node"] > 0


def test_model_camera_renders_at_the_contract_size(model_path) -> None:
    pilot = load_pilot(model_path)
    world = make_world(EvalSettings(track="generated"), pilot.frame_size)
    assert (world.camera_config.height, world.camera_config.width) == (12, 16)


def test_calibration_reaches_the_simulated_servo() -> None:
    """An inverted steering calibration writes mirrored pulses; the simulated servo reads
    them back through the same calibration, so the car must drive the same way."""
    steering = ChannelCalibration(low_us=1100, centre_us=1520, high_us=1900)
    calibration = Calibration(steering=steering)
    settings = EvalSettings(track="generated", duration_s=3.0, push_m=0.0, calibration=calibration)
    result = run_evaluation(settings, ExpertPilot)
    assert result.link["pulses_match_calibration"]
    assert {sent.output_us[0] for sent in result.tap.commands} - {1520}
    assert result.metrics.deviations == 0
    assert result.metrics.distance_m > 3.0


# --- real time --------------------------------------------------------------------------------
def test_realtime_run_meets_deadlines_and_records_latency(model_path) -> None:
    pilot = load_pilot(model_path)
    settings = EvalSettings(track="generated", mode="realtime", duration_s=2.0, push_m=0.0)
    result = run_evaluation(settings, pilot)
    loop = result.metrics.loop
    assert result.metrics.ended_by == "duration"
    assert 1.8 <= result.wall_time_s <= 4.0  # the wall clock sets the pace
    assert loop["deadline_misses"] == 0
    assert loop["skipped_ticks"] <= 1  # a loaded CI core may cost one tick, never a burst
    assert loop["ticks"] >= 35
    for key in ("infer_ms", "overhead_ms", "emit_lateness_us"):
        figures = loop[key]
        assert figures["count"] > 0 and figures["p99"] is not None
    assert loop["infer_ms"]["p50"] > 0.0  # real onnxruntime time, not lockstep's zero
    assert result.link["pulses_match_calibration"]
    assert result.metrics.distance_m > 0.3
    # the simulator kept up: its work before each deadline finished in time (almost always)
    assert result.metrics.run["sim_overruns"] <= 2


def test_realtime_clock_follows_the_wall_clock() -> None:
    world = make_world(EvalSettings(track="generated"), None)
    runner = SimRunner(world)
    clock = RealTimeSimClock(runner)
    start = clock.now_ns()
    clock.sleep_until(start + 100_000_000)
    assert clock.now_ns() >= start + 100_000_000
    assert world.time_ns >= 100_000_000 - 1  # the world caught up with the wall clock


# --- latency, stop conditions ---------------------------------------------------------------
def _first_moving_ns(world) -> int:
    speeds = np.asarray(world.log.speed)
    return int(np.asarray(world.log.time_ns)[np.argmax(speeds > 0.01)])


def test_added_latency_delays_actuation_by_that_much() -> None:
    base = EvalSettings(track="generated", bridge="direct", duration_s=1.5, push_m=0.0)
    prompt = run_evaluation(base, ExpertPilot)
    delayed = run_evaluation(replace(base, latency_ms=100.0), ExpertPilot)
    shift_ns = _first_moving_ns(delayed.world) - _first_moving_ns(prompt.world)
    assert abs(shift_ns - 100_000_000) <= 10_000_000  # one integration step
    assert delayed.metrics.run["latency_ms"] == 100.0


class CrashingPilot(Pilot):
    """Every inference raises: the governor must hold neutral and the run must end."""

    name = "crashing"

    def reset(self) -> None:
        pass

    def push(self, frame: RgbdFrame) -> None:
        pass

    @property
    def ready(self) -> bool:
        return True

    def infer(self) -> tuple[float, float]:
        raise RuntimeError("model exploded")


def test_crashed_pilot_gives_a_result_not_a_hang() -> None:
    settings = EvalSettings(track="generated", laps=2, stuck_s=2.0)
    result = run_evaluation(settings, CrashingPilot())
    metrics = result.metrics
    assert metrics.ended_by == "stuck"
    assert metrics.laps_completed == 0 and metrics.lap_times_s == ()
    assert metrics.loop["reasons"].get("inference_error", 0) > 30
    assert metrics.distance_m < 0.01
    assert format_table(metrics).splitlines()[0].split() == ["laps", "completed", "0"]


# --- the sim: source and sim:// bridge on their own (as mac-run opens them) -----------------
def test_sim_source_and_bridge_from_urls_drive_one_car() -> None:
    clock = VirtualClock()
    source = create_source("sim:generated?width=32&height=24", clock)
    with pytest.raises(BridgeError, match="open the source"):
        create_bridge("sim://generated", clock).open()
    source.open()
    try:
        assert source.has_depth and source.frame_size == (24, 32)
        bridge = create_bridge("sim://generated", clock)
        bridge.open()
        # the camera starts with the first request; its frames come 5 ms before each tick
        assert source.latest() is None
        clock.advance(50_000_000)
        frame = source.latest()
        assert frame is not None and frame.rgb.shape == (24, 32, 3)
        assert frame.capture_ns == clock.now_ns() - 5_000_000
        assert frame.depth is not None and frame.depth.dtype == np.float32
        for tick in range(40):
            bridge.send(Command(steering=0.0, throttle=0.4, tick=tick))
            clock.advance(50_000_000)
        later = source.latest()
        assert later.sequence > frame.sequence
        assert later.capture_ns <= clock.now_ns() < later.capture_ns + NS_PER_S // 20
        world = source.runner.world
        assert world.progress_m > 1.0  # the bridge's throttle moved the source's car
        bridge.close()
    finally:
        source.close()


@pytest.mark.parametrize(
    "url, message",
    [
        ("sim:", "name a track"),
        ("sim:generated?fps=x", "not an integer"),
        ("sim:generated?colour=1", "unknown option"),
        ("sim:no_such_track.json", "no such track"),
    ],
)
def test_bad_sim_urls_are_one_line_errors(url: str, message: str) -> None:
    with pytest.raises(UserError, match=message):
        create_source(url, VirtualClock()).open()


# --- mac-sil eval / latency-sweep -----------------------------------------------------------
def test_eval_cli_writes_metrics_json_and_plot(tmp_path, capsys) -> None:
    out, png = tmp_path / "eval.json", tmp_path / "eval.png"
    status = cli.main(
        [
            "eval",
            "--expert",
            "--track",
            "generated",
            "--laps",
            "1",
            "--quiet",
            "--json",
            str(out),
            "--plot",
            str(png),
        ]
    )
    assert status == 0
    document = json.loads(out.read_text())
    assert_eval_document_keys(document)
    assert document["laps_completed"] == 1 and len(document["lap_times_s"]) == 1
    assert document["loop"]["ticks"] > 200 and "infer_ms" in document["loop"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = capsys.readouterr().out
    assert "laps completed" in table and "lap time" in table and "infer ms" in table
    lap_rows = table.split(" lap  time (s)\n", 1)[1].split()
    assert lap_rows == ["1", f"{document['lap_times_s'][0]:.2f}"]


def test_eval_cli_exits_1_when_the_run_breaks_and_keeps_what_it_measured(
    tmp_path, capsys, monkeypatch
) -> None:
    """A bridge that raises mid-run is not a result of the pilot: exit 1 with one error
    line, and the table and --json still hold the ticks before it."""
    from sim_harness.bridge import SimBridge

    original = SimBridge._send
    sent = []

    def failing_send(self, command: Command) -> None:
        sent.append(command)
        if len(sent) == 100:
            raise OSError("the motor link went away")
        original(self, command)

    monkeypatch.setattr(SimBridge, "_send", failing_send)
    out = tmp_path / "eval.json"
    arguments = "eval --expert --track generated --laps 1 --bridge sim:// --quiet --json"
    status = cli.main([*arguments.split(), str(out)])
    captured = capsys.readouterr()
    assert status == 1
    errors = [line for line in captured.err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "the motor link went away" in errors[0]
    document = json.loads(out.read_text())
    assert document["ended_by"] == "error" and document["sim_time_s"] >= 4.9  # 99 ticks
    assert "laps completed" in captured.out


def test_eval_cli_bad_model_is_one_line_error(tmp_path, capsys) -> None:
    status = cli.main(["eval", "--model", str(tmp_path / "missing.onnx"), "--track", "generated"])
    assert status == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error: ") and "missing.onnx" in error and "\n" not in error


def test_eval_cli_refuses_unwritable_output_before_running(tmp_path, capsys) -> None:
    status = cli.main(
        ["eval", "--expert", "--track", "generated", "--json", str(tmp_path / "no" / "x.json")]
    )
    assert status == 2
    assert "no such folder" in capsys.readouterr().err


def test_latency_sweep_cli(tmp_path, capsys) -> None:
    out, png = tmp_path / "sweep.json", tmp_path / "sweep.png"
    status = cli.main(
        [
            "latency-sweep",
            "--expert",
            "--track",
            "generated",
            "--laps",
            "1",
            "--quiet",
            "--bridge",
            "direct",
            "--latencies",
            "0,150",
            "--json",
            str(out),
            "--plot",
            str(png),
            "--push-m",
            "0",
        ]
    )
    assert status == 0
    document = json.loads(out.read_text())
    assert document["latencies_ms"] == [0.0, 150.0]
    runs = document["runs"]
    assert [run["run"]["latency_ms"] for run in runs] == [0.0, 150.0]
    assert all(run["laps_completed"] == 1 for run in runs)
    # latency costs something: the delayed car strays further from the centre line
    assert runs[1]["cte_mean_m"] > runs[0]["cte_mean_m"]
    assert png.stat().st_size > 1000
    assert "added ms" in capsys.readouterr().out
