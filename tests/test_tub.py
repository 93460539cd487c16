"""Tub v2 on disk: DonkeyCar's layout, soft deletes, several catalogs, crash recovery."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mac_runtime.tub import (
    DEPTH_KEY,
    IMAGE_KEY,
    TubError,
    TubReader,
    TubWriter,
    image_file_name,
)

INPUTS = [IMAGE_KEY, DEPTH_KEY, "user/angle", "user/throttle", "user/mode"]
TYPES = ["image_array", "depth_array", "float", "float", "str"]


def _record(value: int) -> dict:
    return {
        IMAGE_KEY: np.full((12, 16, 3), value * 10 % 256, np.uint8),
        DEPTH_KEY: np.full((12, 16), 0.5 + value * 0.25, np.float32),
        "user/angle": value / 10.0,
        "user/throttle": 0.3,
        "user/mode": "user",
    }


def _write(path: Path, count: int, max_len: int = 1000) -> None:
    with TubWriter(path, INPUTS, TYPES, max_len=max_len) as writer:
        for value in range(count):
            writer.write(_record(value))


def test_layout_is_donkeycar_tub_v2(tmp_path: Path) -> None:
    _write(tmp_path, 5, max_len=2)
    lines = (tmp_path / "manifest.json").read_text().splitlines()
    assert len(lines) == 5
    inputs, types, _metadata, manifest_metadata, catalog = (json.loads(x) for x in lines)
    assert (inputs, types) == (INPUTS, TYPES)
    assert catalog["paths"] == ["catalog_0.catalog", "catalog_1.catalog", "catalog_2.catalog"]
    assert catalog["max_len"] == 2 and catalog["current_index"] == 5
    assert manifest_metadata["sessions"]["last_full_id"].endswith("_0")
    catalog_manifest = json.loads((tmp_path / "catalog_1.catalog_manifest").read_text())
    assert catalog_manifest["start_index"] == 2
    sizes = [len(line) for line in (tmp_path / "catalog_1.catalog").read_bytes().splitlines(True)]
    assert catalog_manifest["line_lengths"] == sizes
    first = json.loads((tmp_path / "catalog_0.catalog").read_text().splitlines()[0])
    assert first[IMAGE_KEY] == image_file_name(0, IMAGE_KEY, ".jpg") == "0_cam_image_array_.jpg"
    assert (tmp_path / "images" / first[IMAGE_KEY]).is_file()
    assert {"_index", "_session_id", "_timestamp_ms"} <= set(first)


def test_round_trip_with_depth_in_millimetres(tmp_path: Path) -> None:
    _write(tmp_path, 4)
    reader = TubReader(tmp_path)
    records = list(reader.records())
    assert [r["_index"] for r in records] == [0, 1, 2, 3]
    assert reader.has_depth
    assert reader.image(records[2]).shape == (12, 16, 3)
    assert abs(int(reader.image(records[2]).mean()) - 20) <= 2  # JPEG
    assert np.allclose(reader.depth(records[3]), 1.25, atol=1e-3)
    assert records[1]["user/angle"] == pytest.approx(0.1)


def test_soft_delete_and_reopen_starts_a_new_session(tmp_path: Path) -> None:
    _write(tmp_path, 3)
    with TubWriter(tmp_path, INPUTS, TYPES) as writer:
        writer.delete(1)
        writer.write(_record(7))
    reader = TubReader(tmp_path)
    records = list(reader.records())
    assert [r["_index"] for r in records] == [0, 2, 3]
    assert len({r["_session_id"] for r in records}) == 2
    assert [r["_index"] for r in reader.records(include_deleted=True)] == [0, 1, 2, 3]


def test_torn_last_line_is_ignored_and_repaired_on_reopen(tmp_path: Path) -> None:
    _write(tmp_path, 3)
    catalog = tmp_path / "catalog_0.catalog"
    with catalog.open("a") as handle:
        handle.write('{"user/angle": 0.5, "_ind')  # kill -9 in the middle of a line
    assert [r["_index"] for r in TubReader(tmp_path).records()] == [0, 1, 2]
    with TubWriter(tmp_path, INPUTS, TYPES) as writer:
        assert writer.write(_record(3)) == 3
    assert [r["_index"] for r in TubReader(tmp_path).records()] == [0, 1, 2, 3]
    manifest = json.loads((tmp_path / "catalog_0.catalog_manifest").read_text())
    assert len(manifest["line_lengths"]) == 4


def test_other_inputs_on_reopen_are_refused(tmp_path: Path) -> None:
    _write(tmp_path, 1)
    with pytest.raises(TubError, match="existing tub has inputs"):
        TubWriter(tmp_path, ["user/angle"], ["float"])


def test_not_a_tub_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(TubError, match="not a tub"):
        TubReader(tmp_path)
    (tmp_path / "manifest.json").write_text("garbage")
    with pytest.raises(TubError, match="5 JSON lines"):
        TubReader(tmp_path)
