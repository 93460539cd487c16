"""The report's check of the paper's findings (`experiments.comparison`) on lap metrics
written as the evaluation step writes them."""

from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from experiments.comparison import Laps, clearly_faster, comparison_rows, comparison_table
from experiments.engine import Experiment
from experiments.profiles import PROFILES


def write_eval(experiment: Experiment, name: str, track: str, mean: float | None, laps=30):
    """`mean` None: the model did not complete (stuck after 0 laps)."""
    rng = np.random.default_rng(zlib.crc32(f"{name}@{track}".encode()))
    times = [] if mean is None else list(mean + 0.1 * rng.standard_normal(laps))
    document = {
        "laps_completed": len(times),
        "lap_times_s": times,
        "lap_time_mean_s": float(np.mean(times)) if times else None,
        "lap_time_std_s": float(np.std(times)) if times else None,
        "deviations": 0 if times else 2,
        "ended_by": "laps" if times else "stuck",
    }
    path = experiment.workspace.eval_stem(name, track).with_suffix(".json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document))


@pytest.fixture
def experiment(tmp_path: Path) -> Experiment:
    return Experiment(PROFILES["standard"], tmp_path / "run", progress=False)


def rows_by_finding(experiment: Experiment) -> dict[str, list[str]]:
    return {row[0]: row for row in comparison_rows(experiment)}


def test_a_run_that_reproduces_the_paper_agrees_everywhere(experiment: Experiment) -> None:
    for arch, monaco, generated in (
        ("rnn_lstm", 36.2, 14.75),
        ("rnn_gru", 36.6, 14.45),
        ("cnn3d_res", 35.1, 14.60),
        ("cnn3d_res_minus", 34.1, 14.9),
    ):
        write_eval(experiment, arch, "mini_monaco", monaco)
        write_eval(experiment, arch, "generated", generated)
    for arch in ("cnn3d", "cnn3d_res_plus"):
        write_eval(experiment, arch, "mini_monaco", None)
    rows = rows_by_finding(experiment)
    assert rows["mini_monaco: the paper's ranking"][3] == "same order"
    assert rows["generated: the paper's ranking"][3] == "same order"
    assert rows["mini_monaco: -1 layer faster than the modified 3D CNN"][3] == "agrees"
    assert rows["mini_monaco: 3D CNN default does not complete"][3] == "agrees"
    assert rows["mini_monaco: 3D CNN modified, +1 layer does not complete"][3] == "agrees"
    assert "< RNN default (CNN + LSTM) 36.2" in rows["mini_monaco: the paper's ranking"][2]


def test_a_run_that_contradicts_the_paper_says_so(experiment: Experiment) -> None:
    for arch, monaco in (("rnn_lstm", 34.0), ("rnn_gru", 36.6), ("cnn3d_res", 35.1)):
        write_eval(experiment, arch, "mini_monaco", monaco)
    write_eval(experiment, "cnn3d_res_minus", "mini_monaco", 36.0)
    write_eval(experiment, "cnn3d", "mini_monaco", 35.0)  # laps: the paper's crashed
    write_eval(experiment, "cnn3d_res_plus", "mini_monaco", 35.0)
    rows = rows_by_finding(experiment)
    assert rows["mini_monaco: the paper's ranking"][3] == "different order"
    assert rows["mini_monaco: -1 layer faster than the modified 3D CNN"][3].startswith("disagrees")
    assert rows["mini_monaco: 3D CNN default does not complete"][3] == "disagrees"
    assert rows["generated: the paper's ranking"][2] == "not run"


def test_failed_models_are_named_and_close_times_are_not_a_ranking(
    experiment: Experiment,
) -> None:
    write_eval(experiment, "rnn_lstm", "mini_monaco", 35.10)
    write_eval(experiment, "rnn_gru", "mini_monaco", None)
    write_eval(experiment, "cnn3d_res", "mini_monaco", 35.11)
    write_eval(experiment, "cnn3d_res_minus", "mini_monaco", None)
    rows = rows_by_finding(experiment)
    ranking = rows["mini_monaco: the paper's ranking"]
    assert "within the lap-to-lap noise" in ranking[3] and "RNN modified (GRU)" in ranking[3]
    assert "≈" in ranking[2]
    assert rows["mini_monaco: -1 layer faster than the modified 3D CNN"][3] == "cannot say"
    assert comparison_table(experiment).count("\n") == len(comparison_rows(experiment)) + 1


def test_clearly_faster_needs_more_than_the_noise() -> None:
    slow = Laps("a", True, (35.0, 35.2, 34.8, 35.1))
    fast = Laps("b", True, (34.0, 34.2, 33.8, 34.1))
    assert clearly_faster(fast, slow) and not clearly_faster(slow, fast)
    one_lap = Laps("c", True, (30.0,))
    assert not clearly_faster(one_lap, slow)  # one lap says nothing about its spread
