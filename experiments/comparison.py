"""The report's comparison with the paper: each of its findings as a check against this
run's laps, with whether the difference behind it is larger than the lap-to-lap noise.

The paper (arXiv:2508.21271) reports, in Table I, lap times on Mini Monaco of 35.10 s for
the modified 3D CNN, 36.24 s for the default RNN and 36.56 s for the GRU, and on the
Generated Track 14.45 s (GRU), 14.58 s (modified 3D CNN) and 14.75 s (default RNN), with
the default 3D CNN crashing; in Table II, the modified 3D CNN with one stage less laps
Mini Monaco faster (34.10 s) than the modified one (35.56 s), and with one stage more it
overfits and does not complete. Those figures live in `experiments.tables` (PAPER_TABLE_I,
PAPER_TABLE_II); this module reads them from there.

A ranking here counts only models that completed every lap. Two models' lap times differ
"clearly" when the difference of their means is more than twice its standard error (the
laps of one run are not independent draws, so this is a yardstick, not a test).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import TYPE_CHECKING

from experiments.tables import ABLATION_TRACK, PAPER_TABLE_I, PAPER_TABLE_II, label

if TYPE_CHECKING:
    from experiments.engine import Experiment

PAPER_TRACK_COLUMNS = ("mini_monaco", "generated")  # the columns of PAPER_TABLE_I
CLEAR_DIFFERENCE = 2.0  # standard errors


@dataclass(frozen=True)
class Laps:
    """One model's laps on one track in this run."""

    name: str
    completed: bool
    times: tuple[float, ...]

    @property
    def mean(self) -> float:
        return statistics.fmean(self.times)

    @property
    def standard_error(self) -> float:
        if len(self.times) < 2:
            return math.inf
        return statistics.stdev(self.times) / math.sqrt(len(self.times))


def paper_seconds(cell: str) -> float | None:
    """ "36.24 ± 0.56" -> 36.24; "crashed", "-" -> None."""
    head = cell.split("±")[0].strip()
    try:
        return float(head)
    except ValueError:
        return None


def load_laps(experiment: Experiment, name: str, track: str) -> Laps | None:
    document = experiment.workspace.load_eval(name, track)
    if document is None:
        return None
    times = tuple(float(value) for value in document.get("lap_times_s") or ())
    completed = document["laps_completed"] >= experiment.profile.eval_laps
    return Laps(name, completed and bool(times), times)


def clearly_faster(faster: Laps, slower: Laps) -> bool:
    error = math.hypot(faster.standard_error, slower.standard_error)
    return slower.mean - faster.mean > CLEAR_DIFFERENCE * error


def _ordering(laps: list[Laps]) -> str:
    ordered = sorted(laps, key=lambda entry: entry.mean)
    parts = [f"{label(ordered[0].name)} {ordered[0].mean:.2f}"]
    for previous, entry in zip(ordered, ordered[1:], strict=False):
        sign = "<" if clearly_faster(previous, entry) else "≈"
        parts.append(f"{sign} {label(entry.name)} {entry.mean:.2f}")
    return " ".join(parts)


def _ranking_row(experiment: Experiment, column: int, track: str) -> list[str]:
    paper = {
        arch: seconds
        for arch, cells in PAPER_TABLE_I.items()
        if (seconds := paper_seconds(cells[column])) is not None
    }
    paper_order = sorted(paper, key=paper.get)  # type: ignore[arg-type]
    paper_text = " < ".join(f"{label(arch)} {paper[arch]:.2f}" for arch in paper_order)
    found = [load_laps(experiment, arch, track) for arch in paper_order]
    lapped = [entry for entry in found if entry is not None and entry.completed]
    missing = [arch for arch, entry in zip(paper_order, found, strict=True) if entry is None]
    failed = [label(entry.name) for entry in found if entry is not None and not entry.completed]
    claim = f"{track}: the paper's ranking"
    if missing:
        return [claim, paper_text, "not run", "-"]
    if len(lapped) < 2:
        return [claim, paper_text, f"too few models lapped (failed: {', '.join(failed)})", "-"]
    ours = sorted(lapped, key=lambda entry: entry.mean)
    same = [entry.name for entry in ours] == [
        arch for arch in paper_order if arch in {entry.name for entry in lapped}
    ]
    clear = all(clearly_faster(a, b) for a, b in zip(ours, ours[1:], strict=False))
    verdict = "same order" if same else "different order"
    if not clear:
        verdict += " (some gaps within the lap-to-lap noise)"
    if failed:
        verdict += f"; did not lap: {', '.join(failed)}"
    return [claim, paper_text, _ordering(lapped), verdict]


def _crash_row(experiment: Experiment, arch: str, track: str, paper: str) -> list[str]:
    entry = load_laps(experiment, arch, track)
    claim = f"{track}: {label(arch)} does not complete"
    if entry is None:
        return [claim, paper, "not run", "-"]
    document = experiment.workspace.load_eval(arch, track) or {}
    if entry.completed:
        ours = f"completed {len(entry.times)} laps, {entry.mean:.2f} s"
        return [claim, paper, ours, "disagrees"]
    ours = f"{document.get('laps_completed', 0)} laps ({document.get('ended_by', '?')})"
    return [claim, paper, ours, "agrees"]


def _ablation_row(experiment: Experiment) -> list[str]:
    track = ABLATION_TRACK
    minus_paper = paper_seconds(PAPER_TABLE_II["cnn3d_res_minus"])
    base_paper = paper_seconds(PAPER_TABLE_II["cnn3d_res"])
    claim = f"{track}: -1 layer faster than the modified 3D CNN"
    paper = f"{minus_paper:.2f} < {base_paper:.2f}"
    minus = load_laps(experiment, "cnn3d_res_minus", track)
    base = load_laps(experiment, "cnn3d_res", track)
    if minus is None or base is None:
        return [claim, paper, "not run", "-"]
    if not (minus.completed and base.completed):
        failed = [label(e.name) for e in (minus, base) if not e.completed]
        return [claim, paper, f"did not lap: {', '.join(failed)}", "cannot say"]
    ours = f"{minus.mean:.2f} vs {base.mean:.2f}"
    if clearly_faster(minus, base):
        return [claim, paper, ours, "agrees"]
    if clearly_faster(base, minus):
        return [claim, paper, ours, "disagrees (the modified one is faster)"]
    return [claim, paper, ours, "within the lap-to-lap noise"]


def comparison_rows(experiment: Experiment) -> list[list[str]]:
    profile = experiment.profile
    rows: list[list[str]] = []
    for column, track in enumerate(PAPER_TRACK_COLUMNS):
        if track in profile.tracks:
            rows.append(_ranking_row(experiment, column, track))
    if ABLATION_TRACK in profile.tracks:
        if "cnn3d" in profile.archs:
            rows.append(_crash_row(experiment, "cnn3d", ABLATION_TRACK, PAPER_TABLE_II["cnn3d"]))
        if {"cnn3d_res", "cnn3d_res_minus"} <= set(profile.archs):
            rows.append(_ablation_row(experiment))
        if "cnn3d_res_plus" in profile.archs:
            rows.append(
                _crash_row(
                    experiment, "cnn3d_res_plus", ABLATION_TRACK, PAPER_TABLE_II["cnn3d_res_plus"]
                )
            )
    return rows


def comparison_table(experiment: Experiment) -> str:
    rows = comparison_rows(experiment)
    if not rows:
        return "(this profile drives none of the paper's tracks)"
    lines = [
        "| Finding | Paper (s) | This run (s; `<`: clearly faster, `≈`: within noise) | Verdict |",
        "|---|---|---|---|",
    ]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)
