"""The off-thread tub writer: queue policy (frames first, then records with a placeholder),
sessions, erase-last-N, write-through, and a write failure that stops it cleanly."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mac_runtime.tub import IMAGE_KEY, TubReader, image_file_name
from mac_runtime.tub_writer import TickWriter

INPUTS = [IMAGE_KEY, "user/angle", "loop/tick"]
TYPES = ["image_array", "float", "int"]


def _values(tick: int) -> dict:
    return {
        IMAGE_KEY: np.full((8, 8, 3), tick * 20 % 256, np.uint8),
        "user/angle": tick / 100.0,
        "loop/tick": tick,
    }


def _wait_until(condition, timeout_s: float = 20.0) -> None:
    """Wait for the writer thread (not a timing assertion: only a bound on a hang)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("writer thread did not get there")
        time.sleep(0.005)


class Submitter:
    """`sink.submit(values)`, or (`later`) `sink.submit_later(make_values, frames)` as the
    loop's telemetry does it, noting the threads that built the values."""

    def __init__(self, sink, later: bool) -> None:
        self.sink = sink
        self.later = later
        self.built_on: set[int] = set()

    def __call__(self, values: dict, timestamp_ms: int | None = None):
        if not self.later:
            return self.sink.submit(values, timestamp_ms=timestamp_ms)

        def make_values() -> dict:
            self.built_on.add(threading.get_ident())
            return dict(values)

        frames = sum(1 for key in self.sink.frame_keys if values.get(key) is not None)
        return self.sink.submit_later(make_values, frames, timestamp_ms=timestamp_ms)

    def check_built_off_this_thread(self) -> None:
        if self.later:
            assert self.built_on and threading.get_ident() not in self.built_on


@pytest.mark.parametrize("later", [False, True], ids=["values", "built-later"])
def test_queued_records_arrive_in_order_with_their_frames(tmp_path: Path, later: bool) -> None:
    writer = TickWriter(queue_ticks=40)
    sink = writer.add(tmp_path, INPUTS, TYPES)
    submit = Submitter(sink, later)
    indexes = []
    for tick in range(10):
        indexes.append(submit(_values(tick), timestamp_ms=1000 + tick))
        _wait_until(lambda: writer.pending == 0)  # never more than one waiting: nothing dropped
    writer.close()
    submit.check_built_off_this_thread()
    assert indexes == list(range(10))
    assert (writer.dropped_frames, writer.dropped_records, writer.failure) == (0, 0, None)
    reader = TubReader(tmp_path)
    records = list(reader.records())
    assert [r["loop/tick"] for r in records] == list(range(10))
    assert [r["_timestamp_ms"] for r in records] == [1000 + t for t in range(10)]
    assert int(reader.image(records[3])[0, 0, 0]) in range(55, 66)  # JPEG of value 60


def _stall_first_image(tub: Path, index: int = 0) -> Path:
    """A FIFO where the writer thread will write record `index`'s JPEG: it blocks there, as
    on a stalled disk, until the test reads it."""
    (tub / "images").mkdir(parents=True, exist_ok=True)
    fifo = tub / "images" / image_file_name(index, IMAGE_KEY, ".jpg")
    os.mkfifo(fifo)
    return fifo


def _release(fifo: Path) -> None:
    def drain() -> None:
        with open(fifo, "rb") as handle:  # a writer is waiting: this open does not block
            handle.read()

    thread = threading.Thread(target=drain)
    thread.start()
    thread.join(20.0)


@pytest.mark.parametrize("later", [False, True], ids=["values", "built-later"])
def test_a_stalled_disk_drops_frames_first_then_records_leaving_a_gap(
    tmp_path: Path, later: bool
) -> None:
    fifo = _stall_first_image(tmp_path)
    writer = TickWriter(queue_ticks=4)  # frames while fewer than 2 wait; records while < 4
    sink = writer.add(tmp_path, INPUTS, TYPES)
    submit = Submitter(sink, later)
    results = [submit(_values(tick)) for tick in range(6)]
    assert results == [0, 1, 2, 3, None, None]
    assert writer.dropped_frames == 4  # ticks 2, 3 lost their frame; 4, 5 lost everything
    assert writer.dropped_records == 2
    _release(fifo)
    _wait_until(lambda: writer.pending == 0)
    assert submit(_values(6)) == 6  # the queue has room again: frames go along
    writer.close()
    assert writer.failure is None
    submit.check_built_off_this_thread()
    reader = TubReader(tmp_path)
    live = {r["_index"]: r for r in reader.records()}
    assert sorted(live) == [0, 1, 2, 3, 6]
    assert IMAGE_KEY in live[1] and IMAGE_KEY in live[6]
    assert IMAGE_KEY not in live[2] and IMAGE_KEY not in live[3]
    assert live[2]["user/angle"] == 0.02 and live[3]["loop/tick"] == 3
    # The dropped records' indexes hold soft-deleted placeholders: DonkeyCar's reader counts
    # lines, so line n must be index n.
    every = list(reader.records(include_deleted=True))
    assert [r["_index"] for r in every] == list(range(7))
    assert set(reader.deleted) == {4, 5}
    assert set(every[4]) == {"_index", "_session_id", "_timestamp_ms"}
    assert sink.records == 5


def test_the_training_tub_never_holds_a_record_without_its_image(tmp_path: Path) -> None:
    """A record without its frame (no camera frame yet; frames shed on a slow disk) would
    make `mac-train` refuse the whole tub: the training tub leaves a gap instead."""
    from training.dataset import scan_tubs

    fifo = _stall_first_image(tmp_path, index=1)
    writer = TickWriter(queue_ticks=4)
    sink = writer.add(tmp_path, [*INPUTS, "user/throttle"], [*TYPES, "float"], frames_required=True)

    def values(tick: int) -> dict:
        return {**_values(tick), "user/throttle": 0.25}

    no_frame = {key: value for key, value in values(0).items() if key != IMAGE_KEY}
    results = [sink.submit(no_frame)] + [sink.submit(values(tick)) for tick in range(1, 6)]
    # tick 0 had no frame: a gap, not a drop; 1, 2 queued; 3-5 would have lost their frame
    assert results == [None, 1, 2, None, None, None]
    assert (writer.dropped_frames, writer.dropped_records) == (3, 3)
    _release(fifo)
    _wait_until(lambda: writer.pending == 0)
    assert sink.submit(values(6)) == 6
    writer.close()
    reader = TubReader(tmp_path)
    live = list(reader.records())
    assert [r["_index"] for r in live] == [1, 2, 6] and all(IMAGE_KEY in r for r in live)
    assert set(reader.deleted) == {0, 3, 4, 5} and sink.records == 3
    index = scan_tubs([tmp_path], need_depth=False)  # what mac-train reads: no refusal
    assert index.record_index.tolist() == [1, 2, 6]


def test_dropped_records_at_the_end_still_use_up_their_indexes(tmp_path: Path) -> None:
    fifo = _stall_first_image(tmp_path)
    writer = TickWriter(queue_ticks=1)
    sink = writer.add(tmp_path, INPUTS, TYPES)
    assert [sink.submit(_values(tick)) for tick in range(3)] == [0, None, None]
    _release(fifo)
    writer.close()
    reader = TubReader(tmp_path)
    assert [r["_index"] for r in reader.records()] == [0]
    assert set(reader.deleted) == {1, 2}
    assert (
        json.loads((tmp_path / "manifest.json").read_text().splitlines()[4])["current_index"] == 3
    )


def test_write_through_writes_before_submit_returns(tmp_path: Path) -> None:
    writer = TickWriter(queue_ticks=0)
    sink = writer.add(tmp_path, INPUTS, TYPES)
    assert sink.submit(_values(0)) == 0
    assert writer._thread is None  # no writer thread at all
    assert [r["loop/tick"] for r in TubReader(tmp_path).records()] == [0]
    writer.close()


@pytest.mark.parametrize("queue_ticks", [0, 40])
def test_sessions_and_erase_last(tmp_path: Path, queue_ticks: int) -> None:
    writer = TickWriter(queue_ticks=queue_ticks)
    sink = writer.add(tmp_path, INPUTS, TYPES)
    sink.new_session()  # the first start of recording uses the tub's own first session
    for tick in range(5):
        sink.submit(_values(tick))
        _wait_until(lambda: writer.pending == 0)
    sink.new_session()
    for tick in range(5, 8):
        sink.submit(_values(tick))
        _wait_until(lambda: writer.pending == 0)
    assert sink.erase_last(2) == 2
    assert sink.records == 6
    writer.close()
    reader = TubReader(tmp_path)
    records = list(reader.records())
    assert [r["_index"] for r in records] == [0, 1, 2, 3, 4, 5]
    sessions = [r["_session_id"] for r in records]
    assert sessions[:5] == [sessions[0]] * 5 and sessions[5] != sessions[0]
    assert sessions[5].endswith("_1")
    assert set(reader.deleted) == {6, 7}


def test_erase_never_reaches_beyond_what_exists(tmp_path: Path) -> None:
    writer = TickWriter()
    sink = writer.add(tmp_path, INPUTS, TYPES)
    sink.submit(_values(0))
    assert sink.erase_last(100) == 1
    assert sink.erase_last(100) == 0
    writer.close()
    reader = TubReader(tmp_path)
    assert len(reader) == 0 and set(reader.deleted) == {0}
    # Reopened, the tub knows what is left to erase.
    again = TickWriter()
    sink = again.add(tmp_path, INPUTS, TYPES)
    assert sink.records == 0 and sink.erase_last(5) == 0
    again.close()


def test_two_tubs_share_one_queue_and_one_set_of_counters(tmp_path: Path) -> None:
    writer = TickWriter(queue_ticks=2)
    first = writer.add(tmp_path / "a", INPUTS, TYPES)
    second = writer.add(tmp_path / "b", ["loop/tick"], ["int"])
    assert writer.capacity == 4
    for tick in range(3):
        first.submit(_values(tick))
        second.submit({"loop/tick": tick})
        _wait_until(lambda: writer.pending == 0)
    writer.close()
    assert len(TubReader(tmp_path / "a")) == 3 and len(TubReader(tmp_path / "b")) == 3


def test_one_folder_is_never_two_tubs_of_a_run(tmp_path: Path) -> None:
    """--record and --telemetry (with frames) on one folder would share its keys, so the
    tub's own inputs check lets both in: the writer refuses the second before any write."""
    from mac_runtime.tub_files import TubError

    writer = TickWriter(queue_ticks=4)
    writer.add(tmp_path / "tub", INPUTS, TYPES)
    with pytest.raises(TubError, match="already written by this run"):
        writer.add(tmp_path / "other" / ".." / "tub" / ".", INPUTS, TYPES)
    writer.close()
    assert len(writer.sinks) == 1


def test_bad_queue_sizes_are_refused() -> None:
    for bad in (-1, 1.5, True, "40"):
        with pytest.raises(ValueError, match="queue_ticks"):
            TickWriter(queue_ticks=bad)


_FULL_DISK_SCRIPT = """
import resource, signal, sys
import numpy as np
from mac_runtime.tub import IMAGE_KEY
from mac_runtime.tub_writer import TickWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
writer = TickWriter(queue_ticks=int(sys.argv[2]))
sink = writer.add(sys.argv[1], [IMAGE_KEY, "loop/tick"], ["image_array", "int"])
resource.setrlimit(resource.RLIMIT_FSIZE, (6000, resource.RLIM_INFINITY))
rng = np.random.default_rng(0)
for tick in range(400):
    sink.submit({IMAGE_KEY: rng.integers(0, 255, (32, 32, 3), dtype=np.uint8), "loop/tick": tick})
    while writer.pending and writer.failure is None:
        pass
    if writer.failure is not None:
        break
writer.close()
print(tick)
print(writer.failure)
"""


@pytest.mark.parametrize("queue_ticks", [0, 40])
def test_a_failing_disk_stops_the_writer_with_one_line_and_a_readable_tub(
    tmp_path: Path, queue_ticks: int
) -> None:
    tub = tmp_path / "tub"
    result = subprocess.run(
        [sys.executable, "-c", _FULL_DISK_SCRIPT, str(tub), str(queue_ticks)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    last_tick, failure = result.stdout.strip().splitlines()
    assert int(last_tick) < 399  # the limit was hit
    assert failure.startswith(f"{tub}: writing record ") and "File too large" in failure
    assert "\n" not in failure and "Traceback" not in result.stderr
    reader = TubReader(tub)
    records = list(reader.records())
    assert records, "records before the failure are kept"
    assert [r["loop/tick"] for r in records] == list(range(len(records)))
    for record in records:
        assert reader.image(record).shape == (32, 32, 3)  # every line's image is complete


def test_lockstep_writer_waits_for_room_instead_of_dropping(tmp_path: Path) -> None:
    fifo = _stall_first_image(tmp_path)
    writer = TickWriter(queue_ticks=2, wait_when_full=True)
    sink = writer.add(tmp_path, INPUTS, TYPES)
    done: list[int | None] = []

    def submit_all() -> None:
        done.extend(sink.submit(_values(tick)) for tick in range(5))

    thread = threading.Thread(target=submit_all)
    thread.start()
    _wait_until(lambda: len(done) == 2)  # 0 is stuck on the disk, 1 waits, 2 cannot enter
    thread.join(0.2)
    assert thread.is_alive() and len(done) == 2
    _release(fifo)
    thread.join(20.0)
    writer.close()
    assert done == [0, 1, 2, 3, 4]
    assert (writer.dropped_frames, writer.dropped_records) == (0, 0)
    records = list(TubReader(tmp_path).records())
    assert all(IMAGE_KEY in record for record in records[1:])  # frames kept too


def test_values_that_cannot_be_built_stop_the_writer_in_one_line(tmp_path: Path) -> None:
    writer = TickWriter(queue_ticks=40)
    sink = writer.add(tmp_path, INPUTS, TYPES)
    assert sink.submit(_values(0)) == 0

    def broken() -> dict:
        raise ValueError("no such key")

    assert sink.submit_later(broken, frames=1) == 1
    _wait_until(lambda: writer.failure is not None)
    writer.close()
    assert "writing record 1 failed (no such key)" in writer.failure
    assert "\n" not in writer.failure
    assert [r["_index"] for r in TubReader(tmp_path).records()] == [0]  # what came before
