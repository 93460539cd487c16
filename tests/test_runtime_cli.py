"""`mac-run` as a process: a replay tub driven through a real ONNX model, every start-up
error (one line, exit 2, fast, nothing moved), SIGTERM -> neutral, kill -9 -> tub intact."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from mac_runtime.tub import IMAGE_KEY, TubReader, TubWriter
from tests.onnx_models import (
    build_mean_channel_model,
    expected_steering,
    make_contract,
    mean_channel_model,
    write_model,
)
from tests.runtime_fixtures import SPY_MAIN, frame_value, read_spy_log, write_replay_tub

ROOT = Path(__file__).resolve().parents[1]
SUMMARY_KEYS = {
    "ticks",
    "inferences",
    "skipped_ticks",
    "deadline_misses",
    "infer_ms",
    "overhead_ms",
    "emit_lateness_us",
    "reasons",
}
# Limits loose enough that the command equals the pilot's output (checked below).
FREE_FLAGS = [
    "--throttle-max",
    "1",
    "--steering-slew-per-tick",
    "2",
    "--throttle-slew-per-tick",
    "2",
]


def mac_run(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", SPY_MAIN, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", SPY_MAIN, *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_records(tub: Path, count: int, process: subprocess.Popen, timeout: float = 20):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, process.communicate()
        catalog = tub / "catalog_0.catalog"
        if catalog.exists() and catalog.read_text().count("\n") >= count:
            return
        time.sleep(0.05)
    raise AssertionError(f"fewer than {count} telemetry records after {timeout} s")


@pytest.fixture(scope="module")
def assets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("assets")
    return {
        "tub": write_replay_tub(folder / "tub", frames=30),
        "rgb_tub": write_replay_tub(folder / "rgb_tub", frames=5, depth=False),
        "big_tub": write_replay_tub(folder / "big_tub", frames=5, height=24, width=32),
        "model": mean_channel_model(
            folder / "pilot.onnx", layout="NCTHW", seq_len=3, steering_time=-1
        ),
        "folder": folder,
    }


# --- driving -------------------------------------------------------------------------------
def test_drives_a_replay_tub_through_a_real_model(tmp_path: Path, assets) -> None:
    telemetry = tmp_path / "telemetry"
    summary_path = tmp_path / "summary.json"
    spy = tmp_path / "spy.log"
    result = mac_run(
        "--model",
        str(assets["model"]),
        "--source",
        f"replay:{assets['tub']}",
        "--bridge",
        f"spy://{spy}",
        "--ticks",
        "16",
        "--telemetry",
        str(telemetry),
        "--summary",
        str(summary_path),
        *FREE_FLAGS,
    )
    assert result.returncode == 0, result.stderr
    assert "ticks 16" in result.stdout  # the summary on stdout
    summary = json.loads(summary_path.read_text())
    assert SUMMARY_KEYS <= set(summary)
    for key in ("infer_ms", "overhead_ms", "emit_lateness_us"):
        assert {"p50", "p99", "max"} <= set(summary[key])
    assert summary["ticks"] == 16 and summary["inferences"] == 14
    assert summary["reasons"]["warmup"] == 2 and summary["reasons"]["shutdown"] == 1
    assert summary["infer_ms"]["count"] == 14 and summary["infer_ms"]["p50"] > 0

    records = list(TubReader(telemetry).records())
    assert len(records) == 17  # 16 ticks + the shutdown command
    sent = [event for event in read_spy_log(spy) if event["event"] == "send"]
    for record, event in zip(records, sent, strict=False):
        # The tub records the command actually sent.
        assert (record["command/angle"], record["command/throttle"]) == (
            event["steering"],
            event["throttle"],
        )
        assert record["safety/reason"] == event["reason"]
        for key in (
            "user/mode",
            "loop/tick",
            "loop/capture_ns",
            "loop/emit_ns",
            "loop/infer_ms",
            "loop/deadline_miss",
        ):
            assert key in record
    # The pilot's own output: absent while it could not run (warm-up).
    assert all("pilot/angle" not in r for r in records if r["safety/reason"] == "warmup")
    assert {r["user/mode"] for r in records} == {"local"}  # no controller: the pilot drives
    driven = [record for record in records if record["safety/reason"] == "ok"]
    assert len(driven) >= 10  # a loaded test machine may miss a deadline or two
    for record in driven:
        assert (record["pilot/angle"], record["pilot/throttle"]) == (
            record["command/angle"],
            record["command/throttle"],
        )
        value = frame_value(record["loop/frame_sequence"]) / 255.0
        assert record["pilot/angle"] == pytest.approx(expected_steering(value), abs=2.5 / 255)
        assert record["pilot/throttle"] == pytest.approx(0.25)
        assert record["loop/emit_ns"] >= record["loop/capture_ns"] + 40_000_000
    assert records[-1]["safety/reason"] == "shutdown"
    assert sent[-1]["reason"] == "shutdown"  # and the bridge's close sent neutral again


def test_example_car_toml_is_valid_and_flags_override_it(tmp_path: Path, assets) -> None:
    spy = tmp_path / "spy.log"
    result = mac_run(
        "--config",
        str(ROOT / "examples" / "car.toml"),
        "--model",
        str(assets["model"]),
        "--source",
        f"replay:{assets['tub']}",
        "--bridge",
        f"spy://{spy}",
        "--telemetry",
        "",
        "--start-policy",
        "pad",
        "--ticks",
        "4",
        "--summary",
        str(tmp_path / "s.json"),
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "s.json").read_text())
    assert "warmup" not in summary["reasons"]  # pad: drives from the first frame
    assert summary["inferences"] == 4
    assert not (ROOT / "examples" / "telemetry").exists()


def test_replay_without_loop_stops_at_the_end_of_the_tub(tmp_path: Path, assets) -> None:
    result = mac_run(
        "--model",
        str(assets["model"]),
        "--source",
        f"replay:{assets['folder'] / 'big_tub'}",
        "--resize",
        "--bridge",
        "null://",
        "--summary",
        str(tmp_path / "s.json"),
        "--quiet",
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout == ""
    summary = json.loads((tmp_path / "s.json").read_text())
    # Five records, one per tick; a tick the machine was too busy to run is skipped and its
    # record with it (the replay follows the clock), never replayed late.
    assert summary["ticks"] + summary["skipped_ticks"] == 5, summary


# --- start-up errors -----------------------------------------------------------------------
def start_up_cases(assets: dict[str, Path], folder: Path) -> dict[str, tuple[list[str], str]]:
    junk = folder / "junk.onnx"
    junk.write_bytes(b"not an onnx model" * 8)
    bare = write_model(
        build_mean_channel_model(make_contract(), embed_contract=False), folder / "bare.onnx"
    )
    misfit = write_model(
        build_mean_channel_model(make_contract(seq_len=3), input_shape=(1, 4, 4, 12, 16)),
        folder / "misfit.onnx",
    )
    unknown_key = folder / "unknown.toml"
    unknown_key.write_text("[loop]\nrate_hz = 20.0\nlatncy_ms = 30.0\n")
    bad_latency = folder / "latency.toml"
    bad_latency.write_text("[loop]\nlatency_ms = 80.0\n")
    bad_type = folder / "type.toml"
    bad_type.write_text('[safety]\nthrottle_max = "fast"\n')
    not_toml = folder / "broken.toml"
    not_toml.write_text("[loop\nrate_hz = \n")
    a_file = folder / "a_file"
    a_file.write_text("x")
    model, tub = str(assets["model"]), f"replay:{assets['tub']}"
    return {
        "missing model": (["--model", str(folder / "nope.onnx"), "--source", tub], "nope.onnx"),
        "not onnx": (["--model", str(junk), "--source", tub], "cannot load"),
        "no contract": (["--model", str(bare), "--source", tub], "mac.contract"),
        "contract vs graph": (["--model", str(misfit), "--source", tub], "[1, 4, 4, 12, 16]"),
        "rgb source": (["--model", model, "--source", f"replay:{assets['rgb_tub']}"], "RGB only"),
        "frame size": (["--model", model, "--source", f"replay:{assets['big_tub']}"], "24x32"),
        "unknown source": (["--model", model, "--source", "tape:1"], "unknown scheme"),
        "missing tub": (["--model", model, "--source", f"replay:{folder / 'none'}"], "none"),
        "bad source option": (["--model", model, "--source", f"{tub}?speed=2"], "speed"),
        "no camera": (["--model", model, "--source", "camera:7"], "camera"),
        "no realsense": (["--model", model, "--source", "realsense:"], "RealSense"),
        "unknown bridge": (
            ["--model", model, "--source", tub, "--bridge", "pigeon://"],
            "unknown scheme",
        ),
        "missing calibration": (
            ["--model", model, "--source", tub, "--calibration", str(folder / "cal.toml")],
            "cal.toml",
        ),
        "unknown config key": (
            ["--config", str(unknown_key), "--model", model, "--source", tub],
            "latncy_ms",
        ),
        "latency too long": (
            ["--config", str(bad_latency), "--model", model, "--source", tub],
            "[loop].latency_ms",
        ),
        "config type": (
            ["--config", str(bad_type), "--model", model, "--source", tub],
            "throttle_max",
        ),
        "not toml": (["--config", str(not_toml), "--model", model, "--source", tub], "TOML"),
        "missing config": (["--config", str(folder / "car.toml")], "car.toml"),
        "bad flag value": (["--model", model, "--source", tub, "--rate-hz", "fast"], "--rate-hz"),
        "bad flag limit": (
            ["--model", model, "--source", tub, "--throttle-max", "2"],
            "--throttle-max",
        ),
        "unknown flag": (["--model", model, "--source", tub, "--turbo"], "--turbo"),
        "no source": (["--model", model], "no source"),
        "telemetry on a file": (
            ["--model", model, "--source", tub, "--telemetry", str(a_file / "tub")],
            "a_file",
        ),
        "summary folder": (
            ["--model", model, "--source", tub, "--summary", str(folder / "no" / "s.json")],
            "does not exist",
        ),
        "bad providers": (["--model", model, "--source", tub, "--providers", "GPU"], "GPU"),
    }


CASE_NAMES = [
    "missing model",
    "not onnx",
    "no contract",
    "contract vs graph",
    "rgb source",
    "frame size",
    "unknown source",
    "missing tub",
    "bad source option",
    "no camera",
    "no realsense",
    "unknown bridge",
    "missing calibration",
    "unknown config key",
    "latency too long",
    "config type",
    "not toml",
    "missing config",
    "bad flag value",
    "bad flag limit",
    "unknown flag",
    "no source",
    "telemetry on a file",
    "summary folder",
    "bad providers",
]


@pytest.fixture(scope="module")
def start_up_results(assets, tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple]:
    """Every start-up case run once as its own mac-run process, two at a time."""
    folder = tmp_path_factory.mktemp("start_up")
    cases = start_up_cases(assets, folder)
    assert sorted(cases) == sorted(CASE_NAMES)

    def run_case(name: str) -> tuple:
        args, _fragment = cases[name]
        spy = folder / f"spy-{name.replace(' ', '_')}.log"
        if "--bridge" not in args:
            args = [*args, "--bridge", f"spy://{spy}"]
        started = time.monotonic()
        result = mac_run(*args, "--ticks", "5", timeout=10)
        return result, time.monotonic() - started, read_spy_log(spy)

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(CASE_NAMES, pool.map(run_case, CASE_NAMES), strict=True))


@pytest.mark.parametrize("case", CASE_NAMES)
def test_start_up_error(case: str, assets, start_up_results, tmp_path: Path) -> None:
    result, elapsed, spy_events = start_up_results[case]
    fragment = start_up_cases(assets, tmp_path)[case][1]
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    assert fragment in lines[0]
    assert elapsed < 5.0
    # Nothing moved: no command other than neutral ever reached the bridge.
    for event in spy_events:
        if event["event"] == "send":
            assert (event["steering"], event["throttle"]) == (0.0, 0.0)


# --- signals and crashes -------------------------------------------------------------------
def test_sigterm_sends_neutral_closes_and_exits_zero(tmp_path: Path, assets) -> None:
    telemetry, spy, summary = tmp_path / "telemetry", tmp_path / "spy.log", tmp_path / "s.json"
    process = spawn(
        "--model",
        str(assets["model"]),
        "--source",
        f"replay:{assets['tub']}?loop=true",
        "--bridge",
        f"spy://{spy}",
        "--telemetry",
        str(telemetry),
        "--summary",
        str(summary),
        *FREE_FLAGS,
    )
    try:
        wait_for_records(telemetry, 4, process)
        process.send_signal(signal.SIGUSR1)  # e-stop
        time.sleep(0.3)
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, stderr
    records = list(TubReader(telemetry).records())
    reasons = [record["safety/reason"] for record in records]
    assert "ok" in reasons and "estop" in reasons
    assert reasons[-1] == "shutdown"
    assert (records[-1]["command/angle"], records[-1]["command/throttle"]) == (0.0, 0.0)
    events = read_spy_log(spy)
    assert events[-1]["event"] == "close"
    sends = [event for event in events if event["event"] == "send"]
    assert sends[-1]["reason"] == "shutdown" and sends[-1]["throttle"] == 0.0
    after_estop = reasons[reasons.index("estop") :]
    assert set(after_estop) <= {"estop", "shutdown"}  # latched until the end
    document = json.loads(summary.read_text())
    assert document["reasons"]["shutdown"] == 1


def test_kill_9_leaves_a_readable_tub(tmp_path: Path, assets) -> None:
    telemetry = tmp_path / "telemetry"
    process = spawn(
        "--model",
        str(assets["model"]),
        "--source",
        f"replay:{assets['tub']}?loop=true",
        "--bridge",
        "null://",
        "--telemetry",
        str(telemetry),
        "--telemetry-frames",
    )
    try:
        wait_for_records(telemetry, 8, process)
        os.kill(process.pid, signal.SIGKILL)
        process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == -signal.SIGKILL
    reader = TubReader(telemetry)
    records = list(reader.records())
    assert len(records) >= 8
    assert [record["_index"] for record in records] == list(range(len(records)))
    for record in records:
        assert record["safety/reason"] in {"warmup", "ok", "slew", "hold", "deadline_miss"}
        assert reader.image(record).shape == (12, 16, 3)  # every frame it names is there
    # ... and it takes more records (a new session) without losing the old ones.
    with TubWriter(telemetry, reader.inputs, reader.manifest.types) as writer:
        writer.write({"command/angle": 0.0, "command/throttle": 0.0, "safety/reason": "ok"})
    assert len(TubReader(telemetry)) == len(records) + 1
    assert IMAGE_KEY in reader.inputs


@pytest.mark.skipif(
    not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs Linux affinity and two CPUs to tell a pinned thread from a free one",
)
def test_cpu_affinity_reaches_every_thread_of_the_run(tmp_path: Path, assets) -> None:
    # Linux keeps affinity per thread: it must be set before onnxruntime, the replay reader
    # and the tub writer start their threads, or they keep running everywhere.
    cpu = min(os.sched_getaffinity(0))
    telemetry = tmp_path / "telemetry"
    process = spawn(
        "--model", str(assets["model"]),
        "--source", f"replay:{assets['tub']}?rate=5",
        "--bridge", "null://",
        "--threads", "2",
        "--cpu-affinity", str(cpu),
        "--telemetry", str(telemetry),
        "--ticks", "200",
    )  # fmt: skip
    try:
        wait_for_records(telemetry, 3, process)
        allowed = {
            status.parent.name: line.split(":", 1)[1].strip()
            for status in Path(f"/proc/{process.pid}/task").glob("*/status")
            for line in status.read_text().splitlines()
            if line.startswith("Cpus_allowed_list:")
        }
    finally:
        process.terminate()
        process.communicate(timeout=30)
    assert len(allowed) > 1, allowed  # the loop is not alone: workers and readers exist
    assert set(allowed.values()) == {str(cpu)}, allowed
