"""The steps of an experiment and the work each one does.

1. record: per track, expert-driven tubs (`sim_harness.record.record_tub`) with noise
   injection on the executed command (DART-style), so the data holds recoveries;
2. expert: the expert driven through the real loop for the same laps, the yardstick;
3. train: each architecture, once per seed, on the tubs of every track
   (`training.train.train`);
4. export: each checkpoint to ONNX with its contract, parity checked
   (`export.checkpoint_export.export_checkpoint`, what `mac-export` runs);
5. eval: each ONNX pilot through the real loop, serial bridge and firmware emulator, on
   every track (`sim_harness.harness.run_evaluation`).

A `Step` is plain data (a kind, its arguments, the steps it needs, the CPUs it uses), so
the same step runs in this process or as a Ray task on another machine (`run_work`). Each
step writes its outputs under temporary names renamed into place; the engine
(`experiments.engine`) writes its marker.
"""

from __future__ import annotations

import contextlib
import hashlib
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from experiments.profiles import Profile
from experiments.workspace import EARLIER_SECONDS, EXPERT, TrainingRun, Workspace, track_slug
from export.checkpoint_export import export_checkpoint
from mac_runtime.atomic import write_json_atomic
from sim_harness.expert import ExpertPilot
from sim_harness.harness import (
    EvalResult,
    EvalSettings,
    LapProgress,
    load_model_pilot,
    make_world,
    run_evaluation,
)
from sim_harness.metrics import plot_run
from sim_harness.record import record_tub
from sim_harness.track_loader import load_track
from training.architectures import build_model
from training.counting import count_parameters
from training.train import TrainConfig, train

KINDS = ("record", "expert", "train", "export", "eval")
# The car runs its pilot on one onnxruntime thread; so does every evaluation.
EVAL_THREADS = 1


@dataclass(frozen=True)
class Step:
    name: str  # unique in a run, e.g. "train:rnn_lstm"; names the marker file
    kind: str  # one of KINDS
    args: tuple[Any, ...]  # plain values, the arguments of the kind's work
    needs: tuple[str, ...] = ()  # steps whose outputs this one reads
    cpus: int = 1  # threads it runs (torch, onnxruntime, OpenCV); a Ray task declares them
    # Rough CPU seconds at one thread (`estimated_cost`): only to start the longest chain
    # of steps first when several can run at once; it changes no result.
    cost: float = 1.0


@dataclass(frozen=True)
class StepContext:
    """What every step's work knows: the settings, the folder, whether to draw progress."""

    profile: Profile
    out: Path
    progress: bool = False

    @property
    def workspace(self) -> Workspace:
        return Workspace(self.out)


def training_runs(profile: Profile) -> list[TrainingRun]:
    return [
        TrainingRun(arch, seed, profile.seed)
        for arch in profile.archs
        for seed in profile.training_seeds
    ]


def base_size(profile: Profile) -> tuple[int, int]:
    return profile.height, profile.width


def tubs_for(profile: Profile, workspace: Workspace, arch: str) -> list[Path]:
    size = profile.input_size(arch)
    return [
        workspace.tub_path(track, number, size, base_size(profile))
        for track in profile.tracks
        for number in range(len(profile.recordings))
    ]


# Throughputs at one thread on the 2-core x86 VM (docs/experiment.md, "time per step"), at
# 48 x 64; a step at a larger input costs in proportion to its pixels.
RECORD_FRAMES_PER_S = 500.0
TRAIN_WINDOWS_PER_S = 300.0
EVAL_REAL_TIME_FACTOR = 10.0
EXPERT_REAL_TIME_FACTOR = 20.0
LAP_SECONDS = 35.0
REFERENCE_PIXELS = 48 * 64


def estimated_cost(profile: Profile, kind: str, size: tuple[int, int]) -> float:
    """A step's rough CPU seconds at one thread, for ordering work only."""
    scale = size[0] * size[1] / REFERENCE_PIXELS
    if kind == "record":
        return profile.frames_per_track / len(profile.recordings) / RECORD_FRAMES_PER_S * scale
    if kind == "train":
        windows = profile.frames_per_track * len(profile.tracks)
        return windows * profile.epochs / TRAIN_WINDOWS_PER_S * scale
    if kind == "expert":
        return profile.expert_laps * LAP_SECONDS / EXPERT_REAL_TIME_FACTOR
    if kind == "eval":
        return profile.eval_laps * LAP_SECONDS / EVAL_REAL_TIME_FACTOR * scale
    return 1.0


def plan(profile: Profile, workspace: Workspace) -> list[Step]:
    """Every step of `profile`, each after the steps it needs."""
    steps: list[Step] = []
    recorded: dict[tuple[int, int], list[str]] = {}
    for size in profile.recording_sizes():
        for track in profile.tracks:
            for number in range(len(profile.recordings)):
                name = workspace.tub_path(track, number, size, base_size(profile)).name
                cost = estimated_cost(profile, "record", size)
                steps.append(Step(f"record:{name}", "record", (track, number, size), cost=cost))
                recorded.setdefault(size, []).append(f"record:{name}")
    for track in profile.tracks:
        cost = estimated_cost(profile, "expert", base_size(profile))
        steps.append(Step(f"expert:{track_slug(track)}", "expert", (track,), cost=cost))
    for run in training_runs(profile):
        size = profile.input_size(run.arch)
        train_step = f"train:{run.name}"
        export_step = f"export:{run.name}"
        steps.append(
            Step(
                train_step,
                "train",
                (run.arch, run.seed),
                tuple(recorded[size]),
                profile.threads,
                estimated_cost(profile, "train", size),
            )
        )
        steps.append(
            Step(export_step, "export", (run.arch, run.seed), (train_step,), profile.threads)
        )
        for track in profile.tracks:
            steps.append(
                Step(
                    f"eval:{run.name}@{track_slug(track)}",
                    "eval",
                    (run.arch, run.seed, track),
                    (export_step,),
                    EVAL_THREADS,
                    estimated_cost(profile, "eval", size),
                )
            )
    return steps


def critical_path_costs(steps: Sequence[Step]) -> dict[str, float]:
    """Each step's cost plus the costliest chain of steps that need it: start the highest
    first and the run's longest chain (at the standard profile, the +1-layer network at
    96 x 128) does not wait behind shorter work."""
    dependents: dict[str, list[Step]] = {}
    for step in steps:
        for need in step.needs:
            dependents.setdefault(need, []).append(step)
    costs: dict[str, float] = {}
    for step in reversed(steps):  # a plan lists every step after the steps it needs
        after = [costs[other.name] for other in dependents.get(step.name, ())]
        costs[step.name] = step.cost + max(after, default=0.0)
    return costs


# --- the work ----------------------------------------------------------------------------
def record(context: StepContext, track: str, number: int, size: tuple[int, int]) -> dict[str, Any]:
    profile, workspace = context.profile, context.workspace
    recording = profile.recordings[number]
    size = (int(size[0]), int(size[1]))
    path = workspace.tub_path(track, number, size, base_size(profile))
    # No marker but a tub: a run stopped between the rename and the marker; redo it.
    shutil.rmtree(path, ignore_errors=True)
    spec = reversed_track(workspace, track) if recording.reverse else track
    world = make_world(EvalSettings(track=str(spec)), size)
    summary = record_tub(
        world,
        recording.frames,
        path,
        noise=recording.noise,
        seed=recording.seed,
        progress=context.progress,
    )
    if summary.interrupted:
        shutil.rmtree(path, ignore_errors=True)
        raise KeyboardInterrupt
    return {
        "tub": workspace.relative(path),
        "track": world.track.name,
        "frames": summary.frames,
        "sim_time_s": round(summary.sim_time_s, 2),
        "laps": summary.laps_completed,
        "off_track_events": summary.off_track_events,
        "collisions": summary.collisions,
        "noise": asdict(recording.noise),
        "seed": recording.seed,
        "size": list(size),
    }


def reversed_track(workspace: Workspace, track: str) -> Path:
    """`track` driven the other way round, as a track file in the data folder."""
    document = load_track(track).to_document()
    document["centre_line"] = document["centre_line"][::-1]
    document["name"] = f"{document['name']}_reversed"
    document["start_s_m"] = 0.0
    path = workspace.reversed_track_path(track)
    write_json_atomic(path, document)
    return path


def evaluate(context: StepContext, track: str, pilot_maker: Any, laps: int) -> EvalResult:
    profile = context.profile
    settings = EvalSettings(
        track=track, laps=laps, bridge=profile.bridge, lap_timeout_s=profile.lap_timeout_s
    )
    frame_size = getattr(pilot_maker, "frame_size", None) or base_size(profile)
    world = make_world(settings, frame_size)
    observer = LapProgress(laps, track, context.progress)
    try:
        return run_evaluation(settings, pilot_maker, world=world, observers=[observer])
    finally:
        observer.close()


def save_evaluation(
    context: StepContext, name: str, track: str, result: EvalResult
) -> dict[str, Any]:
    workspace = context.workspace
    stem = workspace.eval_stem(name, track)
    metrics = result.metrics
    document = metrics.to_dict()
    document["pilot"] = name
    write_json_atomic(stem.with_suffix(".json"), document)
    plot_run(
        metrics,
        result.world,
        stem.with_suffix(".png"),
        title=f"{name} on {result.world.track.name} — {metrics.laps_completed} laps",
    )
    return {
        "json": workspace.relative(stem.with_suffix(".json")),
        "plot": workspace.relative(stem.with_suffix(".png")),
        "track": result.world.track.name,
        "laps_completed": metrics.laps_completed,
        "lap_time_mean_s": metrics.lap_time_mean_s,
        "ended_by": metrics.ended_by,
        "wall_time_s": round(result.wall_time_s, 2),
        "sim_time_s": round(metrics.sim_time_s, 2),
    }


def expert(context: StepContext, track: str) -> dict[str, Any]:
    result = evaluate(context, track, ExpertPilot, context.profile.expert_laps)
    return save_evaluation(context, EXPERT, track, result)


def train_run(context: StepContext, arch: str, seed: int) -> dict[str, Any]:
    profile, workspace = context.profile, context.workspace
    run = TrainingRun(arch, seed, profile.seed)
    height, width = profile.input_size(arch)
    checkpoint = workspace.checkpoint(run.name)
    result = train(
        TrainConfig(
            data=[str(path) for path in tubs_for(profile, workspace, arch)],
            arch=arch,
            out=checkpoint,
            seq_len=profile.seq_len,
            channels=profile.channels,
            height=height,
            width=width,
            epochs=profile.epochs,
            patience=profile.patience,
            batch_size=profile.batch_size,
            lr=profile.learning_rate,
            seed=seed,
            threads=profile.threads,
            progress=context.progress,
            # An interrupted step resumes after its last finished epoch, not from scratch.
            resume_file=checkpoint.with_suffix(".resume.pt"),
        )
    )
    return {
        "checkpoint": workspace.relative(checkpoint),
        "curves_png": workspace.relative(result.plot),
        "curves_csv": workspace.relative(result.curves_csv),
        "arch": arch,
        "seed": seed,
        "height": height,
        "width": width,
        "parameters": count_parameters(build_model(arch, **result.arch_kwargs)),
        "train_sequences": result.train_sequences,
        "val_sequences": result.val_sequences,
        "epochs_run": len(result.history) - 1,
        "best_epoch": result.best_epoch,
        "best_val_loss": result.best_val_loss,
        "initial_val_loss": result.initial_val_loss,
        "baseline_val_loss": result.baseline_val_loss,
        "val_losses": result.val_losses,
        "train_losses": result.train_losses,
        "samples_per_s": round(result.samples_per_s, 2),
        "train_seconds": round(result.seconds + result.earlier_seconds, 2),
        # An interrupted training resumed here: the epochs and time its earlier runs spent.
        "resumed_after_epoch": result.resumed_epochs,
        EARLIER_SECONDS: round(result.earlier_seconds, 2),
    }


def export_run(context: StepContext, arch: str, seed: int) -> dict[str, Any]:
    profile, workspace = context.profile, context.workspace
    name = TrainingRun(arch, seed, profile.seed).name
    onnx_path = workspace.pilot(name)
    export_checkpoint(
        workspace.checkpoint(name),
        onnx_path,
        sample_data=tubs_for(profile, workspace, arch)[0],
        threads=profile.threads,
    )
    return {
        "onnx": workspace.relative(onnx_path),
        "bytes": onnx_path.stat().st_size,
        "sha256": hashlib.sha256(onnx_path.read_bytes()).hexdigest(),
    }


def evaluate_run(context: StepContext, arch: str, seed: int, track: str) -> dict[str, Any]:
    name = TrainingRun(arch, seed, context.profile.seed).name
    pilot = load_model_pilot(context.workspace.pilot(name), threads=EVAL_THREADS)
    result = evaluate(context, track, pilot, context.profile.eval_laps)
    return save_evaluation(context, name, track, result)


WORK: dict[str, Callable[..., dict[str, Any]]] = {
    "record": record,
    "expert": expert,
    "train": train_run,
    "export": export_run,
    "eval": evaluate_run,
}


@contextlib.contextmanager
def pinned_threads(count: int) -> Iterator[None]:
    """Run the block with `count` torch and OpenCV threads (onnxruntime sessions take theirs
    when created), restoring both after: a step computes the same on any machine, in this
    process or a Ray worker, and two steps on one machine do not fight over its cores."""
    import cv2
    import torch

    torch_before, opencv_before = torch.get_num_threads(), cv2.getNumThreads()
    torch.set_num_threads(count)
    cv2.setNumThreads(count)
    try:
        yield
    finally:
        torch.set_num_threads(torch_before)
        cv2.setNumThreads(opencv_before)


def run_work(step: Step, context: StepContext) -> tuple[dict[str, Any], float]:
    """Do `step`'s work with its threads pinned: (its summary, seconds it took)."""
    began = time.perf_counter()
    with pinned_threads(step.cpus):
        summary = WORK[step.kind](context, *step.args)
    return summary, time.perf_counter() - began
