"""What recording costs a wall-clock `mac-run`: the loop overhead with telemetry and camera
frames against the same run without, side by side.

    .venv/bin/python benchmarks/mac_run_recording.py [--arch rnn_lstm cnn3d_res]
        [--ticks 2000] [--rounds 3] [--work DIR] [--json out.json]

Per architecture (untrained weights, RGB-D 120x160), `--rounds` rounds, each two runs of
`mac-run --source 'replay:TUB?loop=true&rate=30' --bridge null:// --ticks N` as a child
process, one after the other: without telemetry, then with `--telemetry DIR
--telemetry-frames` (every tick's record and its JPEG + 16-bit PNG, through the tub
writer's thread). The replay is decoded and prepared on its own thread, as a camera is.
Printed: the overhead p50/p99 of each run (the loop's work outside inference, the record's
hand-over included), the on/off ratio of the p99 per round and its median over the rounds,
and the frames and records the writer dropped.

Runs alternate so that a change in the machine's load falls on both sides; the median over
rounds is the figure to quote, since one run's p99 rests on its 1% worst ticks, which a
shared machine's other work can set.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from loop import export_model, write_tub  # noqa: E402

GOAL_RATIO = 1.3  # issue #15: overhead p99 with telemetry + frames <= 1.3x without


def run_mac_run(model: Path, tub: Path, ticks: int, summary: Path, telemetry: Path | None) -> dict:
    command = [
        sys.executable,
        "-m",
        "mac_runtime.launcher",
        "--model",
        str(model),
        "--source",
        f"replay:{tub}?loop=true&rate=30",
        "--bridge",
        "null://",
        "--ticks",
        str(ticks),
        "--summary",
        str(summary),
        "--quiet",
    ]
    if telemetry is not None:
        command += ["--telemetry", str(telemetry), "--telemetry-frames"]
    subprocess.run(command, cwd=ROOT, check=True)
    return json.loads(summary.read_text())


def measure(arch: str, work: Path, ticks: int, rounds: int) -> dict[str, Any]:
    model = export_model(arch, work)
    tub = write_tub(work / "tub")
    rows = []
    for round_index in tqdm(range(rounds), desc=arch, unit="round"):
        off = run_mac_run(model, tub, ticks, work / f"{arch}_off_{round_index}.json", None)
        telemetry = work / f"telemetry_{arch}_{round_index}"
        on = run_mac_run(model, tub, ticks, work / f"{arch}_on_{round_index}.json", telemetry)
        writer = on.get("tub_writer") or {}
        rows.append(
            {
                "off_p50_ms": off["overhead_ms"]["p50"],
                "off_p99_ms": off["overhead_ms"]["p99"],
                "on_p50_ms": on["overhead_ms"]["p50"],
                "on_p99_ms": on["overhead_ms"]["p99"],
                "ratio_p99": on["overhead_ms"]["p99"] / off["overhead_ms"]["p99"],
                "dropped_frames": writer.get("dropped_frames"),
                "dropped_records": writer.get("dropped_records"),
            }
        )
    return {
        "arch": arch,
        "ticks": ticks,
        "rounds": rows,
        "median_ratio_p99": statistics.median(row["ratio_p99"] for row in rows),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--arch", nargs="+", default=["rnn_lstm", "cnn3d_res"])
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--work", type=Path, help="folder for models, tubs and summaries (kept)")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    if args.ticks < 100 or args.rounds < 1:
        parser.error("--ticks must be >= 100 and --rounds >= 1")
    work = args.work or Path(tempfile.mkdtemp(prefix="mac_run_recording_"))
    work.mkdir(parents=True, exist_ok=True)
    results = [measure(arch, work, args.ticks, args.rounds) for arch in args.arch]
    print(f"wall-clock mac-run, {args.ticks} ticks per run at 20 Hz, replay at 30 Hz decoded")
    print("on its own thread; overhead in ms; on = --telemetry DIR --telemetry-frames")
    print(
        f"{'arch':<12} {'round':>5} {'off p50':>8} {'off p99':>8} {'on p50':>7} "
        f"{'on p99':>7} {'on/off p99':>10} {'dropped':>8}"
    )
    for result in results:
        for index, row in enumerate(result["rounds"]):
            dropped = f"{row['dropped_frames']}/{row['dropped_records']}"
            print(
                f"{result['arch']:<12} {index:>5} {row['off_p50_ms']:>8.3f} "
                f"{row['off_p99_ms']:>8.3f} {row['on_p50_ms']:>7.3f} {row['on_p99_ms']:>7.3f} "
                f"{row['ratio_p99']:>10.2f} {dropped:>8}"
            )
        verdict = "meets" if result["median_ratio_p99"] <= GOAL_RATIO else "misses"
        print(
            f"{result['arch']:<12} median on/off p99 {result['median_ratio_p99']:.2f} "
            f"({verdict} the {GOAL_RATIO}x goal)"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
