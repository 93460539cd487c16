"""The report's tables, in the paper's format, from a run's markers and lap metrics.

The paper: "Mini Autonomous Car Driving based on 3D Convolutional Neural Networks" (UTEC,
Uruguay, arXiv:2508.21271); its Table I (every model on both tracks) and Table II (the
ablation on Mini Monaco) are quoted in docs/experiment.md and docs/sources.md. Mean ± std
over the laps of one trained model, as the paper reports; with `--seeds N` a further table
gives the spread across training runs.
"""

from __future__ import annotations

import statistics
from typing import TYPE_CHECKING, Any

from experiments.profiles import PROFILES
from experiments.workspace import EXPERT, TrainingRun

if TYPE_CHECKING:
    from experiments.engine import Experiment

# The paper's ablation (Table II): the modified 3D CNN with one stage less / more, beside the
# default and the modified 3D CNN.
ABLATION_ARCHS = ("cnn3d", "cnn3d_res_minus", "cnn3d_res", "cnn3d_res_plus")
ABLATION_TRACK = "mini_monaco"
ARCH_LABELS = {
    "rnn_lstm": "RNN default (CNN + LSTM)",
    "rnn_gru": "RNN modified (GRU)",
    "cnn3d": "3D CNN default",
    "cnn3d_res": "3D CNN modified (residual)",
    "cnn3d_res_minus": "3D CNN modified, -1 layer",
    "cnn3d_res_plus": "3D CNN modified, +1 layer",
}
EXPERT_LABEL = "Expert (pure pursuit, privileged)"
# Tables I and II of the paper (arXiv:2508.21271), mean ± std in seconds, for comparison
# of shape (who is faster, who fails) only: their simulator and car are not ours.
PAPER_TABLE_I = {
    "rnn_lstm": ("36.24 ± 0.56", "14.75 ± 0.22"),
    "rnn_gru": ("36.56 ± 0.48", "14.45 ± 0.18"),
    "cnn3d": ("crashed", "-"),
    "cnn3d_res": ("35.10 ± 0.63", "14.58 ± 0.25"),
}
PAPER_TABLE_II = {
    "cnn3d": "crashed into a wall",
    "cnn3d_res_minus": "34.10 ± 0.63",
    "cnn3d_res": "35.56 ± 0.68",
    "cnn3d_res_plus": "overfit (did not complete)",
}


def label(name: str) -> str:
    return EXPERT_LABEL if name == EXPERT else ARCH_LABELS.get(name, name)


def lap_cell(document: dict[str, Any] | None, laps: int) -> str:
    """The paper's cell: mean ± std over the laps, or what happened instead."""
    if document is None:
        return "not run"
    if document["laps_completed"] < laps:
        done = document["laps_completed"]
        return f"did not complete ({done}/{laps} laps, {document['ended_by']})"
    return f"{document['lap_time_mean_s']:.2f} ± {document['lap_time_std_s']:.2f}"


def _response_cell(document: dict[str, Any] | None) -> str:
    if document is None or document.get("response_s") is None:
        return "-"
    return f"{document['response_s']:.2f}"


def _laps_wanted(experiment: Experiment, name: str) -> int:
    profile = experiment.profile
    return profile.expert_laps if name == EXPERT else profile.eval_laps


def table_one(experiment: Experiment) -> str:
    profile, workspace = experiment.profile, experiment.workspace
    tracks = profile.tracks
    header = "| Model | " + " | ".join(f"{t} lap time (s)" for t in tracks) + " |"
    lines = [header, "|---" * (len(tracks) + 1) + "|"]
    names = [EXPERT, *profile.archs]
    for name in names:
        laps = _laps_wanted(experiment, name)
        cells = [lap_cell(workspace.load_eval(name, track), laps) for track in tracks]
        lines.append(f"| {label(name)} | " + " | ".join(cells) + " |")
    detail = [
        "",
        "| Model | Track | Laps completed | Deviations (off-track + collisions) | "
        "Response (s) | mean abs CTE (m) | Ended by |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in names:
        laps = _laps_wanted(experiment, name)
        for track in tracks:
            document = workspace.load_eval(name, track)
            if document is None:
                detail.append(f"| {name} | {track} | not run | | | | |")
                continue
            detail.append(
                f"| {name} | {track} | {document['laps_completed']}/{laps} | "
                f"{document['deviations']} ({document['off_track_events']} + "
                f"{document['collisions']}) | {_response_cell(document)} | "
                f"{document['cte_mean_m']:.3f} | {document['ended_by']} |"
            )
    return "\n".join(lines + detail)


def table_two(experiment: Experiment) -> str:
    profile, workspace = experiment.profile, experiment.workspace
    if ABLATION_TRACK not in profile.tracks:
        return f"(this profile does not drive {ABLATION_TRACK})"
    lines = [
        f"| Model | {ABLATION_TRACK} lap time (s), this run | Deviations | Paper (Table II) |",
        "|---|---|---|---|",
    ]
    for arch in ABLATION_ARCHS:
        if arch not in profile.archs:
            continue
        document = workspace.load_eval(arch, ABLATION_TRACK)
        deviations = "-" if document is None else str(document["deviations"])
        lines.append(
            f"| {ARCH_LABELS[arch]} | {lap_cell(document, profile.eval_laps)} | {deviations} | "
            f"{PAPER_TABLE_II.get(arch, '-')} |"
        )
    expert = workspace.load_eval(EXPERT, ABLATION_TRACK)
    lines.append(
        f"| Expert | {lap_cell(expert, profile.expert_laps)} | "
        f"{'-' if expert is None else expert['deviations']} | - |"
    )
    return "\n".join(lines)


def paper_table(experiment: Experiment) -> str:
    lines = ["| Model | Mini Monaco (paper) | Generated Track (paper) |", "|---|---|---|"]
    for arch in experiment.profile.archs:
        if arch in PAPER_TABLE_I:
            monaco, generated = PAPER_TABLE_I[arch]
            lines.append(f"| {ARCH_LABELS[arch]} | {monaco} | {generated} |")
    return "\n".join(lines)


def _mean_std(values: list[float]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.2f} (one run)"
    return f"{statistics.fmean(values):.2f} ± {statistics.stdev(values):.2f}"


def seeds_table(experiment: Experiment) -> str:
    """Lap time across training runs (mean ± std of each run's mean lap time, over the runs
    that completed every lap) beside lap time across laps (every lap of those runs)."""
    profile, workspace = experiment.profile, experiment.workspace
    lines = [
        "| Model | Track | Runs completing every lap | Across training runs (s) | "
        "Across laps (s) | Deviations per run |",
        "|---|---|---|---|---|---|",
    ]
    for arch in profile.archs:
        for track in profile.tracks:
            run_means, laps, deviations, complete = [], [], [], 0
            for seed in profile.training_seeds:
                name = TrainingRun(arch, seed, profile.seed).name
                document = workspace.load_eval(name, track)
                if document is None:
                    deviations.append("-")
                    continue
                deviations.append(str(document["deviations"]))
                if document["laps_completed"] >= profile.eval_laps:
                    complete += 1
                    run_means.append(float(document["lap_time_mean_s"]))
                    laps += [float(lap) for lap in document["lap_times_s"]]
            across_laps = (
                f"{statistics.fmean(laps):.2f} ± {statistics.pstdev(laps):.2f}" if laps else "-"
            )
            lines.append(
                f"| {label(arch)} | {track} | {complete}/{profile.seeds} | "
                f"{_mean_std(run_means)} | {across_laps} | {', '.join(deviations)} |"
            )
    return "\n".join(lines)


def timing_table(experiment: Experiment) -> str:
    lines = ["| Step | Seconds | Threads | This run |", "|---|---|---|---|"]
    totals: dict[str, float] = {}
    for record in experiment.records:
        this_run = "skipped (finished earlier)" if record.skipped else "ran"
        if record.earlier_seconds:
            this_run += f" (resumed: {record.earlier_seconds:.1f} s of it in earlier runs)"
        lines.append(f"| {record.step} | {record.seconds:.1f} | {record.cpus} | {this_run} |")
        kind = step_kind(record.step)
        totals[kind] = totals.get(kind, 0.0) + record.seconds
    lines += ["", "| Kind | Total seconds |", "|---|---|"]
    for kind, seconds in totals.items():
        lines.append(f"| {kind} | {seconds:.1f} |")
    lines.append(f"| **all steps** | **{sum(totals.values()):.1f}** |")
    return "\n".join(lines)


def step_kind(step: str) -> str:
    return step.split(":", 1)[0]


def dataset_table(experiment: Experiment) -> str:
    lines = [
        "| Tub | Track | Frames | Size | Steering noise | Expert laps | Off-track | Collisions |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for record in experiment.records:
        if step_kind(record.step) != "record":
            continue
        summary = record.summary
        lines.append(
            f"| {summary['tub']} | {summary['track']} | {summary['frames']} | "
            f"{summary['size'][0]}x{summary['size'][1]} | {summary['noise']['steering_std']:g} "
            f"(tau {summary['noise']['correlation_s']:g} s) | {summary['laps']} | "
            f"{summary['off_track_events']} | {summary['collisions']} |"
        )
    return "\n".join(lines)


def training_table(experiment: Experiment) -> str:
    lines = [
        "| Model | Seed | Input | Params | Train / val seq | Epochs (best) | Val MSE: untrained →"
        " best (predict-the-mean) | Samples/s | Seconds |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    profile = experiment.profile
    for arch in profile.archs:
        for seed in profile.training_seeds:
            marker = experiment.finished(f"train:{TrainingRun(arch, seed, profile.seed).name}")
            if marker is None:
                lines.append(f"| {arch} | {seed} | not trained | | | | | | |")
                continue
            summary = marker["summary"]
            lines.append(
                f"| {arch} | {seed} | {summary['height']}x{summary['width']} | "
                f"{summary['parameters']:,} | "
                f"{summary['train_sequences']} / {summary['val_sequences']} | "
                f"{summary['epochs_run']} ({summary['best_epoch']}) | "
                f"{summary['initial_val_loss']:.4f} → {summary['best_val_loss']:.4f} "
                f"({summary['baseline_val_loss']:.4f}) | {summary['samples_per_s']:.1f} | "
                f"{summary['train_seconds']:.0f} |"
            )
    return "\n".join(lines)


def paper_estimate(experiment: Experiment) -> str:
    """What the `paper` profile would cost, extrapolated from this run's measured training
    throughput: time per window scales with the pixels of a frame, and training time with
    windows x epochs (an upper bound: early stopping usually ends sooner)."""
    profile, paper = experiment.profile, PROFILES["paper"]
    if profile.name == "paper":
        return "(this is the paper profile: the step costs above are measured)"
    paper_windows = 0.8 * paper.frames_per_track * len(paper.tracks)
    lines = [
        "| Model | Measured here (windows/s at input) | Paper input | Estimated windows/s | "
        f"Estimated training, {paper.epochs} epochs (h) |",
        "|---|---|---|---|---|",
    ]
    total_s = 0.0
    for arch in profile.archs:
        marker = experiment.finished(f"train:{arch}")
        if marker is None or arch not in paper.archs:
            continue
        summary = marker["summary"]
        measured = float(summary["samples_per_s"])
        height, width = paper.input_size(arch)
        rate = measured * (summary["height"] * summary["width"]) / (height * width)
        # + a validation pass per epoch (a quarter as many windows, forward only: ~1/3 cost)
        seconds = paper.epochs * paper_windows * (1 + 0.25 / 3) / rate
        total_s += seconds
        lines.append(
            f"| {arch} | {measured:.0f} at {summary['height']}x{summary['width']} | "
            f"{height}x{width} | {rate:.0f} | {seconds / 3600:.1f} |"
        )
    laps_s = 0.0
    for track in paper.tracks:
        expert = experiment.workspace.load_eval(EXPERT, track)
        if expert and expert["lap_time_mean_s"]:
            laps_s += expert["lap_time_mean_s"] * paper.eval_laps
    # Evaluation: lockstep runs about 20-60x faster than real time here; take 20x.
    evaluation_s = laps_s * (len(paper.archs) + 1) / 20.0
    lines += [
        "",
        f"Paper profile ({paper.frames_per_track} frames per track, "
        f"{paper.height}x{paper.width}, up to {paper.epochs} epochs, {paper.eval_laps} laps): "
        f"about **{total_s / 3600:.0f} h of training** on this machine at the throughput "
        f"measured here, plus about {evaluation_s / 60:.0f} min of evaluation and a few "
        "minutes of recording. Early stopping (patience "
        f"{paper.patience}) usually ends training well before {paper.epochs} epochs; a GPU "
        "(`TrainConfig.device`) cuts the training to minutes, and `--ray ADDRESS` spreads "
        "the steps over a cluster.",
    ]
    return "\n".join(lines)
