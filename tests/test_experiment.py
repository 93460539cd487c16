"""The experiment end to end at a tiny size, and its resume: record, expert, train, export,
evaluate, report; an interrupted run redoes no finished step."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from experiments import steps as steps_module
from experiments.cli import main, run_experiment
from experiments.engine import Experiment
from experiments.pilot import main as pilot_main
from experiments.profiles import PROFILES, Recording
from experiments.steps import StepContext
from mac_runtime.contract import read_contract
from mac_runtime.errors import UserError
from training import train as train_module
from training.train_config import TrainConfig

# Two networks, one track, a few hundred frames, 1 epoch, 1 lap: the whole pipeline in
# well under a minute.
TINY = replace(
    PROFILES["tiny"],
    recordings=(Recording(200, 0.1, 0.05, 0.5, 1),),
    archs=("rnn_gru", "cnn3d_res_minus"),
)


class Interrupted(KeyboardInterrupt):
    pass


def test_interrupted_run_resumes_without_redoing_finished_steps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    calls: dict[str, list[str]] = {"record": [], "train": [], "eval": []}
    real_record, real_train = steps_module.record_tub, steps_module.train
    real_evaluate = steps_module.evaluate
    interrupt_training_of = {"cnn3d_res_minus"}

    def counting_record(world: object, frames: int, out: Path, **kwargs: object) -> object:
        calls["record"].append(Path(out).name)
        return real_record(world, frames, out, **kwargs)

    def counting_train(config: TrainConfig) -> object:
        calls["train"].append(config.arch)
        return real_train(config)

    real_save_state = train_module.save_fit_state

    def save_state_then_stop(path: Path, *args: object) -> None:
        real_save_state(path, *args)
        if Path(path).name.split(".")[0] in interrupt_training_of:
            raise Interrupted  # as Ctrl-C after the second network's first epoch

    def counting_evaluate(context: StepContext, track: str, pilot: object, laps: int) -> object:
        calls["eval"].append(getattr(pilot, "name", "expert"))
        return real_evaluate(context, track, pilot, laps)

    monkeypatch.setattr(steps_module, "record_tub", counting_record)
    monkeypatch.setattr(steps_module, "train", counting_train)
    monkeypatch.setattr(train_module, "save_fit_state", save_state_then_stop)
    monkeypatch.setattr(steps_module, "evaluate", counting_evaluate)
    out = tmp_path / "results"

    with pytest.raises(Interrupted):
        run_experiment(TINY, out, progress=False)
    assert calls["record"] == ["mini_monaco_0"]
    assert calls["train"] == ["rnn_gru", "cnn3d_res_minus"]
    assert (out / "models" / "rnn_gru.onnx").is_file()
    assert not (out / "models" / "cnn3d_res_minus.pt").exists()  # nothing half-written
    assert not (out / "steps" / "train@cnn3d_res_minus.json").exists()
    tub_catalog = out / "data" / "mini_monaco_0" / "catalog_0.catalog"
    recorded_at = tub_catalog.stat().st_mtime_ns
    finished_onnx_at = (out / "models" / "rnn_gru.onnx").stat().st_mtime_ns
    evaluations_before = len(calls["eval"])

    interrupt_training_of.clear()
    for kind in calls:
        calls[kind].clear()
    resumed = run_experiment(TINY, out, progress=False)

    assert calls["record"] == []  # the tub was not recorded again
    assert calls["train"] == ["cnn3d_res_minus"]  # only the unfinished network trained
    # Its cost counts the epoch the interrupted run trained, which this one resumed.
    marker = json.loads((out / "steps" / "train@cnn3d_res_minus.json").read_text())
    assert marker["summary"]["resumed_after_epoch"] == 1
    earlier = marker["summary"]["earlier_seconds"]
    assert 0.0 < earlier <= marker["seconds"]
    assert marker["summary"]["train_seconds"] >= earlier
    assert len(calls["eval"]) == 1  # expert and rnn_gru evaluations were not rerun
    assert evaluations_before == 2
    assert tub_catalog.stat().st_mtime_ns == recorded_at
    assert (out / "models" / "rnn_gru.onnx").stat().st_mtime_ns == finished_onnx_at
    skipped = {record.step for record in resumed.records if record.skipped}
    assert {"record:mini_monaco_0", "train:rnn_gru", "export:rnn_gru"} <= skipped
    assert {record.step for record in resumed.records if not record.skipped} == {
        "train:cnn3d_res_minus",
        "export:cnn3d_res_minus",
        "eval:cnn3d_res_minus@mini_monaco",
    }

    # The outputs: ONNX pilots with their contracts, metrics, figures and the report.
    contract = read_contract(out / "models" / "cnn3d_res_minus.onnx")
    assert (contract.input.height, contract.input.width) == (TINY.height, TINY.width)
    expert = json.loads((out / "eval" / "expert@mini_monaco.json").read_text())
    assert expert["laps_completed"] == 1 and expert["lap_time_mean_s"] > 0
    for name in ("rnn_gru", "cnn3d_res_minus"):
        document = json.loads((out / "eval" / f"{name}@mini_monaco.json").read_text())
        assert document["pilot"] == name and document["ended_by"] in {"laps", "stuck", "time_limit"}
    for figure in ("figures/lap_times.png", "figures/training_curves.png"):
        assert (out / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = (out / "report.md").read_text()
    assert "## Table I" in report and "## Table II" in report
    assert f"{expert['lap_time_mean_s']:.2f} ± {expert['lap_time_std_s']:.2f}" in report
    assert "skipped (finished earlier)" in report
    assert f"| train:cnn3d_res_minus | {marker['seconds']:.1f} | 1 | ran (resumed: " in report

    # A third run finds everything done and runs nothing.
    for kind in calls:
        calls[kind].clear()
    again = run_experiment(TINY, out, progress=False)
    assert all(record.skipped for record in again.records)
    assert calls == {"record": [], "train": [], "eval": []}

    # `experiments.pilot` on the same finished steps: its tiny network did not complete its
    # lap, so nothing is shipped.
    monkeypatch.setitem(PROFILES, "pilot", TINY)
    shipped = tmp_path / "pilot.onnx"
    capsys.readouterr()  # what the runs above printed
    status = pilot_main(["--work", str(out), "--out", str(shipped), "--quiet"])
    printed = capsys.readouterr()
    assert status == 2 and not shipped.exists()
    assert "0/1 laps" in printed.err and printed.out.startswith("rnn_gru on mini_monaco")
    assert calls == {"record": [], "train": [], "eval": []}


def test_rerun_with_other_settings_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "results"
    Experiment(TINY, out, progress=False).prepare()
    with pytest.raises(UserError, match="other settings"):
        Experiment(replace(TINY, epochs=2), out, progress=False).prepare()


def test_network_too_small_for_the_input_fails_before_any_work(tmp_path: Path) -> None:
    profile = replace(TINY, archs=("cnn3d_res_plus",))  # needs >= 96 x 128
    with pytest.raises(UserError, match="too small"):
        run_experiment(profile, tmp_path / "results", progress=False)
    assert not (tmp_path / "results").exists()


def test_command_line_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    target = tmp_path / "a_file"
    target.write_text("x")
    assert main(["--profile", "tiny", "--out", str(target), "--quiet"]) == 2
    assert capsys.readouterr().err.startswith("error: ")
    assert main(["--profile", "tiny", "--laps", "0", "--out", str(tmp_path / "r")]) == 2


def test_shipped_pilot_drives_mini_monaco() -> None:
    """models/pilot.onnx (made by `python -m experiments.pilot`) through the whole chain: the
    README's first command runs 10 laps; two here keep the test short."""
    from sim_harness.harness import EvalSettings, load_model_pilot, run_evaluation

    shipped = Path(__file__).resolve().parent.parent / "models" / "pilot.onnx"
    assert shipped.stat().st_size < 5_000_000
    contract = read_contract(shipped)
    assert contract.provenance["trained"] is True
    assert "mini_monaco" in contract.provenance["dataset_id"]
    result = run_evaluation(
        EvalSettings(track="mini_monaco", laps=2, bridge="serial-emu"), load_model_pilot(shipped)
    )
    metrics = result.metrics
    assert metrics.laps_completed == 2 and metrics.ended_by == "laps"
    assert metrics.deviations == 0
    assert result.link["pulses_match_calibration"]


# --- summary.json, seeds, Ray -----------------------------------------------------------
ROW_KEYS = [
    "model",
    "track",
    "laps_completed",
    "lap_time_mean_s",
    "lap_time_std_s",
    "deviations",
    "response_s",
    "cte_mean_m",
    "train_sequences",
    "epochs",
    "best_val_loss",
    "seed",
]


@pytest.mark.timeout(900)  # two runs of the smoke profile, one of them starting Ray
def test_smoke_profile_gives_the_same_summary_sequentially_and_on_ray(tmp_path: Path) -> None:
    smoke = PROFILES["smoke"]
    sequential = run_experiment("smoke", str(tmp_path / "sequential"), progress=False)
    on_ray = run_experiment("smoke", str(tmp_path / "ray"), progress=False, ray="local")
    summaries = [
        json.loads((tmp_path / name / "summary.json").read_text()) for name in ("sequential", "ray")
    ]
    first, second = summaries
    assert first["results"] == second["results"]
    assert first["profile"] == second["profile"] == "smoke"
    assert [s["provenance"]["executor"] for s in summaries] == ["sequential", "ray local"]
    assert first["provenance"]["settings"] == smoke.to_dict()
    # One row per model x track, the expert's first, every key the issue names.
    models = ["expert", *smoke.archs]
    assert [(row["model"], row["track"]) for row in first["results"]] == [
        (model, track) for model in models for track in smoke.tracks
    ]
    for row in first["results"]:
        assert list(row) == ROW_KEYS
        if row["model"] == "expert":
            assert row["laps_completed"] == smoke.expert_laps and row["seed"] is None
        else:
            assert row["seed"] == smoke.seed and row["epochs"] == 1
            assert row["train_sequences"] > 0 and row["best_val_loss"] > 0
    # Every step ran in both, and both reports were written from their own markers.
    for experiment in (sequential, on_ray):
        assert len(experiment.records) == len(experiment.plan())
        assert not any(record.skipped for record in experiment.records)
        assert "## Table I" in (experiment.out / "report.md").read_text()
    assert "Steps run by: ray local" in (tmp_path / "ray" / "report.md").read_text()


def test_more_seeds_add_training_runs_and_the_report_gives_their_spread(tmp_path: Path) -> None:
    profile = replace(TINY, archs=("cnn3d",))
    out = tmp_path / "results"
    run_experiment(profile, str(out), progress=False)
    # The rerun also changes the threads: only the new steps run with two.
    grown = run_experiment(replace(profile, seeds=2, threads=2), str(out), progress=False)
    ran = {record.step for record in grown.records if not record.skipped}
    assert ran == {"train:cnn3d-seed1", "export:cnn3d-seed1", "eval:cnn3d-seed1@mini_monaco"}
    threads = {record.step: record.cpus for record in grown.records}
    assert threads["train:cnn3d"] == 1 and threads["train:cnn3d-seed1"] == 2
    assert json.loads((out / "steps" / "train@cnn3d-seed1.json").read_text())["cpus"] == 2
    summary = json.loads((out / "summary.json").read_text())
    rows = [row for row in summary["results"] if row["model"] == "cnn3d"]
    assert [row["seed"] for row in rows] == [0, 1]
    assert rows[0]["best_val_loss"] != rows[1]["best_val_loss"]  # other weights, other fit
    assert json.loads((out / "profile.json").read_text())["seeds"] == 2
    report = (out / "report.md").read_text()
    assert "Runs completing every lap" in report and "| 3D CNN default | mini_monaco |" in report
    assert "1 thread (train:cnn3d-seed1 2 threads, export:cnn3d-seed1 2 threads)" in report
    assert "| train:cnn3d-seed1 | " in report and " | 2 | ran |" in report
    # Other settings than the seeds are still refused.
    with pytest.raises(UserError, match="other settings"):
        run_experiment(replace(profile, seeds=2, epochs=2), str(out), progress=False)


def test_a_ray_task_refuses_an_out_folder_its_node_cannot_see(tmp_path: Path) -> None:
    from experiments.ray_executor import run_task

    step = steps_module.plan(TINY, Experiment(TINY, tmp_path).workspace)[0]
    context = StepContext(TINY, tmp_path / "elsewhere")
    with pytest.raises(UserError, match="shared storage"):
        run_task(step, context)


def test_new_options_and_a_damaged_profile_are_one_line_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    for option in (["--seeds", "0"], ["--threads", "-1"], ["--seeds", "many"]):
        assert main(["--profile", "tiny", "--out", str(tmp_path / "r"), *option]) == 2
        error = capsys.readouterr().err
        assert error.startswith("error: ") and error.count("\n") == 1
    out = tmp_path / "damaged"
    out.mkdir()
    (out / "profile.json").write_text("[1, 2]")
    assert main(["--profile", "tiny", "--out", str(out), "--quiet"]) == 2
    assert "not a profile" in capsys.readouterr().err
    assert sorted(path.name for path in out.iterdir()) == ["profile.json"]


def test_old_spellings_still_run_with_a_deprecation_note(tmp_path: Path) -> None:
    import subprocess
    import sys

    for module, new in (("training.experiment", "experiments"), ("training.pilot", None)):
        arguments = ["--out", str(tmp_path / "missing" / "x")]
        if new:
            arguments += ["--profile", "tiny", "--laps", "0"]
        completed = subprocess.run(
            [sys.executable, "-m", module, *arguments], capture_output=True, text=True, timeout=120
        )
        lines = completed.stderr.splitlines()
        assert completed.returncode == 2, completed.stderr
        assert lines[0].startswith("note: ") and "deprecated" in lines[0]
        assert lines[1].startswith("error: ") and len(lines) == 2


def test_probe_extrapolates_each_kind_of_step_to_the_whole_profile() -> None:
    from experiments.probe import extrapolate, probe_profile

    standard = PROFILES["standard"]
    probe = probe_profile(standard, epochs=2)
    assert probe.tracks == standard.tracks[:1] and probe.epochs == 2
    assert probe.recordings[0].frames == 2000 and probe.recordings[0].steering_noise > 0
    rows = [
        {"step": "record:a", "kind": "record", "seconds": 4.0, "frames": 2000, "size": [48, 64]},
        {
            "step": "expert:m",
            "kind": "expert",
            "seconds": 2.0,
            "sim_time_s": 40.0,
            "laps_completed": 1,
        },
        {
            "step": "train:x",
            "kind": "train",
            "seconds": 9.0,
            "samples_per_s": 100.0,
            "train_sequences": 1500,
            "val_sequences": 300,
        },
        {"step": "export:x", "kind": "export", "seconds": 0.5},
        {"step": "eval:x@m", "kind": "eval", "seconds": 1.0, "sim_time_s": 10.0},
    ]
    estimates = {step: seconds for step, _, seconds in extrapolate(standard, rows)}
    scale = standard.frames_per_track * len(standard.tracks) / 2000  # 16 x the probe's frames
    assert estimates["record:a"] == pytest.approx(4.0 * scale)
    windows_per_epoch = (1500 + 300 / 3) * scale
    assert estimates["train:x"] == pytest.approx(windows_per_epoch / 100.0 * standard.epochs)
    assert estimates["export:x"] == pytest.approx(0.5)
    laps = standard.eval_laps * len(standard.tracks)
    assert estimates["eval:x@m"] == pytest.approx(0.1 * 40.0 * laps)  # 0.1 wall s per sim s
    assert estimates["expert:m"] == pytest.approx(0.05 * 40.0 * standard.expert_laps * 2)
    seeded = {s: t for s, _, t in extrapolate(replace(standard, seeds=3), rows)}
    assert seeded["train:x"] == pytest.approx(3 * estimates["train:x"])
