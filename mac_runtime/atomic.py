"""Write files so that a reader, a crash or an error never sees half of one.

Everything goes to a temporary file beside the target (same file system, so the final
rename is atomic) and is renamed over the target only when complete; on any error the
temporary file is removed, leaving the old file or nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

# mkstemp makes files owner-only; results and configs should read like any new file.
FILE_MODE = 0o644


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = "", fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside `path` for a library that writes by file name
    (`savefig`, `onnx.save`); rename it over `path` when the block ends without error."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=directory)
    os.close(handle)
    try:
        yield Path(temporary)
        if fsync:
            with open(temporary, "rb") as stream:
                os.fsync(stream.fileno())
        os.chmod(temporary, FILE_MODE)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_file(
    path: str | Path, mode: str = "w", suffix: str = "", fsync: bool = True
) -> Iterator[IO[Any]]:
    """Open a temporary file beside `path` for writing (`mode` "w" or "wb"); it replaces
    `path` when the block ends without error."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', not {mode!r}")
    with atomic_path(path, suffix=suffix, fsync=False) as temporary:
        with open(temporary, mode) as stream:
            yield stream
            stream.flush()
            if fsync:
                os.fsync(stream.fileno())


def write_text_atomic(path: str | Path, text: str, fsync: bool = True) -> None:
    with atomic_file(path, "w", fsync=fsync) as stream:
        stream.write(text)


def write_json_atomic(
    path: str | Path, document: Any, indent: int | None = 2, sort_keys: bool = False
) -> None:
    with atomic_file(path, "w") as stream:
        json.dump(document, stream, indent=indent, sort_keys=sort_keys)
        stream.write("\n")
