"""The general pilot: one network for tracks it has never seen, with one command.

    python -m experiments.general_pilot --init MONACO.onnx [--work results/general_pilot]
                                        [--out models/pilot.onnx]

1. record: on every training track (`RECIPE.tracks`: mini_monaco, the shipped extra tracks,
   several `generated` seeds), both directions, expert-driven tubs with DART-style noise
   on the executed command (the shipped pilot's mix: one clean tub and three noisy ones,
   `experiments.profiles.mixed_recordings`) and the renderer's lighting and colour
   variation on, each tub with its own variation seed and starting at its own place on
   the lap, so short tubs still cover the whole circuit;
2. train: the shipped pilot's network (`cnn3d_res_minus`, RGB-D 48 x 64, T = 3), warm
   started from `--init` (an exported pilot of that network, e.g. the mini_monaco pilot
   `python -m experiments.pilot` makes) or from random weights (`--init none`), a
   checkpoint after every epoch (`experiments.general_training`);
3. choose: every epoch's network, exported, drives `RECIPE.selection_laps` laps on each
   selection track (held out from training: `heldout:` seeds and a `generated` seed never
   recorded); the one with the most laps, then the fewest deviations, then the lowest
   validation loss is the pilot;
4. test: the chosen pilot drives `RECIPE.test` (30 laps on each held-out test track and on
   mini_monaco; 10 on each other shipped track), exactly as `mac-sil eval` drives it
   (lockstep, serial bridge, firmware emulator);
5. install: only a pilot that laps mini_monaco 30/30 with no deviation is copied to `--out`.

Everything is kept in `--work` (tubs, checkpoints, pilots, one JSON per evaluation,
`report.json` and `report.md`); a rerun resumes where an interrupted one stopped.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from experiments.general_training import Snapshot, train_with_snapshots
from experiments.profiles import Recording, mixed_recordings
from experiments.workspace import track_slug
from mac_runtime.atomic import atomic_path, write_json_atomic, write_text_atomic
from mac_runtime.errors import UsageErrorParser, UserError, cli_errors
from sim_harness.harness import EvalSettings, load_model_pilot, make_world, run_evaluation
from sim_harness.record import record_tub
from sim_harness.track_loader import load_track
from training.train_config import TrainConfig

PROG = "python -m experiments.general_pilot"
ARCH = "cnn3d_res_minus"
GATE_TRACK, GATE_LAPS = "mini_monaco", 30


@dataclass(frozen=True)
class TrackData:
    """Tubs on one training track: `frames` per direction, split as `mixed_recordings`."""

    track: str
    frames: int


@dataclass(frozen=True)
class Recipe:
    tracks: tuple[TrackData, ...]
    selection: tuple[str, ...]
    test: tuple[tuple[str, int], ...]  # (track, laps)
    selection_laps: int = 3
    height: int = 48
    width: int = 64
    seq_len: int = 3
    channels: str = "rgbd"
    variation: bool = True
    epochs: int = 3
    batch_size: int = 64
    learning_rate: float = 3e-4  # a third of the from-scratch rate: it starts from a driver
    seed: int = 0
    threads: int = 2

    def recordings(self) -> list[tuple[str, int, Recording, float]]:
        """(track, tub number, recording, start as a fraction of the lap) for every tub."""
        tubs = []
        for number, data in enumerate(self.tracks):
            base = 100 * number
            parts = mixed_recordings(data.frames, base) + mixed_recordings(
                data.frames, base + 10, reverse=True
            )
            for index, recording in enumerate(parts):
                tubs.append((data.track, index, recording, (index % 4) / 4.0))
        return tubs


HELDOUT_TEST = tuple(f"heldout:{seed}" for seed in range(8))  # even: street; odd: open
RECIPE = Recipe(
    tracks=(
        TrackData("mini_monaco", 1600),
        TrackData("switchback", 1000),
        TrackData("sweeper", 1000),
        TrackData("kart", 1000),
        TrackData("hillclimb", 1000),
        TrackData("paddock", 1000),
        *(TrackData(f"generated:{seed}", 300) for seed in (1, 2, 3, 4)),
    ),
    selection=("heldout:100", "heldout:101", "generated:90"),
    test=(
        *((track, 30) for track in HELDOUT_TEST),
        (GATE_TRACK, GATE_LAPS),
        ("switchback", 10),
        ("sweeper", 10),
        ("kart", 10),
        ("hillclimb", 10),
        ("paddock", 10),
        ("generated:0", 10),
    ),
)


# --- steps -------------------------------------------------------------------------------
def track_file(work: Path, track: str, reverse: bool, start_fraction: float) -> Path:
    """`track` (reversed or not) with its start line moved to `start_fraction` of the lap,
    as a track file in the work folder."""
    loaded = load_track(track)
    document = loaded.to_document()
    start_s = start_fraction * loaded.length_m
    if reverse:  # s = 0 of the reversed line is the end of the original one
        document["centre_line"] = document["centre_line"][::-1]
    else:
        start_s += loaded.start_s_m
    document["start_s_m"] = round(start_s % loaded.length_m, 3)
    suffix = ("-reversed" if reverse else "") + f"-at{int(start_fraction * 100)}"
    document["name"] = f"{document['name']}{suffix}"
    path = work / "tracks" / f"{track_slug(track)}{suffix}.json"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, document)
    return path


def record_step(recipe: Recipe, work: Path, progress: bool) -> list[Path]:
    tubs = []
    (work / "tubs").mkdir(parents=True, exist_ok=True)
    for track, index, recording, start in recipe.recordings():
        path = work / "tubs" / f"{track_slug(track)}-{index}"
        tubs.append(path)
        if path.exists():
            continue
        spec = track_file(work, track, recording.reverse, start)
        settings = EvalSettings(
            track=str(spec), camera_variation=recipe.variation, seed=recording.seed
        )
        world = make_world(settings, (recipe.height, recipe.width))
        summary = record_tub(
            world,
            recording.frames,
            path,
            noise=recording.noise,
            seed=recording.seed,
            progress=progress,
        )
        if summary.interrupted:
            shutil.rmtree(path, ignore_errors=True)
            raise KeyboardInterrupt
        write_json_atomic(
            path.with_name(path.name + ".json"),
            {
                "track": world.track.name,
                "frames": summary.frames,
                "laps": summary.laps_completed,
                "off_track_events": summary.off_track_events,
                "collisions": summary.collisions,
                "recording": asdict(recording),
                "start_fraction": start,
            },
        )
    return tubs


def train_step(
    recipe: Recipe, work: Path, tubs: list[Path], init: Path | None, progress: bool
) -> tuple[list[Snapshot], dict[str, Any]]:
    config = TrainConfig(
        data=[str(tub) for tub in tubs],
        arch=ARCH,
        out=work / "models" / "unused.pt",
        seq_len=recipe.seq_len,
        channels=recipe.channels,
        height=recipe.height,
        width=recipe.width,
        epochs=recipe.epochs,
        batch_size=recipe.batch_size,
        lr=recipe.learning_rate,
        seed=recipe.seed,
        threads=recipe.threads,
        progress=progress,
    )
    (work / "models").mkdir(parents=True, exist_ok=True)
    return train_with_snapshots(config, work / "models", init)


def export_step(snapshot: Snapshot, sample_tub: Path, threads: int) -> Path:
    from export.checkpoint_export import export_checkpoint

    onnx_path = snapshot.checkpoint.with_suffix(".onnx")
    if not onnx_path.exists():
        export_checkpoint(snapshot.checkpoint, onnx_path, sample_data=sample_tub, threads=threads)
    return onnx_path


def drive(pilot_path: Path, track: str, laps: int, out: Path) -> dict[str, Any]:
    """`laps` laps on `track` as `mac-sil eval` drives them; the metrics, kept in `out`."""
    if out.exists():
        return json.loads(out.read_text())
    began = time.perf_counter()
    result = run_evaluation(
        EvalSettings(track=track, laps=laps), load_model_pilot(pilot_path, threads=1)
    )
    document = result.metrics.to_dict()
    document.update(
        pilot=str(pilot_path),
        track=track,
        laps=laps,
        wall_time_s=round(time.perf_counter() - began, 1),
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, document)
    return document


def choose(
    recipe: Recipe, work: Path, candidates: list[tuple[Snapshot, Path]]
) -> tuple[Snapshot, Path, list[dict[str, Any]]]:
    rows = []
    for snapshot, pilot in candidates:
        laps = deviations = 0
        for track in recipe.selection:
            document = drive(
                pilot,
                track,
                recipe.selection_laps,
                work / "select" / f"epoch-{snapshot.epoch}@{track_slug(track)}.json",
            )
            laps += document["laps_completed"]
            deviations += document["deviations"]
        rows.append(
            {
                "epoch": snapshot.epoch,
                "laps": laps,
                "deviations": deviations,
                "val_loss": snapshot.val_loss,
            }
        )
    best = max(
        range(len(rows)),
        key=lambda i: (rows[i]["laps"], -rows[i]["deviations"], -rows[i]["val_loss"]),
    )
    return candidates[best][0], candidates[best][1], rows


def report(work: Path, document: dict[str, Any]) -> str:
    write_json_atomic(work / "report.json", document)
    lines = [
        f"# General pilot: epoch {document['chosen_epoch']}",
        "",
        "| track | laps | deviations | lap time (s) |",
        "|---|---|---|---|",
    ]
    for row in document["test"]:
        mean = row["lap_time_mean_s"]
        lines.append(
            f"| {row['track']} | {row['laps_completed']}/{row['laps']} | "
            f"{row['deviations']} | {'-' if mean is None else f'{mean:.2f}'} |"
        )
    lines += ["", "Selection (laps on the selection tracks per epoch):", ""]
    lines += [
        f"- epoch {r['epoch']}: {r['laps']} laps, {r['deviations']} deviations, "
        f"val loss {r['val_loss']:.4f}"
        for r in document["selection"]
    ]
    text = "\n".join(lines) + "\n"
    write_text_atomic(work / "report.md", text)
    return text


def run(recipe: Recipe, work: Path, init: Path | None, out: Path, progress: bool) -> int:
    work.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    began = time.perf_counter()
    tubs = record_step(recipe, work, progress)
    seconds["record"] = time.perf_counter() - began
    began = time.perf_counter()
    snapshots, training = train_step(recipe, work, tubs, init, progress)
    seconds["train"] = time.perf_counter() - began
    began = time.perf_counter()
    candidates = [(s, export_step(s, tubs[0], recipe.threads)) for s in snapshots]
    chosen, pilot, selection = choose(recipe, work, candidates)
    seconds["export+select"] = time.perf_counter() - began
    began = time.perf_counter()
    test = []
    for track, laps in recipe.test:
        document = drive(
            pilot, track, laps, work / "test" / f"epoch-{chosen.epoch}@{track_slug(track)}.json"
        )
        test.append(
            {
                key: document[key]
                for key in (
                    "track",
                    "laps",
                    "laps_completed",
                    "deviations",
                    "lap_time_mean_s",
                    "lap_time_std_s",
                    "ended_by",
                )
            }
        )
    seconds["test"] = time.perf_counter() - began
    gate = next(row for row in test if row["track"] == GATE_TRACK)
    document = {
        "recipe": asdict(recipe),
        "init": None if init is None else str(init),
        "init_sha256": None if init is None else hashlib.sha256(init.read_bytes()).hexdigest(),
        "training": training,
        "chosen_epoch": chosen.epoch,
        "pilot": str(pilot),
        "selection": selection,
        "test": test,
        "seconds_this_run": {key: round(value, 1) for key, value in seconds.items()},
    }
    print(report(work, document), end="")
    if gate["laps_completed"] < GATE_LAPS or gate["deviations"] > 0:
        raise UserError(
            f"the pilot lapped {GATE_TRACK} {gate['laps_completed']}/{GATE_LAPS} "
            f"with {gate['deviations']} deviations; {out} left as it was"
        )
    with atomic_path(out, suffix=".onnx") as temporary:
        shutil.copyfile(pilot, temporary)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = UsageErrorParser(
        prog=PROG,
        description="Record, train, choose, test and install "
        "the general pilot (models/pilot.onnx).",
    )
    parser.add_argument(
        "--init", required=True, help="an exported cnn3d_res_minus pilot to start from, or 'none'"
    )
    parser.add_argument("--work", type=Path, default=Path("results") / "general_pilot")
    parser.add_argument("--out", type=Path, default=Path("models") / "pilot.onnx")
    parser.add_argument("--epochs", type=int, default=RECIPE.epochs)
    parser.add_argument(
        "--threads", type=int, default=RECIPE.threads, help="torch threads for training and export"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


@cli_errors
def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    init = None if args.init == "none" else Path(args.init)
    if init is not None and not init.is_file():
        raise UserError(f"--init {init}: no such file; give an exported pilot or 'none'")
    if args.epochs < 1 or args.threads < 1:
        raise UserError("--epochs and --threads must be >= 1")
    if not args.out.parent.is_dir():
        raise UserError(f"{args.out}: folder {args.out.parent} does not exist")
    recipe = replace(RECIPE, epochs=args.epochs, threads=args.threads)
    return run(recipe, args.work, init, args.out, progress=not args.quiet)


if __name__ == "__main__":
    sys.exit(main())
