"""The resumable step engine: one profile in one output folder, every step once.

A finished step leaves a marker `steps/<step>.json` (what it made, how long it took),
written after its outputs are in place. A rerun skips every step with a marker, so an
interrupted run (Ctrl-C, a crash, a reboot) resumes where it stopped. The profile is saved
as `profile.json`; a rerun into the same folder with other settings is refused rather than
mixing results, except `seeds`, which may grow (the finished training runs are kept), and
`threads`, which only says how the steps not yet finished run (each marker records the
threads its step ran with, and the report lists them).

The steps not yet finished go to an executor: `SequentialExecutor` runs them here in plan
order (the default, needs nothing more); `experiments.ray_executor.RayExecutor` runs them
as Ray tasks, each once the steps it needs have finished. Both run a step with the same
pinned thread count, so both give the same results. The engine alone writes markers, the
report and the summary.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from experiments.profiles import Profile
from experiments.progress import StepProgress
from experiments.report import write_report
from experiments.steps import Step, StepContext, plan, run_work
from experiments.summary import write_summary
from experiments.workspace import EARLIER_SECONDS, Workspace
from mac_runtime.atomic import write_json_atomic
from mac_runtime.contract import CHANNEL_SETS
from mac_runtime.errors import UserError
from training.architectures import build_model

MARKER_FORMAT = 1
# Settings a rerun may change without mixing results: more seeds add training runs; the
# thread count changes how fast the steps still to run go (and their networks' last bits,
# as another machine would), not what they compute.
RESUMABLE_CHANGES = frozenset({"seeds", "threads"})

Started = Callable[[Step], None]
Finished = Callable[[Step, dict[str, Any], float], None]


class Executor(Protocol):
    name: str

    def execute(
        self, steps: Sequence[Step], context: StepContext, started: Started, finished: Finished
    ) -> None:
        """Run every step, each after the steps it needs (`steps` is in plan order), and
        report each with `started` / `finished(step, summary, seconds)`."""


class SequentialExecutor:
    """Every step in this process, one after the other, in plan order."""

    name = "sequential"

    def execute(
        self, steps: Sequence[Step], context: StepContext, started: Started, finished: Finished
    ) -> None:
        for step in steps:
            started(step)
            summary, seconds = run_work(step, context)
            finished(step, summary, seconds)


@dataclass(frozen=True)
class StepRecord:
    step: str
    seconds: float
    skipped: bool  # finished by an earlier run
    summary: dict[str, Any] = field(default_factory=dict)
    cpus: int = 1  # the threads it ran with

    @property
    def earlier_seconds(self) -> float:
        """Of `seconds`, the time interrupted runs of the step spent on work it resumed."""
        return float(self.summary.get(EARLIER_SECONDS, 0.0))


def default_command(profile: Profile, out: str | Path) -> str:
    return f"python -m experiments --profile {profile.name} --out {out}"


class Experiment:
    """The steps of one profile in one output folder."""

    def __init__(
        self,
        profile: Profile,
        out: str | Path,
        progress: bool = True,
        command: str | None = None,
        executor: Executor | None = None,
    ) -> None:
        self.profile = profile
        # The command that made (and resumes) this run, for the report.
        self.command = command or default_command(profile, out)
        self.out = Path(out)
        self.workspace = Workspace(self.out)
        self.progress = progress
        self.executor: Executor = executor or SequentialExecutor()
        self.records: list[StepRecord] = []

    @property
    def eval_dir(self) -> Path:
        return self.workspace.eval_dir

    @property
    def models_dir(self) -> Path:
        return self.workspace.models_dir

    @property
    def figures_dir(self) -> Path:
        return self.workspace.figures_dir

    # --- bookkeeping ---------------------------------------------------------------------
    def prepare(self) -> None:
        """Check the profile (every network takes its input size; an earlier run in the
        folder had the same settings), then create the folders and save the profile."""
        if self.out.exists() and not self.out.is_dir():
            raise UserError(f"{self.out}: is a file; give a folder for the results")
        if str(self.out.parent) and not self.out.parent.is_dir():
            raise UserError(f"{self.out}: folder {self.out.parent} does not exist")
        for arch in self.profile.archs:  # a size a network cannot take fails now, not later
            height, width = self.profile.input_size(arch)
            build_model(
                arch,
                seq_len=self.profile.seq_len,
                height=height,
                width=width,
                channels=len(CHANNEL_SETS[self.profile.channels]),
            )
        saved_path = self.out / "profile.json"
        document = self.profile.to_dict()
        if saved_path.is_file():
            try:
                saved = json.loads(saved_path.read_text())
            except (OSError, json.JSONDecodeError) as error:
                raise UserError(f"{saved_path}: unreadable ({error}); remove it") from None
            if not isinstance(saved, dict):
                raise UserError(f"{saved_path}: not a profile; remove it")
            changed = sorted(
                key
                for key in document
                if key not in RESUMABLE_CHANGES and saved.get(key) != document[key]
            )
            if changed:
                raise UserError(
                    f"{self.out} holds a run of profile {saved.get('name')!r} with other "
                    f"settings ({', '.join(changed)}); give another --out or remove the folder"
                )
        for folder in self.workspace.folders:
            folder.mkdir(exist_ok=True)
        if not saved_path.is_file() or json.loads(saved_path.read_text()) != document:
            write_json_atomic(saved_path, document)

    def finished(self, step: str) -> dict[str, Any] | None:
        return self.workspace.load_marker(step)

    def plan(self) -> list[Step]:
        return plan(self.profile, self.workspace)

    def _write_marker(self, step: Step, summary: dict[str, Any], seconds: float) -> None:
        write_json_atomic(
            self.workspace.marker(step.name),
            {
                "format": MARKER_FORMAT,
                "step": step.name,
                "seconds": round(seconds, 3),
                "cpus": step.cpus,
                "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "summary": summary,
            },
        )

    # --- the whole run -------------------------------------------------------------------
    def run(self) -> Path:
        """Every step not yet finished, then the report and the summary. Returns report.md's
        path."""
        self.prepare()
        steps = self.plan()
        order = {step.name: index for index, step in enumerate(steps)}
        pending = []
        self.records = []
        for step in steps:
            marker = self.finished(step.name)
            if marker is None:
                pending.append(step)
            else:
                self.records.append(
                    StepRecord(
                        step.name,
                        float(marker["seconds"]),
                        True,
                        marker["summary"],
                        int(marker.get("cpus", 1)),
                    )
                )
        bar = StepProgress(self.profile.name, len(steps), len(steps) - len(pending), self.progress)

        def finished(step: Step, summary: dict[str, Any], seconds: float) -> None:
            earlier = float(summary.get(EARLIER_SECONDS, 0.0))
            self._write_marker(step, summary, seconds + earlier)
            self.records.append(StepRecord(step.name, seconds + earlier, False, summary, step.cpus))
            bar.finished(step.name)

        context = StepContext(self.profile, self.out.resolve(), self.progress)
        try:
            self.executor.execute(pending, context, lambda step: bar.started(step.name), finished)
        finally:
            bar.close()
            self.records.sort(key=lambda record: order[record.step])
        write_summary(self)
        return write_report(self)
