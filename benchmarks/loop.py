"""The control loop's own cost and timing, per pilot architecture.

    .venv/bin/python benchmarks/loop.py [--arch rnn_lstm rnn_gru cnn3d cnn3d_res cnn3d:20]
        [--ticks 10000] [--wall-ticks 2000] [--wall-arch rnn_lstm]
        [--reference-ticks 400] [--record [--record-ticks 600]] [--work DIR] [--json out.json]

Per architecture (untrained weights from `mac-export --arch NAME --untrained`, RGB-D
120x160; `NAME:T` for another window length):

- lockstep: `--ticks` ticks on a virtual clock, replay source (looping, decoding and
  preprocessing ahead on its own thread as in mac-run, the preparer's worker writing the
  next frame into the pilot's ring: `in place` is the share of pushes that found it there;
  then once more preloaded, the pilot preprocessing on the loop thread), null
  bridge, no telemetry: loop overhead per tick (everything outside the pilot's inference)
  p50/p99/max against the 0.3 ms goal, and inference time for scale; `yield us`, the p99
  wall time of one virtual sleep (it takes no virtual time but hands the GIL to the
  decoder and preparer threads, and the loop thread may wait to get it back: waiting, which
  overhead leaves out as in a wall-clock run, where a real sleep covers it); the same run again
  timed in the thread's CPU time (`cpu p99`: what the tick's work costs when other
  processes on a shared machine preempt it, which wall time counts); then 1,000 ticks with
  tub telemetry, since writing the record is part of a real tick;
- allocations: 500 lockstep ticks under tracemalloc: bytes the Python heap keeps per tick
  (retained) and the largest transient allocation inside one tick;
- start-up: `mac-run` as a child process for 20 ticks: peak RSS with the model loaded and
  the time from process start to the first command;

with `--record`, per architecture, `--record-ticks` ticks on the wall clock at 20 Hz (camera
free-running at 30 Hz), three runs side by side: recording off, recording on (the training
tub, RGB JPEG + depth PNG per tick, through the writer thread), and recording on written
through on the control thread (`[telemetry] queue_ticks = 0`, the cost before the writer
thread): loop overhead p50/p99 and the ratio on/off, with the frames and records dropped;

and once, for `--wall-arch`: `--wall-ticks` ticks on the wall clock at 20 Hz: drift (slope
of the emit times against the tick number, vs the nominal period), emit lateness, wake-up
lateness, skipped ticks; side by side with DonkeyCar's relative sleep (`sleep(period -
elapsed)` after each loop) doing the same work for `--reference-ticks` ticks.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mac_runtime.bridge import NullBridge  # noqa: E402
from mac_runtime.clock import VirtualClock, WallClock  # noqa: E402
from mac_runtime.controller import DriveMode, SetMode, SetRecording  # noqa: E402
from mac_runtime.drive_control import DriveControl  # noqa: E402
from mac_runtime.governor import SafetyLimits  # noqa: E402
from mac_runtime.loop import ControlLoop, LoopConfig  # noqa: E402
from mac_runtime.loop_stats import Percentiles  # noqa: E402
from mac_runtime.messages import RgbdFrame  # noqa: E402
from mac_runtime.pilot import load_pilot  # noqa: E402
from mac_runtime.replay import ReplaySource  # noqa: E402
from mac_runtime.scripted_controller import ScriptedController, ScriptStep  # noqa: E402
from mac_runtime.telemetry import (  # noqa: E402
    MemoryTelemetry,
    RecordingTub,
    Telemetry,
    TickRecord,
    TubTelemetry,
)
from mac_runtime.tub import DEPTH_KEY, IMAGE_KEY, TubWriter  # noqa: E402
from mac_runtime.tub_writer import DEFAULT_QUEUE_TICKS, TickWriter  # noqa: E402

OVERHEAD_GOAL_MS = 0.3  # issue #3: loop overhead p99 <= 0.3 ms
DEFAULT_ARCHS = ["rnn_lstm", "rnn_gru", "cnn3d", "cnn3d_res"]
TUB_FRAMES = 100


def export_model(arch: str, work: Path) -> Path:
    name, _, seq_len = arch.partition(":")
    path = work / f"{name}_T{seq_len or 'default'}.onnx"
    if not path.exists():
        command = [
            sys.executable,
            "-m",
            "export.cli",
            "--arch",
            name,
            "--untrained",
            "-o",
            str(path),
            "--windows",
            "1",
        ]
        if seq_len:
            command += ["--seq-len", seq_len]
        subprocess.run(command, cwd=ROOT, check=True, capture_output=True, text=True)
    return path


def write_tub(path: Path, frames: int = TUB_FRAMES) -> Path:
    if (path / "manifest.json").exists():
        return path
    rng = np.random.default_rng(0)
    rows = np.linspace(0.0, 1.0, 120, dtype=np.float32)[:, None]
    with TubWriter(path, [IMAGE_KEY, DEPTH_KEY], ["image_array", "depth_array"]) as writer:
        for index in range(frames):
            shade = (rows * 200 + 20 * np.sin(index / 5.0)).clip(0, 255)
            rgb = np.repeat(shade[:, :, None], 160, axis=1).repeat(3, axis=2)
            rgb = (rgb + rng.integers(0, 20, rgb.shape)).clip(0, 255).astype(np.uint8)
            depth = np.broadcast_to(0.5 + 4.0 * rows, (120, 160)).astype(np.float32)
            writer.write({IMAGE_KEY: rgb, DEPTH_KEY: depth})
    return path


CAMERA_HZ = 30.0


def make_loop(
    model: Path,
    tub: Path,
    clock,
    telemetry: Telemetry | None = None,
    rate_hz: float = 20.0,
    stopwatch=time.perf_counter_ns,
    preload: bool = True,
) -> ControlLoop:
    """`preload=False`: the replay decodes (and preprocesses for the pilot) ahead on its own
    thread, as in mac-run; `preload=True`: every record decoded at open, the pilot
    preprocesses on the loop thread."""
    pilot = load_pilot(model)
    options = f"loop=true&preload={'true' if preload else 'false'}&rate={rate_hz:g}"
    source = ReplaySource(f"replay:{tub}?{options}", clock)
    bridge = NullBridge("null://", clock)
    return ControlLoop(
        LoopConfig(), pilot, source, bridge, clock, SafetyLimits(), telemetry, stopwatch=stopwatch
    )


class AllocationProbe(Telemetry):
    """Called once per tick: the tracemalloc peak since the previous tick, then reset.
    Stores into preallocated arrays, so the probe itself keeps nothing per tick."""

    def __init__(self, capacity: int) -> None:
        self.transient = np.zeros(capacity, dtype=np.int64)
        self.current = np.zeros(capacity, dtype=np.int64)
        self.count = 0

    def record(self, record: TickRecord, frame: RgbdFrame | None) -> None:
        if self.count == len(self.current):
            return
        current, peak = tracemalloc.get_traced_memory()
        self.current[self.count] = current
        if self.count:
            self.transient[self.count] = peak - self.current[self.count - 1]
        self.count += 1
        tracemalloc.reset_peak()


class TimedVirtualClock(VirtualClock):
    """A virtual clock that times its own sleeps: each takes no virtual time, but yields the
    GIL (`VirtualClock.sleep_until`), and the loop thread may wait for it to come back."""

    def __init__(self) -> None:
        super().__init__()
        self.sleeps_ns: list[int] = []

    def sleep_until(self, deadline_ns: int) -> None:
        started = time.perf_counter_ns()
        super().sleep_until(deadline_ns)
        self.sleeps_ns.append(time.perf_counter_ns() - started)


def lockstep(model: Path, tub: Path, ticks: int, work: Path) -> dict[str, Any]:
    clock = TimedVirtualClock()
    loop = make_loop(model, tub, clock, preload=False)
    summary = loop.run(ticks=ticks)
    preparer = loop.pilot.preparer
    results: dict[str, Any] = {
        "ticks": ticks,
        "overhead_ms": summary.overhead_ms.to_dict(),
        "infer_ms": summary.infer_ms.to_dict(),
        "yield_us": Percentiles.of(np.array(clock.sleeps_ns), 1e3).to_dict(),
        "prepared_ahead": round(preparer.taken / max(summary.inferences, 1), 3),
        "in_place": round(preparer.in_place / max(summary.inferences, 1), 3),
    }
    loop.source.close()
    in_cpu_time = make_loop(
        model, tub, VirtualClock(), stopwatch=time.thread_time_ns, preload=False
    )
    results["overhead_cpu_ms"] = in_cpu_time.run(ticks=ticks).overhead_ms.to_dict()
    in_cpu_time.source.close()
    # The same run with the frames preloaded: the pilot preprocesses on the loop thread.
    preloaded = make_loop(model, tub, VirtualClock()).run(ticks=ticks)
    results["overhead_preloaded_ms"] = preloaded.overhead_ms.to_dict()
    telemetry_path = Path(tempfile.mkdtemp(dir=work, prefix="telemetry_"))
    with TubTelemetry(telemetry_path / "tub") as telemetry:
        with_tub = make_loop(model, tub, VirtualClock(), telemetry).run(ticks=1_000)
    results["overhead_with_telemetry_ms"] = with_tub.overhead_ms.to_dict()
    results["telemetry_ms"] = with_tub.telemetry_ms.to_dict()
    probe = AllocationProbe(capacity=600)
    loop = make_loop(model, tub, VirtualClock(), probe)
    loop.run(ticks=50)  # warm every code path first
    probe.count = 0
    tracemalloc.start()
    try:
        loop.run(ticks=500)
    finally:
        tracemalloc.stop()
    steady = probe.current[50 : probe.count]  # after the first ticks settle
    transient = probe.transient[1 : probe.count]
    results["retained_bytes_per_tick"] = round(float(steady[-1] - steady[0]) / (len(steady) - 1), 1)
    results["transient_bytes_per_tick"] = {
        "p50": int(np.percentile(transient, 50)),
        "max": int(np.max(transient)),
    }
    return results


RECORD_RUNS = (("off", None), ("queued", DEFAULT_QUEUE_TICKS), ("write_through", 0))


def recording_cost(model: Path, tub: Path, work: Path, ticks: int) -> dict[str, Any]:
    """Recording off / on / on written through, on the wall clock (see the docstring). A
    scripted controller switches to `local` (the pilot drives) and, in the recording runs,
    turns recording on at the first tick; the off run has the same controller."""
    results: dict[str, Any] = {}
    for label, queue_ticks in RECORD_RUNS:
        clock = WallClock(spin_ns=1_000_000)
        events: tuple = (SetMode(DriveMode.LOCAL),)
        if queue_ticks is not None:
            events += (SetRecording(True),)
        controller = ScriptedController("script:bench", clock, [ScriptStep(0, events=events)])
        drive = DriveControl([controller], pilot_available=True)
        writer = recording = None
        if queue_ticks is not None:
            writer = TickWriter(queue_ticks)
            path = Path(tempfile.mkdtemp(dir=work, prefix=f"record_{label}_")) / "tub"
            recording = RecordingTub(path, depth=True, writer=writer)
        loop = ControlLoop(
            LoopConfig(),
            load_pilot(model),
            ReplaySource(f"replay:{tub}?loop=true&preload=true&rate={CAMERA_HZ:g}", clock),
            NullBridge("null://", clock),
            clock,
            SafetyLimits(),
            None,
            drive=drive,
            recording=recording,
        )
        summary = loop.run(ticks=ticks)
        drive.close()
        entry: dict[str, Any] = {"overhead_ms": summary.overhead_ms.to_dict()}
        if writer is not None:
            writer.close()
            entry.update(
                records=recording.records,
                dropped_frames=writer.dropped_frames,
                dropped_records=writer.dropped_records,
                queue_ms=summary.telemetry_ms.to_dict(),
            )
        results[label] = entry
    return results


def start_up(model: Path, tub: Path, work: Path) -> dict[str, Any]:
    summary_path = work / "startup_summary.json"
    started_ns = time.monotonic_ns()
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mac_runtime.cli",
            "--model",
            str(model),
            "--source",
            f"replay:{tub}",
            "--bridge",
            "null://",
            "--ticks",
            "20",
            "--summary",
            str(summary_path),
            "--quiet",
        ],
        cwd=ROOT,
    )
    _, status, usage = os.wait4(process.pid, 0)
    process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode != 0:
        raise RuntimeError(f"mac-run failed for {model}")
    summary = json.loads(summary_path.read_text())
    return {
        "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),  # Linux: kilobytes
        "first_command_s": round((summary["first_emit_ns"] - started_ns) / 1e9, 3),
    }


def wall_clock(model: Path, tub: Path, ticks: int) -> dict[str, Any]:
    clock = WallClock(spin_ns=1_000_000)
    telemetry = MemoryTelemetry()
    # Frames free-run at 30 Hz, as a USB camera does, unsynchronised with the 20 Hz loop: a
    # 20 Hz replay in an unlucky phase hands the loop frames up to 50 ms old, older than the
    # fixed latency allows, and every such tick would count as a deadline miss.
    summary = make_loop(model, tub, clock, telemetry, rate_hz=CAMERA_HZ).run(ticks=ticks)
    records = [r for r in telemetry.records[:-1] if r.command.reason.value != "shutdown"]
    tick_numbers = np.array([r.tick for r in records], dtype=np.float64)
    emits = np.array([r.emit_ns for r in records], dtype=np.float64)
    slope, _ = np.polyfit(tick_numbers, emits, 1)
    period = LoopConfig().period_ns
    deadlines = np.array([r.deadline_ns for r in records], dtype=np.float64)
    return {
        "ticks": ticks,
        "drift_ppm": round((slope - period) / period * 1e6, 3),
        "last_tick_late_ms": round((emits[-1] - deadlines[-1]) / 1e6, 3),
        "emit_lateness_us": summary.emit_lateness_us.to_dict(),
        "wake_lateness_us": summary.wake_lateness_us.to_dict(),
        "skipped_ticks": summary.skipped_ticks,
        "deadline_misses": summary.deadline_misses,
        "infer_ms": summary.infer_ms.to_dict(),
        "camera_hz": CAMERA_HZ,
        "frame_age_ms": summary.frame_age_ms.to_dict(),
    }


def relative_sleep_reference(model: Path, tub: Path, ticks: int) -> dict[str, Any]:
    """DonkeyCar's loop: do the work, then sleep(period - elapsed) on time.time()."""
    pilot = load_pilot(model)
    clock = WallClock()
    source = ReplaySource(f"replay:{tub}?loop=true&preload=true", clock)
    source.open()
    period_s = 1.0 / 20.0
    starts = []
    for _ in range(ticks):
        started = time.time()
        starts.append(time.monotonic_ns())
        frame = source.latest()
        pilot.push(frame)
        if pilot.ready:
            pilot.infer()
        elapsed = time.time() - started
        if elapsed < period_s:
            time.sleep(period_s - elapsed)
    source.close()
    starts_array = np.array(starts, dtype=np.float64)
    slope, _ = np.polyfit(np.arange(ticks, dtype=np.float64), starts_array, 1)
    period = period_s * 1e9
    behind_ms = (starts_array[-1] - starts_array[0] - (ticks - 1) * period) / 1e6
    return {
        "ticks": ticks,
        "drift_ppm": round((slope - period) / period * 1e6, 3),
        "behind_after_run_ms": round(behind_ms, 3),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", nargs="+", default=DEFAULT_ARCHS)
    parser.add_argument("--ticks", type=int, default=10_000)
    parser.add_argument("--wall-ticks", type=int, default=2_000)
    parser.add_argument("--wall-arch", default="rnn_lstm")
    parser.add_argument("--reference-ticks", type=int, default=400)
    parser.add_argument(
        "--record", action="store_true", help="also: loop overhead with recording on vs off"
    )
    # The p99 of 200 ticks is the second-worst tick: 600 make it the sixth.
    parser.add_argument("--record-ticks", type=int, default=600)
    parser.add_argument("--work", type=Path, help="folder for models and the tub (kept)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="mac_loop_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    tub = write_tub(work / "replay_tub")
    results: dict[str, Any] = {"architectures": {}}
    for arch in tqdm(args.arch, desc="architectures", unit="arch"):
        model = export_model(arch, work)
        entry = lockstep(model, tub, args.ticks, work)
        entry.update(start_up(model, tub, work))
        if args.record:
            entry["recording"] = recording_cost(model, tub, work, args.record_ticks)
        results["architectures"][arch] = entry
    wall_model = export_model(args.wall_arch, work)
    results["wall_clock"] = {"arch": args.wall_arch, **wall_clock(wall_model, tub, args.wall_ticks)}
    results["relative_sleep_reference"] = relative_sleep_reference(
        wall_model, tub, args.reference_ticks
    )

    print(
        f"\nlockstep, {args.ticks} ticks per architecture (virtual clock, replay decoding and "
        "preprocessing ahead as in mac-run, 'in place': pushes that found their frame "
        "already in the ring, null bridge; 'yield us': p99 of the wall time one virtual "
        "sleep took, which overhead leaves out as a car's real sleep would cover it; "
        "'preload p99': frames preloaded, preprocessed on the loop thread)"
    )
    print(
        f"{'arch':<12} {'infer p50':>9} {'overhead p50':>12} {'p99':>7} {'max':>7} "
        f"{'p99/goal':>8} {'cpu p99':>7} {'cpu/goal':>8} {'yield us':>8} {'ahead':>5} "
        f"{'in place':>8} "
        f"{'preload p99':>11} "
        f"{'+tub p99':>8} {'kept B/tick':>11} {'transient kB':>12} {'RSS MB':>7} "
        f"{'1st cmd s':>9}"
    )
    for arch, entry in results["architectures"].items():
        overhead = entry["overhead_ms"]
        print(
            f"{arch:<12} {entry['infer_ms']['p50']:>9.3f} {overhead['p50']:>12.4f} "
            f"{overhead['p99']:>7.4f} {overhead['max']:>7.3f} "
            f"{overhead['p99'] / OVERHEAD_GOAL_MS:>8.2f} "
            f"{entry['overhead_cpu_ms']['p99']:>7.4f} "
            f"{entry['overhead_cpu_ms']['p99'] / OVERHEAD_GOAL_MS:>8.2f} "
            f"{entry['yield_us']['p99']:>8.1f} "
            f"{entry['prepared_ahead']:>5.2f} {entry['in_place']:>8.2f} "
            f"{entry['overhead_preloaded_ms']['p99']:>11.4f} "
            f"{entry['overhead_with_telemetry_ms']['p99']:>8.3f} "
            f"{entry['retained_bytes_per_tick']:>11.1f} "
            f"{entry['transient_bytes_per_tick']['max'] / 1024:>12.1f} "
            f"{entry['peak_rss_mb']:>7.1f} {entry['first_command_s']:>9.3f}"
        )
    if args.record:
        print(
            f"\nrecording, {args.record_ticks} ticks on the wall clock at 20 Hz per run "
            "(pilot drives; RGB-D training tub)"
        )
        print(
            f"{'arch':<12} {'off p50':>8} {'off p99':>8} {'on p50':>8} {'on p99':>8} "
            f"{'on/off p99':>10} {'dropped':>8} {'through p50':>11} {'through p99':>11} "
            f"{'through/off':>11}"
        )
        for arch, entry in results["architectures"].items():
            runs = entry["recording"]
            off, on, through = runs["off"], runs["queued"], runs["write_through"]
            off_p99 = off["overhead_ms"]["p99"]
            print(
                f"{arch:<12} {off['overhead_ms']['p50']:>8.3f} {off_p99:>8.3f} "
                f"{on['overhead_ms']['p50']:>8.3f} {on['overhead_ms']['p99']:>8.3f} "
                f"{on['overhead_ms']['p99'] / off_p99:>10.2f} "
                f"{on['dropped_frames'] + on['dropped_records']:>8d} "
                f"{through['overhead_ms']['p50']:>11.3f} "
                f"{through['overhead_ms']['p99']:>11.3f} "
                f"{through['overhead_ms']['p99'] / off_p99:>11.2f}"
            )
    wall = results["wall_clock"]
    reference = results["relative_sleep_reference"]
    ratio = abs(wall["drift_ppm"]) / max(abs(reference["drift_ppm"]), 1e-9)
    print(
        f"\nwall clock, {wall['ticks']} ticks at 20 Hz ({wall['arch']}): drift "
        f"{wall['drift_ppm']} ppm, last tick emitted {wall['last_tick_late_ms']} ms after its "
        f"deadline; emit lateness p50 {wall['emit_lateness_us']['p50']} us, p99 "
        f"{wall['emit_lateness_us']['p99']} us, max {wall['emit_lateness_us']['max']} us; "
        f"skipped {wall['skipped_ticks']}, deadline misses {wall['deadline_misses']} "
        f"(camera {wall['camera_hz']:g} Hz, frame age p99 {wall['frame_age_ms']['p99']} ms)"
    )
    print(
        f"relative sleep (DonkeyCar), {reference['ticks']} ticks: drift "
        f"{reference['drift_ppm']} ppm, {reference['behind_after_run_ms']} ms behind schedule; "
        f"absolute deadlines drift {ratio:.4f}x as much"
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
