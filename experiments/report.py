"""`report.md`: Table I (every model on every track) and Table II (the ablation on
mini_monaco) in the paper's format beside the expert, the spread across training runs,
training-curve and lap-time figures, and what every step cost."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path
from typing import TYPE_CHECKING

from experiments.comparison import comparison_table
from experiments.figures import plot_lap_times, plot_training_curves
from experiments.tables import (
    ABLATION_TRACK,
    dataset_table,
    paper_estimate,
    paper_table,
    seeds_table,
    step_kind,
    table_one,
    table_two,
    timing_table,
    training_table,
)
from experiments.workspace import track_slug
from mac_runtime.atomic import write_text_atomic

if TYPE_CHECKING:
    from experiments.engine import Experiment


def _settings_lines(experiment: Experiment) -> list[str]:
    profile = experiment.profile
    seeds = ", ".join(str(seed) for seed in profile.training_seeds)
    return [
        f"- Tracks: {', '.join(profile.tracks)}; {profile.frames_per_track} frames per track "
        f"in {len(profile.recordings)} tubs (expert driving with executed-command noise).",
        f"- Input: {profile.channels.upper()} {profile.height}x{profile.width}, T = "
        f"{profile.seq_len}"
        + "".join(
            f"; {arch} at {height}x{width} (the smallest input it takes)"
            for arch, height, width in profile.input_overrides
        )
        + ".",
        f"- Training: every model on the tubs of every track; up to {profile.epochs} epochs, "
        f"early stopping after {profile.patience} without improvement, batch "
        f"{profile.batch_size}, seed{'s' if profile.seeds > 1 else ''} {seeds}, "
        f"{_threads_text(experiment)}.",
        f"- Evaluation: {profile.eval_laps} laps per model per track (expert: "
        f"{profile.expert_laps}), lockstep, {profile.bridge} bridge (serial protocol bytes "
        "through the firmware emulator), then one 0.3 m lateral push for the response time.",
        f"- Steps run by: {experiment.executor.name}. Every row of the tables is also in "
        "[summary.json](summary.json).",
    ]


def _plural_threads(count: int) -> str:
    return f"{count} thread{'s' if count > 1 else ''}"


def _threads_text(experiment: Experiment) -> str:
    """The threads training and export ran with: one count, or (a run resumed with another
    `--threads`) the common one and the steps that differ."""
    counts = {
        record.step: record.cpus
        for record in experiment.records
        if step_kind(record.step) in ("train", "export")
    }
    if not counts:
        return _plural_threads(experiment.profile.threads)
    common = max(set(counts.values()), key=list(counts.values()).count)
    others = [
        f"{step} {_plural_threads(count)}" for step, count in counts.items() if count != common
    ]
    return _plural_threads(common) + (f" ({', '.join(others)})" if others else "")


def _figure_lines(experiment: Experiment, curves: bool) -> list[str]:
    profile = experiment.profile
    lines = ["## Figures", "", "![lap times](figures/lap_times.png)", ""]
    if curves:
        lines += ["![training curves](figures/training_curves.png)", ""]
    for arch in profile.archs:
        marker = experiment.finished(f"train:{arch}")
        if marker is not None:
            lines.append(f"- {arch}: [training curves]({marker['summary']['curves_png']})")
        for track in profile.tracks:
            stem = f"{arch}@{track_slug(track)}"
            if (experiment.eval_dir / f"{stem}.png").is_file():
                lines.append(f"  - [{track}: laps and trajectory](eval/{stem}.png)")
    return lines


def write_report(experiment: Experiment) -> Path:
    profile = experiment.profile
    figures = experiment.figures_dir
    curves = plot_training_curves(experiment, figures / "training_curves.png")
    plot_lap_times(experiment, figures / "lap_times.png")
    total = sum(record.seconds for record in experiment.records)
    ran = sum(
        record.seconds - record.earlier_seconds
        for record in experiment.records
        if not record.skipped
    )
    if profile.seeds > 1:
        spread = [seeds_table(experiment)]
    else:
        spread = ["One training run per model (`--seeds N` trains each model N times)."]
    lines = [
        f"# Experiment `{profile.name}`: {profile.description}",
        "",
        f"Command: `{experiment.command}`  ",
        f"Written {time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())} on "
        f"{platform.node()} ({os.cpu_count()} CPUs, Python {platform.python_version()}); "
        f"all steps {total / 60:.1f} min, of which this invocation ran {ran / 60:.1f} min.",
        "",
        *_settings_lines(experiment),
        "",
        "## Table I: lap time, mean ± std (s), per model and track",
        "",
        table_one(experiment),
        "",
        "For comparison, the paper's Table I (its DonkeyCar simulator, not this one: compare "
        "the ranking and who fails, not the seconds):",
        "",
        paper_table(experiment),
        "",
        f"## Table II: ablation on {ABLATION_TRACK}",
        "",
        table_two(experiment),
        "",
        "## The paper's findings, checked against this run",
        "",
        comparison_table(experiment),
        "",
        "## Across training runs",
        "",
        *spread,
        "",
        *_figure_lines(experiment, curves),
        "",
        "## Data",
        "",
        dataset_table(experiment),
        "",
        "## Training",
        "",
        training_table(experiment),
        "",
        "## What each step cost",
        "",
        timing_table(experiment),
        "",
        "## The paper profile: estimated cost",
        "",
        paper_estimate(experiment),
        "",
    ]
    path = experiment.out / "report.md"
    write_text_atomic(path, "\n".join(lines))
    return path
