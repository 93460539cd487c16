"""`mac-sil eval` and `mac-sil latency-sweep`: a pilot through the real runtime on the
simulated car, and the paper's metrics.

    mac-sil eval --model m.onnx --track mini_monaco --laps 30 [--mode lockstep|realtime]
                 [--latency-ms X] [--bridge emu+serial://|emu+can://[?profile=vesc]|sim://]
                 [--json out.json] [--plot out.png]
    mac-sil eval --expert --track generated:7 --laps 5
    mac-sil latency-sweep --model m.onnx --track generated --laps 3
                 [--latencies 0,50,100,150] [--json sweep.json] [--plot sweep.png]

`sim_harness.cli` (mac-sil) adds these subcommands through `add_parsers(subparsers)`.
The exit status is 0 when the evaluation ran (whatever the pilot did: its failures are
results), 1 when the pilot or the bridge raised during the run (the table, `--json` and
`--plot` still hold what was measured up to there), 2 on bad input.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from mac_runtime.errors import UserError
from mac_runtime.loop import LoopConfig
from mac_runtime.pilot import Pilot
from sim_harness.bridge import bridge_url
from sim_harness.cli import add_car_arguments, calibration_from_args, positive_int
from sim_harness.harness import (
    CLOCK_MODES,
    DEFAULT_PUSH_M,
    SIM_LIMITS,
    EvalResult,
    EvalSettings,
    LapProgress,
    PilotMaker,
    expert_pilot_maker,
    load_model_pilot,
    make_world,
    run_evaluation,
)
from sim_harness.metrics import (
    EvalMetrics,
    format_table,
    plot_latency_sweep,
    plot_run,
)

DEFAULT_LATENCIES_MS = (0.0, 50.0, 100.0, 150.0)


def _latencies(text: str) -> list[float]:
    try:
        values = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated milliseconds, e.g. 0,50,100, got {text!r}"
        ) from None
    if not values or any(not math.isfinite(v) or v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected latencies >= 0 ms, got {text!r}")
    return values


def _bridge(text: str) -> str:
    try:
        return bridge_url(text, warn=True)
    except UserError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _add_common(parser: argparse.ArgumentParser, default_laps: int) -> None:
    pilot = parser.add_mutually_exclusive_group(required=True)
    pilot.add_argument("--model", help="exported ONNX pilot (mac-export)")
    pilot.add_argument(
        "--expert", action="store_true", help="the expert driver, as a pilot through the loop"
    )
    parser.add_argument(
        "--track",
        help="mini_monaco, generated[:SEED] or a track JSON file (required, but for eval --sim)",
    )
    parser.add_argument("--laps", type=positive_int, default=default_laps)
    parser.add_argument(
        "--mode",
        choices=CLOCK_MODES,
        default="lockstep",
        help="lockstep: deterministic, as fast as the CPU allows; realtime: the wall clock",
    )
    parser.add_argument(
        "--bridge",
        type=_bridge,
        default="emu+serial://",
        metavar="URL",
        help="emu+serial://: serial bridge + firmware emulator (the whole chain); emu+can:// "
        "(?profile=vesc for a VESC): CAN bridge + node emulator; sim://: pulses straight to "
        "the simulated servo/ESC (old names serial-emu, can-emu, direct still work)",
    )
    add_car_arguments(parser)
    parser.add_argument(
        "--variation", action="store_true", help="vary lighting and colours per frame"
    )
    parser.add_argument("--threads", type=positive_int, default=1, help="onnxruntime threads")
    parser.add_argument(
        "--loop-latency-ms",
        type=float,
        default=LoopConfig().latency_ms,
        help="the loop's fixed frame-to-command latency (mac-run's loop.latency_ms)",
    )
    parser.add_argument(
        "--throttle-max",
        type=float,
        default=SIM_LIMITS.throttle_max,
        help="governor throttle cap (the car's default is 0.5; the simulator allows 1.0)",
    )
    parser.add_argument(
        "--lap-timeout-s",
        type=float,
        default=EvalSettings().lap_timeout_s,
        help="the run stops after laps x this many simulated seconds",
    )
    parser.add_argument(
        "--push-m",
        type=float,
        default=DEFAULT_PUSH_M,
        help="lateral push after the laps, for the response time (0: none)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def add_parsers(subparsers: Any) -> None:
    """Add `eval` and `latency-sweep` to mac-sil's subcommands."""
    evaluate = subparsers.add_parser(
        "eval", help="run a pilot through the runtime on the simulated car; lap metrics"
    )
    _add_common(evaluate, default_laps=30)
    evaluate.add_argument(
        "--latency-ms",
        type=float,
        default=0.0,
        help="added latency: pulses reach the servo/ESC this much later",
    )
    evaluate.add_argument("--json", help="write the metrics document here")
    evaluate.add_argument("--plot", help="write a PNG of lap times and the trajectory here")
    evaluate.add_argument(
        "--telemetry", help="write the loop's tick records to this tub folder (as mac-run)"
    )
    evaluate.add_argument(
        "--sim",
        metavar="URL",
        help="evaluate on a DonkeyCar simulator server instead of --track: "
        "donkeysim://HOST:PORT?scene=NAME (docs/donkeysim.md)",
    )
    evaluate.add_argument(
        "--max-cte", type=float, default=8.0, help="with --sim: off track when |cte| exceeds this"
    )
    evaluate.set_defaults(handler=run_eval)

    sweep = subparsers.add_parser(
        "latency-sweep", help="repeat an evaluation over added latencies: what latency costs"
    )
    _add_common(sweep, default_laps=3)
    sweep.add_argument(
        "--latencies",
        type=_latencies,
        default=list(DEFAULT_LATENCIES_MS),
        help="added latencies in ms, comma-separated (default 0,50,100,150)",
    )
    sweep.add_argument("--json", help="write every run's metrics document here")
    sweep.add_argument("--plot", help="write a PNG of lap time, deviations and |CTE| per latency")
    sweep.set_defaults(handler=run_latency_sweep)


# --- shared ----------------------------------------------------------------------------------
def _check_output(path: str | None, flag: str) -> None:
    """Refuse an output path that cannot be written, before spending minutes on a run."""
    if path is None:
        return
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise UserError(f"{flag} {path}: no such folder {directory}")
    if target.is_dir():
        raise UserError(f"{flag} {path}: is a folder; give a file name")
    if not os.access(directory, os.W_OK):
        raise UserError(f"{flag} {path}: folder {directory} is not writable")


def _settings(args: argparse.Namespace, latency_ms: float) -> EvalSettings:
    calibration = calibration_from_args(args)
    try:
        loop = LoopConfig(latency_ms=args.loop_latency_ms)
        limits = replace(SIM_LIMITS, throttle_max=args.throttle_max)
    except ValueError as error:
        raise UserError(f"loop/limits: {error}") from None
    return EvalSettings(
        track=args.track,
        laps=args.laps,
        mode=args.mode,
        bridge=args.bridge,
        latency_ms=latency_ms,
        vehicle=args.vehicle,
        seed=args.seed,
        camera_variation=args.variation,
        lap_timeout_s=args.lap_timeout_s,
        push_m=args.push_m,
        loop=loop,
        limits=limits,
        calibration=calibration,
    )


def _pilot(args: argparse.Namespace) -> Pilot | PilotMaker:
    if args.expert:
        return expert_pilot_maker()
    return load_model_pilot(args.model, threads=args.threads)


def _evaluate(
    args: argparse.Namespace,
    pilot: Pilot | PilotMaker,
    latency_ms: float,
    telemetry_path: str | None = None,
) -> EvalResult:
    settings = _settings(args, latency_ms)
    # The track loads (and can fail) before a progress bar is drawn.
    world = make_world(settings, pilot.frame_size if isinstance(pilot, Pilot) else None)
    telemetry = None
    if telemetry_path is not None:
        from mac_runtime.telemetry import TubTelemetry

        telemetry = TubTelemetry(
            telemetry_path,
            metadata={"source": "mac-sil eval"},
            wait_when_full=settings.mode == "lockstep",  # simulated time: lose nothing
        )
    progress = LapProgress(
        settings.laps, f"{settings.track} +{latency_ms:g} ms", enabled=not args.quiet
    )
    try:
        return run_evaluation(
            settings, pilot, telemetry=telemetry, world=world, observers=[progress]
        )
    finally:
        progress.close()
        if telemetry is not None:
            telemetry.close()


def _write_json(path: str, document: Any) -> None:
    from sim_harness.cli import write_json_atomic

    write_json_atomic(path, document)


def _title(args: argparse.Namespace, metrics: EvalMetrics) -> str:
    pilot = "expert" if args.expert else Path(args.model).name
    run = metrics.run
    return (
        f"{pilot} on {run.get('track')} — {run.get('mode')}, {run.get('bridge')}, "
        f"+{run.get('latency_ms', 0):g} ms"
    )


# --- eval ------------------------------------------------------------------------------------
def run_eval(args: argparse.Namespace) -> int:
    for path, flag in ((args.json, "--json"), (args.plot, "--plot")):
        _check_output(path, flag)
    if args.sim:
        from sim_harness.donkeysim.cli import run_eval_sim

        return run_eval_sim(args)
    if args.track is None:
        raise UserError("eval: give --track (or --sim URL to evaluate on a simulator server)")
    if not 0.0 <= args.latency_ms <= 5000.0:
        raise UserError(f"--latency-ms {args.latency_ms}: use 0-5000")
    pilot = _pilot(args)
    result = _evaluate(args, pilot, args.latency_ms, args.telemetry)
    metrics = result.metrics
    print(_title(args, metrics))
    print(format_table(metrics))
    if args.json:
        _write_json(args.json, metrics.to_dict())
    if args.plot:
        plot_run(metrics, result.world, args.plot, title=_title(args, metrics))
    if "error" in metrics.run:
        # Not a result of the pilot's driving: the pilot or the bridge raised. What was
        # measured up to there is printed and written; the status says it broke.
        print(f"error: the run ended by an error: {metrics.run['error']}", file=sys.stderr)
        return 1
    return 0


# --- latency sweep -----------------------------------------------------------------------------
def sweep_table(latencies_ms: list[float], results: list[EvalMetrics]) -> str:
    header = f"{'added ms':>8}  {'laps':>5}  {'lap time (s)':>16}  {'dev':>4}  {'|cte| m':>7}  "
    header += f"{'response s':>10}  ended by"
    lines = [header]
    for latency, metrics in zip(latencies_ms, results, strict=True):
        lap = (
            f"{metrics.lap_time_mean_s:.2f} ± {metrics.lap_time_std_s:.2f}"
            if metrics.lap_times_s
            else "-"
        )
        response = "-" if metrics.response_s is None else f"{metrics.response_s:.2f}"
        lines.append(
            f"{latency:8g}  {metrics.laps_completed:5d}  {lap:>16}  {metrics.deviations:4d}  "
            f"{metrics.cte_mean_m:7.3f}  {response:>10}  {metrics.ended_by}"
        )
    return "\n".join(lines)


def run_latency_sweep(args: argparse.Namespace) -> int:
    for path, flag in ((args.json, "--json"), (args.plot, "--plot")):
        _check_output(path, flag)
    if args.track is None:
        raise UserError("latency-sweep: give --track")
    latencies = list(args.latencies)
    if any(latency > 5000.0 for latency in latencies):
        raise UserError("--latencies: use 0-5000 ms")
    pilot = _pilot(args)
    results = [_evaluate(args, pilot, latency).metrics for latency in latencies]
    print(
        f"{'expert' if args.expert else Path(args.model).name} on {args.track}, "
        f"{args.laps} laps per latency, {args.mode}, {args.bridge}"
    )
    print(sweep_table(latencies, results))
    if args.json:
        _write_json(
            args.json,
            {"latencies_ms": latencies, "runs": [metrics.to_dict() for metrics in results]},
        )
    if args.plot:
        title = f"what latency costs — {args.track}, {args.laps} laps each"
        plot_latency_sweep(latencies, results, args.plot, title=title)
    return 0
