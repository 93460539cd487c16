"""Preprocessing ahead of the tick: a source's own thread turns each new frame into the
pilot's input while the control thread waits for its deadline.

Why: preprocessing one 120 x 160 RGB-D frame (`mac_runtime.preprocess.preprocess_frame`:
three strided uint8 planes cast and scaled, depth clipped and scaled, 300 kB of float32
written) is most of the loop's own cost per tick, more so right after inference has
emptied the caches. A camera delivers its frame up to a period before the tick that uses
it, so a source that decodes on its own thread (cameras, replay) also preprocesses there,
and the tick only copies the finished planes into the pilot's buffer.

How: the pilot owns a `FramePreparer` for its contract's input; the loop hands it to the
source (`FrameSource.set_preparer`) before opening it. The source calls `prepare(rgb,
depth)` on its thread as a frame is decoded; the pilot's `push` calls `take(rgb)` and gets
the planes prepared from that very array (matched by identity, so a frame is never paired
with another frame's planes), or None, and then preprocesses the frame itself as before.
Both paths run the same function with the same spec, so the pilot's input is bit for bit
the same either way (tests/test_frame_prep.py). At most `capacity` prepared frames are
kept; the oldest go first.

In place: copying the planes into the window pilot's ring (300 kB for 120 x 160 RGB-D, into
memory the inference has just pushed out of the caches) was then the largest cost left on
the tick. Once an inference has returned, the ring units the next push will write are
read by nobody, so the pilot lends them to the preparer (`lend`), and the preparer's own
worker thread copies the frame the next push will most likely take into them: the newest
prepared frame for a camera, which the loop always takes, the next one in order for a
replay (`attach(serves_newest=False)`). The push first takes the buffers back (`reclaim`,
waiting for a copy in progress, so the two threads never write the same memory); when
they hold its very frame the push only advances the ring, otherwise it copies or
preprocesses as before.

The worker must get the GIL before the next push. It gets it when the loop thread next
releases it, at the emit's sleep, and the loop thread then waits for the worker to reach
its copy (which releases the GIL again). So the worker's wake-up runs as little Python as
possible: the lender picks the frame and hands the job over (`_dispatch`), and the worker
sleeps on a raw lock, not a condition variable, whose wake-up path is Python code
(docs/runtime.md gives the measurements).

Unlike the other threads beside the loop (mac_runtime.background), the worker runs at the
loop thread's own priority: the loop waits for a copy in progress, so a worker at
background priority, sharing a core with the decoder and the tub writer, kept the loop
waiting for a whole time slice (2 ms for an 80 µs copy). Only the loop's thread starts it
(in `lend`), so it inherits that thread's nice value and policy, never the lower
priority of the source thread whose `prepare` found the buffers lent.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from mac_runtime.contract import InputSpec
from mac_runtime.preprocess import preprocess_frame

# More than a camera or the replay decoder keeps ahead of the loop (8 frames).
DEFAULT_CAPACITY = 16
# The worker thread ends after this long with nothing to do (the run ended); the next lend
# starts it again. At 20 Hz a lend comes every 50 ms.
WORKER_IDLE_S = 1.0


class FramePreparer:
    """Frames preprocessed by a source's thread, waiting for the pilot's next push."""

    def __init__(self, spec: InputSpec, capacity: int = DEFAULT_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self.spec = spec
        self.capacity = capacity
        self._lock = threading.Lock()
        self._condition = threading.Condition(self._lock)
        # id(rgb) -> (rgb, planes); the array is kept so that its id is not reused.
        self._prepared: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.prepared = 0  # frames prepared (statistics)
        self.taken = 0  # pushes that found their frame prepared
        self.in_place = 0  # of those, pushes that found it already in the pilot's buffers
        self.failed = 0  # frames the spec cannot take (the pilot's push says why)
        self.fill_errors = 0  # copies into lent buffers that raised (none counts as held)
        # In place (all under `_condition`): a source with a thread prepares for us; the
        # buffers lent until the next push; the frame they hold (the array, so its id stays
        # unique), None while empty or being written; the frame handed to the worker and not
        # begun yet (called off whenever the lent buffers change); whether the worker writes
        # now.
        self.attached = False
        self.serves_newest = True
        self._lent: tuple[np.ndarray, ...] | None = None
        self._holding: np.ndarray | None = None
        self._job: tuple[np.ndarray, np.ndarray] | None = None  # a prepared entry
        self._writing = False
        self._worker: threading.Thread | None = None
        # The worker sleeps on this raw lock, released once per job (`_signalled` until it
        # wakes): a lock's wake-up runs no Python, so the worker reaches its copy within a
        # few bytecodes of getting the GIL, which it gets at the loop's next sleep.
        self._go = threading.Lock()
        self._go.acquire()
        self._signalled = False

    def attach(self, serves_newest: bool = True) -> None:
        """A source's thread will prepare frames: buffers lent from now on are filled.
        `serves_newest`: the source hands the loop its newest frame (a camera); False: its
        frames in order (a replay)."""
        with self._condition:
            self.attached = True
            self.serves_newest = serves_newest

    def detach(self) -> None:
        """The source stopped (closed, or another took its place): nothing is lent or
        prepared any more until a source attaches again."""
        with self._condition:
            # Nothing is lent or handed out from now on, even while a copy in progress ends.
            self.attached = False
            self._lent = None
            self._job = None
            while self._writing:
                self._condition.wait()
            self._holding = None
            self._prepared.clear()
            self._condition.notify_all()

    def prepare(self, rgb: np.ndarray, depth: np.ndarray | None) -> None:
        """On the source's thread: preprocess one decoded frame for the pilot. A frame the
        spec cannot take (no depth for a depth model, say) is left to the pilot, whose push
        raises the error the loop reports."""
        try:
            planes = preprocess_frame(rgb, depth, self.spec)
        except Exception:  # noqa: BLE001 - never on the source's thread: push raises it again
            self.failed += 1
            return
        with self._condition:
            self._prepared[id(rgb)] = (rgb, planes)
            while len(self._prepared) > self.capacity:
                self._prepared.popitem(last=False)
            self.prepared += 1
            if self._lent is not None:
                self._dispatch()

    def take(self, rgb: np.ndarray) -> np.ndarray | None:
        """On the loop thread: the planes prepared from `rgb` itself, or None. Frames
        prepared before it are dropped: the loop never goes back to an older frame."""
        with self._lock:
            entry = self._pop_through(rgb)
        if entry is None:
            return None
        self.taken += 1  # the same array: its id cannot be reused while it is kept
        return entry[1]

    def _pop_through(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """`rgb`'s entry and every older one out of the prepared frames (lock held)."""
        key = id(rgb)
        if key not in self._prepared:
            return None
        while True:
            older, entry = self._prepared.popitem(last=False)
            if older == key:
                return entry

    # --- in place ------------------------------------------------------------------------
    def lend(self, buffers: tuple[np.ndarray, ...]) -> None:
        """On the loop thread, once nothing reads `buffers` until the next push: the worker
        writes a prepared frame's planes into the first and copies them into the others (a
        mirrored ring's second copy). Ignored unless a source is attached."""
        with self._condition:
            if not self.attached:
                return
            while self._writing:  # still filling buffers lent before and never taken back
                self._condition.wait()
            self._lent = buffers
            self._holding = None
            self._job = None
            if self._worker is None and not self._start_worker():
                return  # no thread to be had: the pushes copy, as without one
            self._dispatch()

    def reclaim(self, rgb: np.ndarray | None) -> bool:
        """On the loop thread, before the pilot writes the lent buffers again (a push, a
        reset): take them back, waiting for a copy in progress (one the worker has not
        begun is called off: the push copies as before). True when they hold the planes of
        `rgb` itself, which then counts as taken (as `take` would)."""
        with self._condition:
            # No copy is handed out from now on (not even the next one a finishing copy
            # would hand out), and one not begun is called off. A copy in progress is
            # waited for even when nothing is lent any more (a detach on another thread).
            lent = self._lent
            self._lent = None
            self._job = None
            while self._writing:
                self._condition.wait()
            if lent is None:
                return False
            hit = rgb is not None and self._holding is rgb
            self._holding = None
            if hit:
                self._pop_through(rgb)
                self.taken += 1
                self.in_place += 1
            return hit

    def wait_filled(self, timeout_s: float) -> bool:
        """Wait until the lent buffers hold a frame (tests, benchmarks); False on timeout or
        when nothing is lent."""
        with self._condition:
            return self._condition.wait_for(self._settled, timeout_s) and self._lent is not None

    def _settled(self) -> bool:
        """Nothing lent, or the lent buffers hold a frame and no copy is due (lock held)."""
        return self._lent is None or (
            self._holding is not None and not self._writing and self._job is None
        )

    def _candidate(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The prepared frame the next push most likely takes (lock held)."""
        if not self._prepared:
            return None
        if self.serves_newest:
            return next(reversed(self._prepared.values()))
        return next(iter(self._prepared.values()))

    def _start_worker(self) -> bool:
        """On the loop's thread (lock held): start the worker, at that thread's priority
        (module docstring). False when no thread can be had."""
        worker = threading.Thread(target=self._fill, name="frame preparer", daemon=True)
        try:
            worker.start()
        except RuntimeError:
            return False
        self._worker = worker
        return True

    def _dispatch(self) -> None:
        """Hand the worker the copy the lent buffers need now, if any (lock held): the
        likely frame, unless they hold it already or a copy is under way (the worker looks
        again when it ends). Without a worker (it ended, idle) the job waits for the next
        lend, which starts one."""
        if self._lent is None or self._writing or self._worker is None:
            return
        entry = self._candidate()
        if entry is None or entry[0] is self._holding:
            return
        self._job = entry
        if not self._signalled:
            self._signalled = True
            self._go.release()

    def _fill(self) -> None:
        """The worker: wait for a job, copy it in, look for the next."""
        while True:
            woken = self._go.acquire(timeout=WORKER_IDLE_S)
            with self._condition:
                if not woken:
                    if self._signalled:  # released just after the timeout: take it
                        continue
                    # Idle (the run ended, or the camera stalled): end; the next job starts
                    # a worker again.
                    self._worker = None
                    return
                self._signalled = False
                entry, buffers = self._job, self._lent
                self._job = None
                if entry is None or buffers is None:  # called off before it began
                    continue
                self._holding = None
                self._writing = True
            try:
                np.copyto(buffers[0], entry[1])
                for mirror in buffers[1:]:
                    np.copyto(mirror, buffers[0])
                copied = True
            except Exception:  # noqa: BLE001 - a failed copy only loses the shortcut
                copied = False
            with self._condition:
                self._writing = False
                self._condition.notify_all()
                if not copied:  # half written: not held; the push copies as before
                    self.fill_errors += 1
                    self._worker = None
                    return
                # Lends, reclaims and detaches wait for a copy in progress, so what it
                # wrote is what the lent buffers (or those a reclaim waits for) hold.
                self._holding = entry[0]
                self._dispatch()  # a newer frame came while this one was copied
