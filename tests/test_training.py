"""mac-train: tubs -> sequences -> temporally consistent split -> a pilot that learns.

Real tubs on disk (TubWriter), real training runs at a reduced input (60 x 80, T = 3) so the
file stays fast on two cores; the data is synthetic but learnable (steering = position of a
bright bar, see training/synthetic.py).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mac_runtime.contract import make_input_spec
from mac_runtime.errors import UserError
from mac_runtime.preprocess import preprocess_frame
from mac_runtime.tub import IMAGE_KEY, TubReader
from training import cli
from training import train as train_module
from training.checkpoint import Checkpoint, build_from_checkpoint, load_checkpoint
from training.dataset import FrameStore, WindowDataset, scan_tubs
from training.split import temporal_split
from training.synthetic import write_synthetic_tub
from training.train import TrainConfig, train

HEIGHT, WIDTH = 60, 80
# One torch thread: on a shared, busy machine two OpenMP threads wait on each other and run
# many times slower than one.
SMALL = {"height": HEIGHT, "width": WIDTH, "progress": False, "threads": 1}


@pytest.fixture(scope="module")
def rgbd_tub(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Our layout: RGB + depth, one session, one catalog."""
    return write_synthetic_tub(
        tmp_path_factory.mktemp("rgbd") / "tub", frames=240, height=HEIGHT, width=WIDTH
    )


# DonkeyCar layout: RGB only, catalogs of 25 records, two sessions, soft deletes.
DONKEY_FRAMES = 200
DONKEY_DELETED = (10, 11, 57, 130)  # 100 is the first record of session 2


@pytest.fixture(scope="module")
def donkey_tub(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_tub(
        tmp_path_factory.mktemp("donkey") / "tub",
        frames=DONKEY_FRAMES,
        height=HEIGHT,
        width=WIDTH,
        depth=False,
        sessions=2,
        max_len=25,
        delete=DONKEY_DELETED,
        seed=3,
    )


def outputs(folder: Path) -> list[str]:
    return sorted(path.name for path in folder.iterdir())


# --- reading tubs ---------------------------------------------------------------------------


def test_donkeycar_tub_layout_is_what_the_fixture_claims(donkey_tub: Path) -> None:
    manifest = (donkey_tub / "manifest.json").read_text().splitlines()
    assert json.loads(manifest[0]) == [IMAGE_KEY, "user/angle", "user/throttle", "user/mode"]
    catalog = json.loads(manifest[4])
    assert len(catalog["paths"]) == DONKEY_FRAMES // 25
    assert sorted(catalog["deleted_indexes"]) == list(DONKEY_DELETED)
    sessions = {record["_session_id"] for record in TubReader(donkey_tub).records()}
    assert len(sessions) == 2


def test_sequences_follow_consecutive_index_within_one_session(donkey_tub: Path) -> None:
    index = scan_tubs([donkey_tub], need_depth=False)
    summary = index.summaries[0]
    assert summary.records == DONKEY_FRAMES - len(DONKEY_DELETED)
    assert summary.deleted == len(DONKEY_DELETED) and len(summary.sessions) == 2
    assert summary.catalogs == 8 and not summary.has_depth
    assert not set(DONKEY_DELETED) & set(index.record_index.tolist())

    records = {int(r["_index"]): r for r in TubReader(donkey_tub).records()}
    seq_len = 3
    starts = index.sequence_starts(seq_len)
    covered = set()
    for start in starts:
        frames = index.record_index[start : start + seq_len]
        assert list(frames) == list(range(frames[0], frames[0] + seq_len))  # no gap
        assert len({records[int(i)]["_session_id"] for i in frames}) == 1  # one session
        covered.update(int(i) for i in frames)
    # Every window that could exist does: runs [0,10) [12,57) [58,100) [100,130) [131,200).
    runs = [(0, 10), (12, 57), (58, 100), (100, 130), (131, 200)]
    assert len(starts) == sum(stop - start - seq_len + 1 for start, stop in runs)
    # _index 99 -> 100 is consecutive but crosses the session change: no window spans it.
    assert not any(
        index.record_index[s] <= 99 and index.record_index[s + seq_len - 1] >= 100 for s in starts
    )


def test_several_tubs_join_without_sequences_across_them(rgbd_tub: Path, donkey_tub: Path) -> None:
    index = scan_tubs([rgbd_tub, donkey_tub], need_depth=False)
    first = index.summaries[0].records
    assert index.frame_count == first + index.summaries[1].records
    assert not index.has_depth  # the DonkeyCar tub has none
    starts = index.sequence_starts(3)
    assert all(index.tub_of_frame[s] == index.tub_of_frame[s + 2] for s in starts)
    assert first - 3 in starts and first - 2 not in starts and first in starts


def test_a_record_without_a_label_is_named(tmp_path: Path) -> None:
    from mac_runtime.tub import TubWriter

    with TubWriter(tmp_path / "tub", [IMAGE_KEY, "user/angle"], ["image_array", "float"]) as w:
        w.write({IMAGE_KEY: np.zeros((HEIGHT, WIDTH, 3), np.uint8), "user/angle": 0.1})
    with pytest.raises(UserError, match=r"tub: record 0 has no numeric 'user/throttle'"):
        scan_tubs([tmp_path / "tub"], need_depth=False)


@pytest.mark.parametrize("arch", ["rnn_lstm", "cnn3d"])
def test_windows_are_the_runtime_preprocessing_in_the_model_layout(
    rgbd_tub: Path, arch: str
) -> None:
    """Each sample is preprocess_frame of T consecutive records laid out as the model takes
    it, and its target is the last record's (user/angle, user/throttle)."""
    layout = {"rnn_lstm": "NTCHW", "cnn3d": "NCTHW"}[arch]
    spec = make_input_spec(layout, 3, "rgbd", HEIGHT, WIDTH)
    index = scan_tubs([rgbd_tub], need_depth=True)
    starts = index.sequence_starts(3)[[0, 17, 100]]
    store = FrameStore(index, spec, np.arange(index.frame_count), progress=False)
    dataset = WindowDataset(store, starts, 3, layout)
    reader = TubReader(rgbd_tub)
    records = list(reader.records())
    inputs, targets = dataset.__getitems__([0, 1, 2])
    for row, start in enumerate(starts):
        frames = [
            preprocess_frame(reader.image(records[i]), reader.depth(records[i]), spec)
            for i in range(start, start + 3)
        ]
        window = np.stack(frames)  # (T, C, H, W)
        expected = window if layout == "NTCHW" else window.transpose(1, 0, 2, 3)
        np.testing.assert_array_equal(inputs[row].numpy(), expected)
        last = records[start + 2]
        assert targets[row].tolist() == pytest.approx([last["user/angle"], last["user/throttle"]])


def test_over_budget_frames_decode_lazily_into_a_bounded_cache(rgbd_tub: Path) -> None:
    spec = make_input_spec("NCTHW", 3, "rgbd", HEIGHT, WIDTH)
    index = scan_tubs([rgbd_tub], need_depth=True)
    starts = index.sequence_starts(3)
    needed = np.arange(index.frame_count)
    preloaded = FrameStore(index, spec, needed, progress=False)
    frame_bytes = preloaded.frame_bytes
    lazy = FrameStore(index, spec, needed, cache_bytes=70 * frame_bytes, progress=False)
    assert preloaded.preloaded and not lazy.preloaded
    eager_set = WindowDataset(preloaded, starts, 3, "NCTHW")
    lazy_set = WindowDataset(lazy, starts, 3, "NCTHW")
    order = np.random.default_rng(0).permutation(len(starts))[:120].tolist()
    np.testing.assert_array_equal(
        eager_set.__getitems__(order)[0].numpy(), lazy_set.__getitems__(order)[0].numpy()
    )
    assert lazy.resident_bytes <= 70 * frame_bytes
    assert lazy.decoded_count > 70  # it really evicted and decoded again


# --- the split ------------------------------------------------------------------------------


def starts_of_runs(run_lengths: list[int], seq_len: int) -> np.ndarray:
    starts, position = [], 0
    for length in run_lengths:
        starts.extend(range(position, position + length - seq_len + 1))
        position += length
    return np.asarray(starts, dtype=np.int64)


@settings(max_examples=150, deadline=None)
@given(
    run_lengths=st.lists(st.integers(1, 80), min_size=1, max_size=25),
    seq_len=st.integers(1, 8),
    val_fraction=st.floats(0.05, 0.6),
    block_frames=st.one_of(st.none(), st.integers(1, 60)),
    seed=st.integers(0, 2**31),
)
def test_split_keeps_validation_frames_out_of_training(
    run_lengths: list[int],
    seq_len: int,
    val_fraction: float,
    block_frames: int | None,
    seed: int,
) -> None:
    frame_count = sum(run_lengths)
    starts = starts_of_runs(run_lengths, seq_len)
    split = temporal_split(frame_count, starts, seq_len, val_fraction, block_frames, seed)

    assert not set(split.train.tolist()) & set(split.validation.tolist())
    assert len(split.train) + len(split.validation) + split.dropped == len(starts)

    def frames(positions: np.ndarray) -> set[int]:
        return {int(s) + k for s in starts[positions] for k in range(seq_len)}

    train_frames, validation_frames = frames(split.train), frames(split.validation)
    assert not train_frames & validation_frames  # no validation frame in a training sequence
    # Validation is made of contiguous blocks: sorted, disjoint, and each validation
    # sequence lies inside one of them.
    blocks = split.validation_blocks
    assert all(
        a_stop < b_start for (_, a_stop), (b_start, _) in zip(blocks, blocks[1:], strict=False)
    )
    for start in starts[split.validation]:
        assert any(lo <= start and start + seq_len <= hi for lo, hi in blocks)
    for start in starts[split.train]:
        assert not any(lo < start + seq_len and start < hi for lo, hi in blocks)
    # Only sequences across a block edge are dropped: at most T - 1 per edge.
    assert split.dropped <= 2 * len(blocks) * (seq_len - 1)


def test_split_spreads_about_a_fifth_of_the_frames_in_blocks() -> None:
    starts = starts_of_runs([1000], 3)
    split = temporal_split(1000, starts, 3, 0.2, block_frames=50, seed=7)
    assert [stop - start for start, stop in split.validation_blocks] == [50] * 4
    first = [start for start, _ in split.validation_blocks]
    assert np.diff(first).tolist() == [250, 250, 250]  # spread over the whole log
    assert len(split.validation) == 4 * (50 - 2)
    assert split.dropped == 16  # T - 1 = 2 per block edge, 2 edges per block
    other = temporal_split(1000, starts, 3, 0.2, block_frames=50, seed=8)
    assert other.validation_blocks != split.validation_blocks  # the seed moves them


# --- training -------------------------------------------------------------------------------


def validation_mse(checkpoint: Checkpoint, tub: Path) -> float:
    """The checkpoint's network on the validation sequences its training info names."""
    model = build_from_checkpoint(checkpoint)
    info = checkpoint.training
    seq_len, layout = info["seq_len"], checkpoint.contract["input"]["layout"]
    spec = make_input_spec(layout, seq_len, info["channels"], info["height"], info["width"])
    index = scan_tubs([tub], need_depth=spec.uses_depth)
    blocks = info["split"]["validation_blocks"]
    val_starts = [
        s
        for s in index.sequence_starts(seq_len)
        if any(lo <= s and s + seq_len <= hi for lo, hi in blocks)
    ]
    assert len(val_starts) == info["sequences"]["validation"]
    store = FrameStore(index, spec, np.arange(index.frame_count), progress=False)
    dataset = WindowDataset(store, np.array(val_starts), seq_len, layout)
    inputs, targets = dataset.__getitems__(list(range(len(val_starts))))
    with torch.no_grad():
        return float(((model(inputs) - targets) ** 2).mean())


def test_mac_train_learns_on_a_small_rgbd_tub(
    rgbd_tub: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "pilot.pt"
    code = cli.main(
        [
            *("--data", str(rgbd_tub), "--arch", "rnn_lstm", "--epochs", "3", "--batch", "16"),
            *("--height", str(HEIGHT), "--width", str(WIDTH), "--out", str(out), "--quiet"),
            *("--threads", "1"),
        ]
    )
    assert code == 0
    assert "validation" in capsys.readouterr().out
    assert outputs(tmp_path) == ["pilot.pt", "pilot_curves.csv", "pilot_curves.png"]

    checkpoint = load_checkpoint(out)
    info = checkpoint.training
    losses = info["val_losses"]
    assert len(losses) == info["epochs_run"] + 1 == 4
    # Learns: validation loss falls well below the untrained one and below what predicting
    # the mean steering/throttle would score.
    assert info["best_val_loss"] < 0.5 * losses[0]
    assert info["best_val_loss"] < 0.5 * info["baseline_val_loss"]
    assert info["dataset_id"].startswith("tub@") and info["datasets"][0]["has_depth"]
    assert info["samples_per_s"] > 0 and info["seed"] == 0
    assert tuple(checkpoint.contract["input"]["channels"]) == ("r", "g", "b", "d")
    assert checkpoint.contract["input"]["height"] == HEIGHT

    # The checkpoint is the best epoch's network: it reproduces the best validation loss.
    assert validation_mse(checkpoint, rgbd_tub) == pytest.approx(info["best_val_loss"], rel=1e-4)

    with (tmp_path / "pilot_curves.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [float(row["val_loss"]) for row in rows] == pytest.approx(losses, rel=1e-6)
    assert (tmp_path / "pilot_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_donkeycar_tub_trains_with_rgb(donkey_tub: Path, tmp_path: Path) -> None:
    out = tmp_path / "donkey.pt"
    code = cli.main(
        [
            *("--data", str(donkey_tub), "--arch", "cnn3d", "--channels", "rgb"),
            *("--epochs", "2", "--batch", "16", "--height", str(HEIGHT), "--width", str(WIDTH)),
            *("--out", str(out), "--plot", str(tmp_path / "curves.png"), "--quiet"),
            *("--threads", "1"),
        ]
    )
    assert code == 0
    assert outputs(tmp_path) == ["curves.csv", "curves.png", "donkey.pt"]
    checkpoint = load_checkpoint(out)
    assert tuple(checkpoint.contract["input"]["channels"]) == ("r", "g", "b")
    assert checkpoint.arch_kwargs["channels"] == 3
    sequences = checkpoint.training["sequences"]
    assert sequences["train"] > 4 * sequences["validation"] / 2 > 0
    assert checkpoint.training["datasets"][0]["deleted"] == len(DONKEY_DELETED)
    assert checkpoint.training["optimiser"] == "adam"  # DonkeyCar's 3D CNN trains with Adam
    assert all(np.isfinite(checkpoint.training["val_losses"]))


def test_rgbd_model_on_a_tub_without_depth_is_a_one_line_error(
    donkey_tub: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = cli.main(["--data", str(donkey_tub), "--arch", "cnn3d", "--out", str(tmp_path / "m.pt")])
    error = capsys.readouterr().err
    assert code == 2
    assert error.count("\n") == 1 and error.startswith("error: ")
    assert str(donkey_tub) in error and "--channels rgb" in error
    assert outputs(tmp_path) == []


def test_same_seed_same_losses(rgbd_tub: Path, tmp_path: Path) -> None:
    def run(seed: int, name: str) -> tuple[list[float], dict[str, torch.Tensor]]:
        result = train(
            TrainConfig(
                data=[rgbd_tub],
                arch="cnn3d",
                out=tmp_path / f"{name}.pt",
                epochs=2,
                batch_size=32,
                seed=seed,
                **SMALL,
            )
        )
        return result.train_losses + result.val_losses, load_checkpoint(
            result.checkpoint
        ).state_dict

    first_losses, first_state = run(5, "a")
    again_losses, again_state = run(5, "b")
    other_losses, _ = run(6, "c")
    assert first_losses == again_losses
    assert all(torch.equal(first_state[key], again_state[key]) for key in first_state)
    assert other_losses != first_losses


def test_early_stopping_keeps_the_best_epoch(rgbd_tub: Path, tmp_path: Path) -> None:
    """With an improvement threshold no epoch can reach after the first, training stops
    `patience` epochs later and the checkpoint holds epoch 1's network."""
    result = train(
        TrainConfig(
            data=[rgbd_tub],
            arch="cnn3d",
            out=tmp_path / "m.pt",
            epochs=10,
            patience=2,
            min_delta=1e9,
            batch_size=64,
            **SMALL,
        )
    )
    assert result.stopped_early and len(result.history) == 1 + 1 + 2 and result.best_epoch == 1
    checkpoint = load_checkpoint(result.checkpoint)
    assert checkpoint.training["best_epoch"] == 1 and checkpoint.training["stopped_early"]
    saved = validation_mse(checkpoint, rgbd_tub)
    assert saved == pytest.approx(result.history[1].val_loss, rel=1e-4)
    assert saved != pytest.approx(result.history[-1].val_loss, rel=1e-4)


def test_a_failure_while_writing_leaves_nothing(
    rgbd_tub: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken_plot(path: Path, *args: object) -> None:
        path.write_bytes(b"half a png")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(train_module, "write_curves_png", broken_plot)
    config = TrainConfig(
        data=[rgbd_tub], arch="cnn3d", out=tmp_path / "m.pt", epochs=1, batch_size=64, **SMALL
    )
    with pytest.raises(UserError, match="cannot write training outputs"):
        train(config)
    assert outputs(tmp_path) == []


@pytest.mark.parametrize(
    ("arguments", "expected"),
    [
        (["--arch", "no_such_net"], "unknown architecture 'no_such_net'"),
        (["--arch", "cnn3d", "--val-split", "1.5"], "val split 1.5"),
        (["--arch", "cnn3d", "--seq-len", "0"], "seq len 0"),
        (["--arch", "cnn3d", "--epochs", "x"], "--epochs: invalid int value"),
        (["--arch", "cnn3d", "--hyper", "nope=1"], "no hyper-parameter 'nope'"),
        (["--arch", "cnn3d", "--seq-len", "300"], "no run of 300 consecutive records"),
        (["--arch", "cnn3d", "--seq-len", "200"], "too few for a 20% validation split"),
        (["--arch", "cnn3d", "--height", "20"], "too small"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(
    rgbd_tub: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    arguments: list[str],
    expected: str,
) -> None:
    code = cli.main(
        ["--data", str(rgbd_tub), "--out", str(tmp_path / "m.pt"), "--quiet", "--epochs", "1"]
        + ["--height", str(HEIGHT), "--width", str(WIDTH), "--threads", "1", *arguments]
    )
    error = capsys.readouterr().err
    assert code == 2 and error.startswith("error: ") and error.count("\n") == 1
    assert expected in error
    assert outputs(tmp_path) == []


def test_missing_tub_and_unwritable_output(
    rgbd_tub: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["--data", str(tmp_path / "nothing"), "--arch", "cnn3d"]) == 2
    assert "no such tub folder" in capsys.readouterr().err
    target = tmp_path / "missing_folder" / "m.pt"
    assert cli.main(["--data", str(rgbd_tub), "--arch", "cnn3d", "--out", str(target)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_ctrl_c_writes_nothing_and_restores_torch_settings(
    rgbd_tub: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def interrupted(*args: object) -> float:
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "evaluate", interrupted)
    threads_before = torch.get_num_threads()
    code = cli.main(
        ["--data", str(rgbd_tub), "--arch", "cnn3d", "--out", str(tmp_path / "m.pt"), "--quiet"]
        + ["--height", str(HEIGHT), "--width", str(WIDTH), "--threads", "1"]
    )
    assert code == cli.EXIT_INTERRUPTED
    assert outputs(tmp_path) == []
    assert torch.get_num_threads() == threads_before
    assert not torch.are_deterministic_algorithms_enabled()
