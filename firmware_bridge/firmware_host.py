"""The board's C parser and controller compiled for this computer, driven through ctypes.

`make -C firmware_bridge/firmware host` builds build/host/libmacfirmware.so from the same
protocol.c and controller.c that go into the ATmega328P image (plus host_api.c, which hides
the structs behind handles). Tests and benchmarks use this to hold the C code to the shared
vectors and to the Python emulator:

    library = load_library(build_host_library(tmp_dir))
    decoder = HostDecoder(library)
    frames = decoder.feed(data)          # [(type, sequence, payload), ...]
    board = HostController(library, now_us=0)
    board.receive(data, now_us); board.set_estop(False, now_us); board.tick(now_us)
    board.take_output(); board.outputs()  # (steering_us, throttle_us, armed, reason)

Needs gcc and make; nothing here runs on the car.
"""

from __future__ import annotations

import ctypes
import os
import subprocess
from pathlib import Path

FIRMWARE_DIR = Path(__file__).resolve().parent / "firmware"
LIBRARY_NAME = "libmacfirmware.so"
COUNTER_NAMES = (
    "frames",
    "framing_errors",
    "crc_errors",
    "version_errors",
    "type_errors",
    "length_errors",
)


def make_host_target(
    build_dir: str | os.PathLike[str], target: str, product: str, timeout_s: float = 120
) -> Path:
    """`make <target>` with the firmware's Makefile into `build_dir`/host; the path of
    `product` there. RuntimeError with make's output if it fails."""
    build_dir = Path(build_dir)
    result = subprocess.run(
        ["make", "-s", "-C", str(FIRMWARE_DIR), target, f"BUILD={build_dir.resolve()}"],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if result.returncode != 0:
        raise RuntimeError(f"make {target} failed:\n{result.stdout}{result.stderr}")
    return build_dir / "host" / product


def build_host_library(build_dir: str | os.PathLike[str]) -> Path:
    """Compile the host library into `build_dir`/host with the firmware's Makefile."""
    return make_host_target(build_dir, "host", LIBRARY_NAME)


def decoded_records(raw: bytes) -> list[tuple[int, int, bytes]]:
    """The C decoder's output records -> [(type, sequence, payload), ...]. A record is the
    type byte, the sequence (u16 little-endian), the payload length byte, the payload."""
    frames: list[tuple[int, int, bytes]] = []
    position = 0
    while position < len(raw):
        length = raw[position + 3]
        frames.append(
            (
                raw[position],
                int.from_bytes(raw[position + 1 : position + 3], "little"),
                raw[position + 4 : position + 4 + length],
            )
        )
        position += 4 + length
    return frames


def load_library(path: str | os.PathLike[str]) -> ctypes.CDLL:
    library = ctypes.CDLL(str(path))
    handle, size, u8p, u32 = ctypes.c_void_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_uint32
    signatures = {
        "mac_host_decoder_new": ([], handle),
        "mac_host_free": ([handle], None),
        "mac_host_decoder_feed": ([handle, u8p, size, ctypes.c_void_p, size], ctypes.c_long),
        "mac_host_decoder_counters": ([handle, ctypes.POINTER(u32)], None),
        "mac_host_encode_frame": (
            [ctypes.c_uint8, ctypes.c_uint16, u8p, size, ctypes.c_void_p],
            size,
        ),
        "mac_host_crc16": ([u8p, size], ctypes.c_uint16),
        "mac_host_controller_new": ([u32, ctypes.c_uint8], handle),
        "mac_host_controller_receive": ([handle, u8p, size, u32], None),
        "mac_host_controller_tick": ([handle, u32], None),
        "mac_host_controller_set_estop": ([handle, ctypes.c_uint8, u32], None),
        "mac_host_controller_take_tx": ([handle, ctypes.c_void_p, size], size),
        "mac_host_controller_outputs": ([handle, ctypes.POINTER(ctypes.c_uint16)], None),
    }
    for name, (arguments, result) in signatures.items():
        function = getattr(library, name)
        function.argtypes = arguments
        function.restype = result
    return library


class HostDecoder:
    """mac_decoder from protocol.c."""

    def __init__(self, library: ctypes.CDLL) -> None:
        self._library = library
        self._handle = library.mac_host_decoder_new()
        self._out = ctypes.create_string_buffer(64 * 1024)

    def __del__(self) -> None:
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._library.mac_host_free(handle)

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        frames: list[tuple[int, int, bytes]] = []
        # Each frame takes 4 + payload bytes in the output; a wire frame is at least 8 bytes,
        # so feeding in pieces of a quarter of the buffer can never overflow it.
        step = len(self._out) // 4
        for start in range(0, len(data), step):
            piece = data[start : start + step]
            written = self._library.mac_host_decoder_feed(
                self._handle, piece, len(piece), self._out, len(self._out)
            )
            if written < 0:
                raise RuntimeError("decoder output buffer too small")
            frames.extend(decoded_records(self._out.raw[:written]))
        return frames

    def counters(self) -> dict[str, int]:
        values = (ctypes.c_uint32 * 6)()
        self._library.mac_host_decoder_counters(self._handle, values)
        return dict(zip(COUNTER_NAMES, values, strict=True))


class HostController:
    """mac_controller from controller.c, on a time the caller passes in (u32 microseconds)."""

    def __init__(self, library: ctypes.CDLL, now_us: int, watchdog_reset: bool = False) -> None:
        self._library = library
        self._handle = library.mac_host_controller_new(now_us & 0xFFFFFFFF, watchdog_reset)
        self._out = ctypes.create_string_buffer(4096)

    def __del__(self) -> None:
        handle, self._handle = getattr(self, "_handle", None), None
        if handle:
            self._library.mac_host_free(handle)

    def receive(self, data: bytes, now_us: int) -> None:
        self._library.mac_host_controller_receive(
            self._handle, data, len(data), now_us & 0xFFFFFFFF
        )

    def set_estop(self, pressed: bool, now_us: int) -> None:
        self._library.mac_host_controller_set_estop(self._handle, pressed, now_us & 0xFFFFFFFF)

    def tick(self, now_us: int) -> None:
        self._library.mac_host_controller_tick(self._handle, now_us & 0xFFFFFFFF)

    def take_output(self) -> bytes:
        written = self._library.mac_host_controller_take_tx(self._handle, self._out, len(self._out))
        return self._out.raw[:written]

    def outputs(self) -> tuple[int, int, bool, int]:
        """(steering_us, throttle_us, armed, failsafe reason)."""
        values = (ctypes.c_uint16 * 4)()
        self._library.mac_host_controller_outputs(self._handle, values)
        return values[0], values[1], bool(values[2]), values[3]
