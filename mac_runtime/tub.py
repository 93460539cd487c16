"""DonkeyCar tub v2 on disk: our datasets and telemetry, readable by DonkeyCar's tools.

Layout (DonkeyCar, github.com/autorope/donkeycar, donkeycar/parts/tub_v2.py and
donkeycar/parts/datastore_v2.py):

    TUB/manifest.json              5 lines: inputs, types, metadata, manifest metadata
                                   (created_at, sessions), catalog metadata
                                   (paths, current_index, max_len, deleted_indexes)
    TUB/catalog_N.catalog          one JSON record per line, max_len records per catalog
    TUB/catalog_N.catalog_manifest {path, created_at, start_index, line_lengths}
    TUB/images/{index}_cam_image_array_.jpg     RGB as JPEG
    TUB/images/{index}_cam_depth_array_.png     depth, 16-bit PNG, millimetres

Every record gets `_index`, `_session_id` ("yy-mm-dd_N") and `_timestamp_ms`. Deletes are
soft (`deleted_indexes`). Crash safety: each record line goes to the disk in one write as it
is made, images before the line naming them, so `kill -9` loses at most the record in
flight; the reader ignores a torn last line, and a writer that reopens the tub cuts it off
and rebuilds the catalog manifest from the catalog. A write that fails (a full disk) is cut
back to the last complete line before the error goes up, so the tub stays readable. The
catalog manifest is written when a catalog is opened, replaced atomically every
`MANIFEST_EVERY` records and on close (rewriting it per record was the largest per-tick
cost of telemetry).

What a tub may contain, and what happens to a tub that breaks the rules (paths that leave
the tub, symlinked files, malformed lines): `mac_runtime.tub_files`.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import stat
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mac_runtime.atomic import write_text_atomic
from mac_runtime.image_header import oversize_problem
from mac_runtime.tub_files import (
    DEFAULT_MAX_LEN,
    MAX_IMAGE_BYTES,
    BadLine,
    LineReporter,
    Report,
    TubError,
    TubManifest,
    name_problem,
    open_in_tub,
    parse_record_line,
    read_manifest,
    read_tub_file,
    warn_on_stderr,
)

__all__ = [
    "DEFAULT_MAX_LEN",
    "DEPTH_KEY",
    "IMAGE_KEY",
    "TubError",
    "TubManifest",
    "TubReader",
    "TubWriter",
    "image_file_name",
    "read_manifest",
]

IMAGE_KEY = "cam/image_array"
DEPTH_KEY = "cam/depth_array"
DEPTH_PNG_SCALE = 1000.0  # millimetres per metre
MANIFEST_EVERY = 20  # records between catalog-manifest rewrites (1 s at 20 Hz)
_FILE_TYPES = {"image_array": ".jpg", "depth_array": ".png"}
_WRITE_FLAGS = os.O_WRONLY | os.O_CREAT


def image_file_name(index: int, key: str, extension: str) -> str:
    """DonkeyCar's naming: `{index}_{key with / -> _}_.ext`."""
    return f"{index}_{key.replace('/', '_')}_{extension}"


def _write_all(descriptor: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        written = os.write(descriptor, view)
        if written <= 0:  # a full disk may also show as a short write of 0
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        view = view[written:]


class TubWriter:
    """Append records to a tub (new or existing). `types` per input as DonkeyCar names them:
    'float', 'int', 'str', 'boolean', 'list', 'vector', 'nparray', 'image_array'; depth keys
    use 'depth_array' (stored as a 16-bit PNG beside the JPEG). Never writes through a
    symlinked file inside the tub."""

    def __init__(
        self,
        path: str | Path,
        inputs: list[str],
        types: list[str],
        metadata: dict[str, Any] | None = None,
        max_len: int = DEFAULT_MAX_LEN,
        jpeg_quality: int = 95,
        report: Report = warn_on_stderr,
    ) -> None:
        if len(inputs) != len(types):
            raise ValueError("inputs and types must have the same length")
        self.path = Path(path)
        self.images_path = self.path / "images"
        self.jpeg_quality = jpeg_quality
        self.lines = LineReporter(report)
        try:
            self.images_path.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise TubError(f"{self.path}: cannot create tub ({error.strerror})") from None
        manifest_path = self.path / "manifest.json"
        now_s = time.time()
        if os.path.lexists(manifest_path):
            existing = read_manifest(self.path)
            self.inputs, self.types = existing.inputs, existing.types
            if (self.inputs, self.types) != (list(inputs), list(types)):
                raise TubError(
                    f"{self.path}: existing tub has inputs {self.inputs}, not {list(inputs)}; "
                    "write to a new folder"
                )
            self.metadata = existing.metadata
            self.manifest_metadata = existing.manifest_metadata
            self.catalog_paths = list(existing.catalog_paths)
            self.max_len = existing.max_len
            self.deleted_indexes = set(existing.deleted_indexes)
            self.current_index = _count_records(self.path, existing, self.lines)
        else:
            self.inputs, self.types = list(inputs), list(types)
            self.metadata = dict(metadata or {})
            self.manifest_metadata = {"created_at": now_s, "sessions": {}}
            self.catalog_paths = []
            self.max_len = max_len
            self.deleted_indexes = set()
            self.current_index = 0
        self.session_id = self._new_session_id()
        self._catalog_fd: int | None = None
        self._catalog_size = 0  # bytes of complete lines in the open catalog
        self._catalog_manifest: dict[str, Any] | None = None
        self._unsaved_records = 0
        try:
            self._write_manifest()
        except OSError as error:  # a full or read-only disk: nothing was changed
            raise TubError(
                f"{self.path}: cannot write the tub ({error.strerror}); free disk space or "
                "record elsewhere"
            ) from None

    # --- sessions / manifest -------------------------------------------------------------
    def _new_session_id(self) -> str:
        sessions = self.manifest_metadata.setdefault("sessions", {})
        last_id = int(sessions.get("last_id", -1)) + 1
        full_id = f"{_dt.date.today():%y-%m-%d}_{last_id}"
        sessions["last_id"] = last_id
        sessions["last_full_id"] = full_id
        sessions.setdefault("all_full_ids", []).append(full_id)
        return full_id

    def _write_manifest(self) -> None:
        catalog_metadata = {
            "paths": self.catalog_paths,
            "current_index": self.current_index,
            "max_len": self.max_len,
            "deleted_indexes": sorted(self.deleted_indexes),
        }
        lines = [self.inputs, self.types, self.metadata, self.manifest_metadata, catalog_metadata]
        # A rename replaces a symlinked manifest.json itself, never the file it points to.
        write_text_atomic(
            self.path / "manifest.json", "\n".join(json.dumps(x) for x in lines), fsync=False
        )

    def _open_catalog(self) -> None:
        number = self.current_index // self.max_len
        name = f"catalog_{number}.catalog"
        if name not in self.catalog_paths:
            self.catalog_paths.append(name)
            self._write_manifest()  # manifest names the catalog before it has records
        manifest_path = self.path / f"{name}_manifest"
        created_at = time.time()
        try:
            previous = json.loads(read_tub_file(manifest_path, MAX_IMAGE_BYTES))
            stamp = previous.get("created_at") if isinstance(previous, dict) else None
            if isinstance(stamp, (int, float)) and not isinstance(stamp, bool):
                created_at = stamp
        except (OSError, ValueError, RecursionError, TubError):
            pass  # rebuilt below from the catalog itself
        line_lengths = _repair_catalog(self.path / name)
        self._catalog_manifest = {
            "path": name,
            "created_at": created_at,
            "start_index": number * self.max_len,
            "line_lengths": line_lengths,
        }
        self._catalog_fd = open_in_tub(self.path / name, _WRITE_FLAGS | os.O_APPEND)
        self._catalog_size = sum(line_lengths)
        self._save_catalog_manifest()  # a DonkeyCar reader needs one from the first record

    # --- records -----------------------------------------------------------------------
    def write(self, record: dict[str, Any], timestamp_ms: int | None = None) -> int:
        """Write one record; image values are numpy arrays. Returns the record's index."""
        if self._catalog_fd is None or (
            self.current_index // self.max_len
            != self._catalog_manifest["start_index"] // self.max_len
        ):
            self._close_catalog()
            self._open_catalog()
        index = self.current_index
        stored: dict[str, Any] = {}
        for key, kind in zip(self.inputs, self.types, strict=True):
            if key not in record:
                continue
            value = record[key]
            if kind in _FILE_TYPES:
                stored[key] = self._write_image(index, key, kind, value)
            elif kind == "nparray" or isinstance(value, np.ndarray):
                stored[key] = np.asarray(value).tolist()
            elif isinstance(value, np.generic):
                stored[key] = value.item()
            else:
                stored[key] = value
        stored["_timestamp_ms"] = int(time.time() * 1000) if timestamp_ms is None else timestamp_ms
        stored["_index"] = index
        stored["_session_id"] = self.session_id
        line = (json.dumps(stored) + "\n").encode("utf-8")
        assert self._catalog_fd is not None
        try:
            _write_all(self._catalog_fd, line)
        except OSError:
            # Cut the torn line off, so the catalog ends with the last complete record.
            try:
                os.ftruncate(self._catalog_fd, self._catalog_size)
            except OSError:
                pass  # the reader ignores a torn last line anyway
            raise
        self._catalog_size += len(line)
        self._catalog_manifest["line_lengths"].append(len(line))
        self._unsaved_records += 1
        if self._unsaved_records >= MANIFEST_EVERY:
            self._save_catalog_manifest()
        self.current_index += 1
        return index

    def _save_catalog_manifest(self) -> None:
        if self._catalog_manifest is not None:
            write_text_atomic(
                self.path / f"{self._catalog_manifest['path']}_manifest",
                json.dumps(self._catalog_manifest),
                fsync=False,
            )
            self._unsaved_records = 0

    def _write_image(self, index: int, key: str, kind: str, value: np.ndarray) -> str:
        name = image_file_name(index, key, _FILE_TYPES[kind])
        target = self.images_path / name
        if kind == "image_array":
            ok, encoded = cv2.imencode(
                ".jpg",
                cv2.cvtColor(np.asarray(value, dtype=np.uint8), cv2.COLOR_RGB2BGR),
                [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality],
            )
        else:
            millimetres = np.clip(np.nan_to_num(value) * DEPTH_PNG_SCALE, 0, 65535)
            ok, encoded = cv2.imencode(".png", np.round(millimetres).astype(np.uint16))
        if not ok:
            raise TubError(f"{target}: could not encode the image")
        descriptor = open_in_tub(target, _WRITE_FLAGS | os.O_TRUNC)
        try:
            _write_all(descriptor, encoded.tobytes())
        finally:
            os.close(descriptor)
        return name

    def delete(self, index: int) -> None:
        """Soft delete, as DonkeyCar does."""
        self.delete_many([index])

    def delete_many(self, indexes: list[int]) -> None:
        """Soft delete several records with one manifest rewrite."""
        self.deleted_indexes.update(int(index) for index in indexes)
        self._write_manifest()

    def new_session(self) -> str:
        """Start a new session id for the records written from now on (a new start of
        recording): no training window spans two sessions."""
        self.session_id = self._new_session_id()
        self._write_manifest()
        return self.session_id

    def _close_catalog(self) -> None:
        if self._catalog_fd is not None:
            descriptor, self._catalog_fd = self._catalog_fd, None
            os.close(descriptor)
            self._save_catalog_manifest()

    def close(self) -> None:
        """Close the catalog and write both manifests. Every step is tried; the first
        OSError (a full disk) is raised after the others, the tub readable as it is."""
        failure: OSError | None = None
        for step in (self._close_catalog, self._write_manifest):
            try:
                step()
            except OSError as error:
                failure = failure or error
        if failure is not None:
            raise failure

    def __enter__(self) -> TubWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _catalog_lines(
    path: Path, manifest: TubManifest, lines: LineReporter
) -> Iterator[dict[str, Any]]:
    """The valid records of every catalog, in order; bad lines reported once and skipped."""
    image_keys = manifest.image_keys
    for name in manifest.catalog_paths:
        catalog = path / name
        try:
            descriptor = open_in_tub(catalog)
        except FileNotFoundError:
            continue  # named before its first record was written
        with os.fdopen(descriptor, "rb") as handle:
            for number, raw in enumerate(handle, start=1):
                if not raw.endswith(b"\n"):
                    break  # torn last line from a crash: the record in flight
                try:
                    record = parse_record_line(raw, image_keys, f"{catalog}: line {number}")
                except BadLine as error:
                    lines.bad_line(str(catalog), number, str(error))
                    continue
                if record is not None:
                    yield record
        lines.end_of_catalog(str(catalog))


def _repair_catalog(catalog: Path) -> list[int]:
    """Cut off a torn last line (a crash mid-write) and return the byte length of each
    complete line, for the catalog manifest."""
    try:
        descriptor = open_in_tub(catalog, os.O_RDWR)
    except FileNotFoundError:
        return []
    if not stat.S_ISREG(os.fstat(descriptor).st_mode):
        os.close(descriptor)
        raise TubError(f"{catalog}: is not a regular file (a device, FIFO or folder)")
    with os.fdopen(descriptor, "r+b") as handle:
        data = handle.read()
        complete = data[: data.rfind(b"\n") + 1]
        if len(complete) != len(data):
            handle.truncate(len(complete))
    return [len(line) + 1 for line in complete.split(b"\n")[:-1]]


def _count_records(path: Path, manifest: TubManifest, lines: LineReporter) -> int:
    last = -1
    for record in _catalog_lines(path, manifest, lines):
        last = max(last, record["_index"])
    return last + 1


class TubReader:
    """Read a tub written by us or by DonkeyCar. Deleted records are skipped; so are
    malformed lines, each reported once through `report` (default: a `warning:` line on
    stderr). A tub whose manifest is unusable, or that names a file outside itself, raises
    TubError (`mac_runtime.tub_files`)."""

    def __init__(self, path: str | Path, report: Report = warn_on_stderr) -> None:
        self.path = Path(path)
        self.manifest = read_manifest(self.path)
        self.deleted = set(self.manifest.deleted_indexes)
        self.lines = LineReporter(report)

    @property
    def inputs(self) -> list[str]:
        return self.manifest.inputs

    @property
    def has_depth(self) -> bool:
        return DEPTH_KEY in self.manifest.inputs

    @property
    def skipped_lines(self) -> list[tuple[str, int, str]]:
        """(catalog, line number, why) of every line skipped so far."""
        return list(self.lines.skipped)

    def records(self, include_deleted: bool = False) -> Iterator[dict[str, Any]]:
        for record in _catalog_lines(self.path, self.manifest, self.lines):
            if include_deleted or record["_index"] not in self.deleted:
                yield record

    def __len__(self) -> int:
        return sum(1 for _ in self.records())

    def _image_bytes(self, record: dict[str, Any], key: str, what: str) -> tuple[Path, bytes]:
        name = record.get(key)
        problem = name_problem(name)
        if problem is not None:
            raise TubError(f"{self.path}: record {record.get('_index')}: {key} {problem}")
        target = self.path / "images" / name
        try:
            data = read_tub_file(target, MAX_IMAGE_BYTES)
        except (FileNotFoundError, NotADirectoryError):
            raise TubError(f"{target}: missing {what}") from None
        except OSError as error:
            raise TubError(f"{target}: cannot read {what} ({error.strerror})") from None
        oversize = oversize_problem(data)
        if oversize is not None:
            raise TubError(f"{target}: {what} {oversize}; not a camera frame")
        return target, data

    def image(self, record: dict[str, Any], key: str = IMAGE_KEY) -> np.ndarray:
        """RGB uint8 H x W x 3."""
        target, data = self._image_bytes(record, key, "image")
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise TubError(f"{target}: unreadable image (not a JPEG or PNG)")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    def depth(self, record: dict[str, Any], key: str = DEPTH_KEY) -> np.ndarray:
        """Depth in metres, float32 H x W."""
        if key not in record:
            raise TubError(f"{self.path}: record {record.get('_index')} has no {key!r}")
        target, data = self._image_bytes(record, key, "depth image")
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None or image.ndim != 2:
            raise TubError(f"{target}: unreadable depth image (not a 16-bit PNG)")
        return image.astype(np.float32) / DEPTH_PNG_SCALE
