"""Fuzz the frame decoder, Python and C: random bytes and bit-flipped frames must never crash
it, never be accepted, and never cost a good frame; both implementations must agree.

    .venv/bin/python benchmarks/fuzz_protocol.py            # 1e6 random + bit-flipped frames
    .venv/bin/python benchmarks/fuzz_protocol.py --scale 0.1

The C side is firmware_bridge/firmware/host_decode.c built with AddressSanitizer and
UndefinedBehaviorSanitizer (`make host-decode`); it also runs every byte through the board's
controller, so a memory error anywhere in the board logic aborts it and counts as a crash.

Streams (each frame between its own 0x00 delimiters, fed in random-sized reads):
  valid    intact frames of every type: all must come out, unchanged
  flipped  intact frames with 1-3 random bit flips anywhere: none may be accepted
  random   runs of 1-100 random bytes (zeros included): none should be accepted
  mixed    intact frames between garbage and flipped frames: exactly the intact ones
"""

from __future__ import annotations

import argparse
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from firmware_bridge import protocol as p
from firmware_bridge.firmware_host import COUNTER_NAMES, decoded_records, make_host_target

TYPES = list(p.MessageType)


def random_frame(generator: random.Random) -> tuple[bytes, tuple[int, int, bytes]]:
    frame_type = generator.choice(TYPES)
    payload = generator.randbytes(p.PAYLOAD_SIZE[frame_type])
    if generator.random() < 0.3:  # zeros and 0xff exercise COBS
        payload = bytes(generator.choice((0, 0xFF, byte)) for byte in payload)
    sequence = generator.randrange(0x10000)
    return p.encode_raw_frame(frame_type, sequence, payload), (int(frame_type), sequence, payload)


def flipped(wire: bytes, generator: random.Random) -> bytes:
    corrupted = bytearray(wire)
    positions = set()
    while len(positions) < generator.randint(1, 3):
        positions.add((generator.randrange(1, len(wire) - 1), generator.randrange(8)))
    for index, bit in positions:
        corrupted[index] ^= 1 << bit
    return bytes(corrupted)


def garbage(generator: random.Random) -> bytes:
    return generator.randbytes(generator.randint(1, 100)) + b"\x00"


def make_streams(scale: float, seed: int) -> dict[str, tuple[bytes, list, int]]:
    """name -> (bytes, frames that must come out, number of fuzz items in it)."""
    generator = random.Random(seed)
    counts = {
        "valid": int(100_000 * scale),
        "flipped": int(800_000 * scale),
        "random": int(200_000 * scale),
        "mixed": int(100_000 * scale),
    }
    streams: dict[str, tuple[bytes, list, int]] = {}
    with tqdm(total=sum(counts.values()), desc="generating", unit="frame") as progress:
        parts, wanted = [], []
        for _ in range(counts["valid"]):
            wire, frame = random_frame(generator)
            parts.append(wire)
            wanted.append(frame)
            progress.update()
        streams["valid"] = (b"".join(parts), wanted, counts["valid"])
        parts = []
        for _ in range(counts["flipped"]):
            parts.append(flipped(random_frame(generator)[0], generator))
            progress.update()
        streams["flipped"] = (b"".join(parts), [], counts["flipped"])
        parts = [b"\x00"]
        for _ in range(counts["random"]):
            parts.append(garbage(generator))
            progress.update()
        streams["random"] = (b"".join(parts), [], counts["random"])
        parts, wanted = [], []
        for _ in range(counts["mixed"]):
            roll = generator.random()
            if roll < 0.4:
                wire, frame = random_frame(generator)
                parts.append(wire)
                wanted.append(frame)
            elif roll < 0.7:
                parts.append(flipped(random_frame(generator)[0], generator))
            else:
                parts.append(generator.randbytes(generator.randint(1, 100)))  # no delimiter
            progress.update()
        streams["mixed"] = (b"".join(parts), wanted, counts["mixed"])
    return streams


def feed_python(data: bytes, seed: int) -> tuple[list, dict[str, int], float, int]:
    """(frames, counters, seconds, crashes)."""
    generator = random.Random(seed)
    decoder = p.FrameDecoder()
    frames = []
    crashes = 0
    start = time.perf_counter()
    position = 0
    while position < len(data):
        size = generator.choice((1, 7, 64, 1000, 4096))
        try:
            for frame in decoder.feed(data[position : position + size]):
                frames.append((int(frame.type), frame.sequence, frame.payload))
        except Exception:  # noqa: BLE001 - counting crashes is the point
            crashes += 1
        position += size
    seconds = time.perf_counter() - start
    counters = {name: getattr(decoder.counters, name) for name in COUNTER_NAMES}
    return frames, counters, seconds, crashes


def feed_c(executable: Path, data: bytes) -> tuple[list, dict[str, int], float, int]:
    start = time.perf_counter()
    result = subprocess.run([str(executable)], input=data, capture_output=True, timeout=1800)
    seconds = time.perf_counter() - start
    if result.returncode != 0:
        sys.stderr.write(result.stderr.decode(errors="replace")[-3000:])
        return [], {}, seconds, 1
    frames = decoded_records(result.stdout)
    counters = {}
    for item in result.stderr.decode().split():
        name, _, value = item.partition("=")
        counters[name] = int(value)
    return frames, counters, seconds, 0


def build_c(directory: Path) -> Path:
    try:
        return make_host_target(directory, "host-decode", "mac_decode", timeout_s=300)
    except RuntimeError as error:
        raise SystemExit(f"error: {error}") from None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", type=float, default=1.0, help="1.0 = 1e6 random + flipped")
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--no-c", action="store_true", help="skip the C decoder")
    arguments = parser.parse_args()

    streams = make_streams(arguments.scale, arguments.seed)
    failures = 0
    totals = {"items": 0, "py_crashes": 0, "c_crashes": 0, "corrupt_accepted": 0}
    with tempfile.TemporaryDirectory() as directory:
        executable = None if arguments.no_c else build_c(Path(directory))
        print(
            f"\n{'stream':8} {'items':>9} {'bytes':>11} {'accepted':>9} {'wanted':>8} "
            f"{'py s':>6} {'py item/s':>11} {'C s':>6} {'C/py':>6}  result"
        )
        for name, (data, wanted, items) in tqdm(streams.items(), desc="decoding", leave=False):
            totals["items"] += items
            py_frames, py_counters, py_seconds, py_crashes = feed_python(data, arguments.seed)
            totals["py_crashes"] += py_crashes
            ok = py_crashes == 0 and py_frames == wanted
            c_seconds = float("nan")
            if executable is not None:
                c_frames, c_counters, c_seconds, c_crashes = feed_c(executable, data)
                totals["c_crashes"] += c_crashes
                ok = ok and c_crashes == 0 and c_frames == py_frames and c_counters == py_counters
            if name in ("flipped", "random"):
                totals["corrupt_accepted"] += len(py_frames)
            elif name == "mixed":
                totals["corrupt_accepted"] += max(0, len(py_frames) - len(wanted))
            failures += not ok
            ratio = py_seconds / c_seconds if c_seconds == c_seconds else float("nan")
            print(
                f"{name:8} {items:9d} {len(data):11d} {len(py_frames):9d} {len(wanted):8d} "
                f"{py_seconds:6.2f} {items / py_seconds:11.0f} {c_seconds:6.2f} "
                f"{1 / ratio if ratio == ratio else float('nan'):6.2f}  {'ok' if ok else 'FAIL'}"
            )
            print(f"         python counters {py_counters}")
    fuzzed = streams["flipped"][2] + streams["random"][2]
    print(
        f"\nrandom + bit-flipped items: {fuzzed}; all items: {totals['items']}\n"
        f"crashes: python {totals['py_crashes']}, C (ASan+UBSan) {totals['c_crashes']}"
        f"{' (C skipped)' if arguments.no_c else ''}\n"
        f"corrupted or random frames accepted: {totals['corrupt_accepted']}\n"
        f"python and C agree on every frame and counter: "
        f"{'n/a' if arguments.no_c else ('yes' if failures == 0 else 'NO')}"
    )
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
