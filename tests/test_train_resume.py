"""Training that survives an interruption (`training.resume`): a training stopped after an
epoch and started again with the same settings ends with the network, the history and
the checkpoint an uninterrupted one gives; a resume file that does not belong is set aside."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from training import train as train_module
from training.checkpoint import load_checkpoint
from training.synthetic import write_synthetic_tub
from training.train import TrainConfig, train

HEIGHT, WIDTH = 60, 80


@pytest.fixture(scope="module")
def tub(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_tub(
        tmp_path_factory.mktemp("resume") / "tub", frames=200, height=HEIGHT, width=WIDTH
    )


def config(tub: Path, out: Path, resume: Path | None, **changes) -> TrainConfig:
    settings = {
        "data": [tub],
        "arch": "cnn3d",  # dropout: the global random stream matters too
        "out": out,
        "epochs": 3,
        "batch_size": 32,
        "height": HEIGHT,
        "width": WIDTH,
        "progress": False,
        "threads": 1,
        "resume_file": resume,
    }
    settings.update(changes)
    return TrainConfig(**settings)


def losses(result) -> list[float]:
    """Epoch 0's validation loss, then both losses of every trained epoch (epoch 0 has no
    training loss: NaN, which equals nothing)."""
    initial, *trained = result.history
    return [initial.val_loss] + [(record.train_loss, record.val_loss) for record in trained]


def same_weights(first: Path, second: Path) -> bool:
    a, b = load_checkpoint(first).state_dict, load_checkpoint(second).state_dict
    return a.keys() == b.keys() and all(torch.equal(a[key], b[key]) for key in a)


class Interrupted(Exception):
    pass


def interrupt_after(monkeypatch: pytest.MonkeyPatch, epochs: int) -> None:
    """Stop the training as Ctrl-C would, once the state after `epochs` epochs is saved."""
    save = train_module.save_fit_state

    def save_then_stop(path, key, state, *args) -> None:
        save(path, key, state, *args)
        if state.epoch == epochs:
            raise Interrupted

    monkeypatch.setattr(train_module, "save_fit_state", save_then_stop)


def test_a_resumed_training_is_the_uninterrupted_one(
    tub: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = train(config(tub, tmp_path / "whole.pt", None))
    resume = tmp_path / "run.resume.pt"
    with monkeypatch.context() as patch:
        interrupt_after(patch, 1)
        with pytest.raises(Interrupted):
            train(config(tub, tmp_path / "run.pt", resume))
    assert resume.is_file() and not (tmp_path / "run.pt").exists()
    resumed = train(config(tub, tmp_path / "run.pt", resume))
    assert losses(resumed) == losses(whole)
    assert resumed.best_epoch == whole.best_epoch
    assert same_weights(resumed.checkpoint, whole.checkpoint)
    assert not resume.exists()  # the checkpoint holds everything now
    # What the training cost counts the epoch the interrupted call trained.
    assert whole.resumed_epochs == 0 and whole.earlier_seconds == 0.0
    assert resumed.resumed_epochs == 1
    assert resumed.earlier_seconds == resumed.history[1].seconds > 0.0


def test_a_resume_file_that_does_not_belong_is_set_aside(
    tub: Path, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    whole = train(config(tub, tmp_path / "whole.pt", None, epochs=2))
    resume = tmp_path / "r.resume.pt"
    # Another seed's state: other settings, so the training starts from epoch 1.
    with monkeypatch.context() as patch:
        interrupt_after(patch, 1)
        with pytest.raises(Interrupted):
            train(config(tub, tmp_path / "other.pt", resume, epochs=2, seed=7))
    result = train(config(tub, tmp_path / "a.pt", resume, epochs=2))
    assert "written for other settings" in capsys.readouterr().err
    assert losses(result) == losses(whole) and same_weights(result.checkpoint, whole.checkpoint)
    # Garbage, a truncated file and a pickle with code in it: unreadable, never run.
    for content in (b"not a torch file", b"PK\x03\x04" + b"\x00" * 20, b"\x80\x04cos\nsystem\n."):
        resume.write_bytes(content)
        result = train(config(tub, tmp_path / "b.pt", resume, epochs=2))
        assert "unreadable" in capsys.readouterr().err
        assert losses(result) == losses(whole)


def test_a_state_for_another_network_shape_is_set_aside(
    tub: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    resume = tmp_path / "s.resume.pt"
    torch.save({"format": 1, "key": {}, "model": {"w": torch.zeros(2)}}, resume)
    result = train(config(tub, tmp_path / "c.pt", resume, epochs=1))
    assert "written for other settings" in capsys.readouterr().err
    assert len(result.history) == 2


def test_a_hostile_state_with_the_right_key_is_checked_before_anything_is_restored(
    tub: Path, tmp_path: Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The key is easy to copy: a file that has it but wrong fields (epochs out of range,
    a history of the wrong length, tensors of the wrong shape, a bad generator state, a
    tensor in the key) must not crash the training or skip it."""
    whole = train(config(tub, tmp_path / "whole.pt", None, epochs=2))
    resume = tmp_path / "h.resume.pt"
    with monkeypatch.context() as patch:
        interrupt_after(patch, 1)
        with pytest.raises(Interrupted):
            train(config(tub, tmp_path / "x.pt", resume, epochs=2))
    good = torch.load(resume, weights_only=True)

    def damaged(change) -> dict:
        document = {**good, "model": dict(good["model"]), "best_state": dict(good["best_state"])}
        change(document)
        return document

    first = next(iter(good["model"]))
    changes = {
        "epoch 99": lambda d: d.update(epoch=99),
        "epoch -3": lambda d: d.update(epoch=-3),
        "short history": lambda d: d.update(history=[]),
        "wrong shape": lambda d: d["model"].update({first: torch.zeros(3)}),
        "no best weights": lambda d: d.update(best_state={}),
        "infinite best": lambda d: d.update(best_val=float("-inf")),
        "bad generator": lambda d: d.update(torch_rng=torch.zeros(3, dtype=torch.uint8)),
        "no generator": lambda d: d.pop("shuffle"),
        "tensor in key": lambda d: d.update(key={**d["key"], "arch": torch.zeros(2)}),
        "moments of another shape": lambda d: d.update(
            optimiser={
                **d["optimiser"],
                "state": {0: {"step": torch.tensor(1.0), "exp_avg": torch.zeros(7)}},
            }
        ),
    }
    for name, change in changes.items():
        torch.save(damaged(change), resume)
        result = train(config(tub, tmp_path / f"{name}.pt", resume, epochs=2))
        error = capsys.readouterr().err
        assert "starting from epoch 1" in error, name
        assert losses(result) == losses(whole), name
