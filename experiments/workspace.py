"""Where one run keeps everything: the folder layout of `--out` and the names in it.

    OUT/profile.json          the settings (a rerun with others is refused)
    OUT/data/                 tubs, one per track x recording x input size; reversed tracks
    OUT/models/NAME.pt|.onnx  one checkpoint and pilot per training run
    OUT/eval/NAME@TRACK.json  lap metrics (+ .png: laps and trajectory)
    OUT/steps/STEP.json       one marker per finished step: what it made, what it cost
    OUT/figures/              the report's figures
    OUT/report.md, OUT/summary.json

A training run is a model trained with one seed: NAME is the architecture for the profile's
first seed and `ARCH-seedN` for the others, so a one-seed run has the names it always had.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

EXPERT = "expert"
# A step summary's field for the time earlier, interrupted runs of the step spent on work
# it resumed (a training's finished epochs): part of what the step cost, not of this run.
EARLIER_SECONDS = "earlier_seconds"


def track_slug(track: str) -> str:
    return track.replace(":", "-").replace("/", "_").replace(".json", "")


@dataclass(frozen=True)
class TrainingRun:
    """One model trained with one seed."""

    arch: str
    seed: int
    first_seed: int = 0  # the profile's seed: that run keeps the bare architecture name

    @property
    def name(self) -> str:
        return self.arch if self.seed == self.first_seed else f"{self.arch}-seed{self.seed}"


@dataclass(frozen=True)
class Workspace:
    out: Path

    @property
    def data_dir(self) -> Path:
        return self.out / "data"

    @property
    def models_dir(self) -> Path:
        return self.out / "models"

    @property
    def eval_dir(self) -> Path:
        return self.out / "eval"

    @property
    def steps_dir(self) -> Path:
        return self.out / "steps"

    @property
    def figures_dir(self) -> Path:
        return self.out / "figures"

    @property
    def folders(self) -> tuple[Path, ...]:
        return (
            self.out,
            self.data_dir,
            self.models_dir,
            self.eval_dir,
            self.steps_dir,
            self.figures_dir,
        )

    def relative(self, path: Path) -> str:
        return str(path.relative_to(self.out))

    def tub_path(
        self, track: str, number: int, size: tuple[int, int], base: tuple[int, int]
    ) -> Path:
        """The tub of recording `number` on `track` at `size`; the profile's own input size
        `base` needs no suffix."""
        suffix = "" if size == base else f"_{size[0]}x{size[1]}"
        return self.data_dir / f"{track_slug(track)}_{number}{suffix}"

    def reversed_track_path(self, track: str) -> Path:
        return self.data_dir / f"{track_slug(track)}_reversed.json"

    def checkpoint(self, name: str) -> Path:
        return self.models_dir / f"{name}.pt"

    def pilot(self, name: str) -> Path:
        return self.models_dir / f"{name}.onnx"

    def eval_stem(self, name: str, track: str) -> Path:
        return self.eval_dir / f"{name}@{track_slug(track)}"

    def marker(self, step: str) -> Path:
        return self.steps_dir / f"{step.replace(':', '@').replace('/', '_')}.json"

    def load_marker(self, step: str) -> dict[str, Any] | None:
        """The marker of a finished step, or None (not run, or damaged: it runs again)."""
        marker = _read_json(self.marker(step))
        return marker if marker is not None and _marker_fields_valid(marker) else None

    def load_eval(self, name: str, track: str) -> dict[str, Any] | None:
        """The lap metrics of `name` (a training run or the expert) on `track`, or None."""
        return _read_json(self.eval_stem(name, track).with_suffix(".json"))


def _seconds(value: Any) -> bool:
    return (
        isinstance(value, (int, float))
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value >= 0
    )


def _marker_fields_valid(marker: dict[str, Any]) -> bool:
    """What the report reads from a marker has the right types: the time it cost (of which
    `earlier_seconds` in interrupted runs), its threads, its summary."""
    summary = marker.get("summary")
    cpus = marker.get("cpus", 1)
    if not isinstance(summary, dict) or not _seconds(marker.get("seconds")):
        return False
    if isinstance(cpus, bool) or not isinstance(cpus, int) or cpus < 1:
        return False
    earlier = summary.get(EARLIER_SECONDS, 0.0)
    return _seconds(earlier) and earlier <= marker["seconds"]


def _read_json(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        document = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return document if isinstance(document, dict) else None
