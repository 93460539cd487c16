"""The size an encoded PNG or JPEG declares, read from its header before it is decoded.

Why: a few hundred bytes of PNG or JPEG can declare an image of a billion pixels, which
OpenCV would allocate (its own limit, CV_IO_MAX_IMAGE_PIXELS, is 2^30 pixels). Every
decoder of untrusted images (tub files, simulator messages) checks the declared size first.

Formats: PNG's IHDR chunk is the first chunk after the 8-byte signature, width then height
as big-endian 32-bit integers (PNG specification, ISO/IEC 15948, 11.2.2); a JPEG's frame
header (a start-of-frame marker SOF0-SOF15 other than DHT C4, JPG C8 and DAC CC) holds
height then width as big-endian 16-bit integers after the segment length and precision
(ITU-T T.81, B.2.2).
"""

from __future__ import annotations

import struct

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
JPEG_SIGNATURE = b"\xff\xd8"
# 16.8 megapixels: four times a 4K frame's pixel count; no camera of a small car comes near.
MAX_DECODED_PIXELS = 4096 * 4096


def declared_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame; None when not found."""
    if data.startswith(PNG_SIGNATURE) and len(data) >= 24 and data[12:16] == b"IHDR":
        width, height = struct.unpack(">II", data[16:24])
        return width, height
    if not data.startswith(JPEG_SIGNATURE):
        return None
    position = 2
    while position + 9 <= len(data):
        if data[position] != 0xFF:
            return None
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte
            position += 1
            continue
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # SOF0-SOF15
            height, width = struct.unpack(">HH", data[position + 5 : position + 9])
            return width, height
        position += 2 + struct.unpack(">H", data[position + 2 : position + 4])[0]
    return None


def oversize_problem(data: bytes) -> str | None:
    """Why `data` must not be decoded (it declares more than MAX_DECODED_PIXELS), or None.
    An image without a readable header is left to the decoder, which refuses it."""
    return size_problem(declared_size(data))


def size_problem(size: tuple[int, int] | None) -> str | None:
    """`oversize_problem` for a size `declared_size` already read."""
    if size is not None and size[0] * size[1] > MAX_DECODED_PIXELS:
        return f"declares {size[0]} x {size[1]} pixels, more than {MAX_DECODED_PIXELS:,} decoded"
    return None
