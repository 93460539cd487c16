"""Class 2, malformed tub data: a catalog line that cannot be a record is reported once
(file, line number, why) and skipped; a manifest that cannot be used refuses the tub with
one line naming the field. Never a traceback: in-process through TubReader / TubWriter and
the training and export readers, and as processes through mac-run and mac-train."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mac_runtime.tub import IMAGE_KEY, TubError, TubReader, TubWriter
from mac_runtime.tub_files import REPORTED_LINES_PER_CATALOG
from tests.hostile_helpers import (
    assert_one_error,
    catalog_lines,
    manifest_lines,
    rewrite_catalog,
    run_tool,
    tree,
    valid_tub,
    write_manifest_lines,
)
from tests.onnx_models import mean_channel_model

DEEP = 100_000

BAD_LINES: dict[str, bytes] = {
    "invalid UTF-8": b'{"_index": 3, "user/angle": "\xff\xfe"}',
    "a list": b"[1, 2, 3]",
    "a number": b"42",
    "a string": b'"cam/image_array"',
    "null": b"null",
    "deep list": b"[" * DEEP + b"]" * DEEP,
    "deep object": b'{"a": ' * DEEP + b"1" + b"}" * DEEP,
    "not JSON": b"{this is not json",
    "_index missing": b'{"user/angle": 0.1}',
    "_index Infinity": b'{"_index": Infinity}',
    "_index NaN": b'{"_index": NaN}',
    "_index text": b'{"_index": "3"}',
    "_index float": b'{"_index": 3.5}',
    "_index negative": b'{"_index": -1}',
    "_index bool": b'{"_index": true}',
    "_index huge digits": b'{"_index": 1' + b"0" * 5000 + b"}",
    "image an int": b'{"_index": 3, "cam/image_array": 7}',
    "image null": b'{"_index": 3, "cam/image_array": null}',
    "image a list": b'{"_index": 3, "cam/image_array": ["a.jpg"]}',
    "image an object": b'{"_index": 3, "cam/image_array": {"path": "a.jpg"}}',
    "depth an int": b'{"_index": 3, "cam/image_array": "3_cam_image_array_.jpg", '
    b'"cam/depth_array": 0}',
}


def _collecting() -> tuple[list[str], object]:
    lines: list[str] = []
    return lines, lines.append


@pytest.mark.parametrize("name", sorted(BAD_LINES))
def test_a_bad_catalog_line_is_reported_once_and_skipped(tmp_path: Path, name: str) -> None:
    tub = valid_tub(tmp_path / "tub")
    records = catalog_lines(tub)
    rewrite_catalog(tub, [*records[:3], BAD_LINES[name], *records[4:]])
    reports, report = _collecting()
    reader = TubReader(tub, report=report)
    assert [record["_index"] for record in reader.records()] == [0, 1, 2, 4, 5]
    assert len(reader) == 5 and list(reader.records())  # read again: not reported again
    assert len(reports) == 1, reports
    assert reports[0].startswith(f"warning: {tub / 'catalog_0.catalog'}: line 4: ")
    assert reports[0].endswith("; line skipped") and "\n" not in reports[0]
    assert reader.skipped_lines[0][1] == 4


def test_blank_lines_and_a_torn_last_line_are_not_errors(tmp_path: Path) -> None:
    tub = valid_tub(tmp_path / "tub")
    records = catalog_lines(tub)
    rewrite_catalog(tub, [records[0], b"", b"   ", *records[1:]])
    with (tub / "catalog_0.catalog").open("ab") as handle:
        handle.write(b'{"_index": 6, "cam/ima')
    reports, report = _collecting()
    assert len(TubReader(tub, report=report)) == 6 and reports == []


def test_many_bad_lines_are_summarised_after_the_first_ten(tmp_path: Path) -> None:
    tub = valid_tub(tmp_path / "tub")
    records = catalog_lines(tub)
    rewrite_catalog(tub, [*records, *([b"[]"] * 500)])
    reports, report = _collecting()
    assert len(TubReader(tub, report=report)) == 6
    assert len(reports) == REPORTED_LINES_PER_CATALOG + 1
    assert reports[-1].endswith(f"{500 - REPORTED_LINES_PER_CATALOG} more bad lines skipped")


def test_a_writer_reopening_a_tub_with_bad_lines_appends_after_the_good_ones(
    tmp_path: Path,
) -> None:
    tub = valid_tub(tmp_path / "tub")
    records = catalog_lines(tub)
    rewrite_catalog(tub, [*records, BAD_LINES["_index Infinity"], BAD_LINES["a list"]])
    reports, report = _collecting()
    reader = TubReader(tub, report=report)
    with TubWriter(tub, reader.inputs, reader.manifest.types, report=report) as writer:
        assert writer.write({IMAGE_KEY: np.zeros((12, 16, 3), np.uint8)}) == 6
    assert [record["_index"] for record in TubReader(tub, report=report).records()] == list(
        range(7)
    )


BAD_MANIFESTS = {
    "max_len text": (4, "max_len", "abc"),
    "max_len zero": (4, "max_len", 0),
    "max_len bool": (4, "max_len", True),
    "deleted_indexes text": (4, "deleted_indexes", ["x"]),
    "deleted_indexes not a list": (4, "deleted_indexes", 3),
    "deleted_indexes negative": (4, "deleted_indexes", [-2]),
    "paths not a list": (4, "paths", "catalog_0.catalog"),
    "paths of numbers": (4, "paths", [0]),
    "current_index text": (4, "current_index", "7"),
    "sessions a list": (3, "sessions", []),
    "last_id text": (3, "sessions", {"last_id": "x"}),
    "all_full_ids numbers": (3, "sessions", {"all_full_ids": [1]}),
}


@pytest.mark.parametrize("name", sorted(BAD_MANIFESTS))
def test_a_manifest_field_of_the_wrong_type_refuses_the_tub(tmp_path: Path, name: str) -> None:
    tub = valid_tub(tmp_path / "tub")
    line, key, value = BAD_MANIFESTS[name]
    lines = manifest_lines(tub)
    lines[line][key] = value
    write_manifest_lines(tub, lines)
    with pytest.raises(TubError) as error:
        TubReader(tub)
    assert "\n" not in str(error.value) and key in str(error.value)
    with pytest.raises(TubError):
        TubWriter(tub, lines[0], lines[1])


@pytest.mark.parametrize(
    "content",
    [
        b"",
        b"garbage",
        b"\xff\xfe\x00manifest",
        b"[]\n[]\n{}\n{}\n",  # four lines
        b'["a"]\n["float", "int"]\n{}\n{}\n{}',  # types do not match inputs
        b'["a", "a"]\n["float", "int"]\n{}\n{}\n{}',
        b"{}\n[]\n{}\n{}\n{}",
        b"[]\n[]\n[]\n{}\n{}",
        b"[]\n[]\n{}\n{}\n[]",
        b"[" * DEEP + b"]" * DEEP + b"\n[]\n{}\n{}\n{}",
    ],
)
def test_an_unusable_manifest_is_one_line(tmp_path: Path, content: bytes) -> None:
    tub = tmp_path / "tub"
    tub.mkdir()
    (tub / "manifest.json").write_bytes(content)
    with pytest.raises(TubError) as error:
        TubReader(tub)
    assert "\n" not in str(error.value) and "manifest.json" in str(error.value)


def test_readers_built_on_the_tub_reader_skip_and_refuse_alike(tmp_path: Path) -> None:
    from export.onnx_export import sample_windows_from_tub
    from tests.onnx_models import make_contract
    from training.dataset import scan_tubs

    tub = valid_tub(tmp_path / "tub", frames=8)
    records = catalog_lines(tub)
    rewrite_catalog(tub, [*records[:4], BAD_LINES["deep list"], *records[5:]])
    index = scan_tubs([tub], need_depth=True)  # training: record 4 skipped
    assert list(index.record_index) == [0, 1, 2, 3, 5, 6, 7]
    windows = sample_windows_from_tub(tub, make_contract().input)  # export's parity data
    assert windows and windows[0].shape[1] == 3
    lines = manifest_lines(tub)
    lines[4]["max_len"] = "abc"
    write_manifest_lines(tub, lines)
    with pytest.raises(TubError, match="max_len"):
        scan_tubs([tub], need_depth=True)
    with pytest.raises(TubError, match="max_len"):
        sample_windows_from_tub(tub, make_contract().input)


# --- random bytes and random JSON -------------------------------------------------------------
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=4)
        | st.dictionaries(st.sampled_from(["_index", IMAGE_KEY, "user/angle", "x"]), children)
    ),
    max_leaves=12,
)
records_like = st.fixed_dictionaries(
    {}, optional={"_index": json_values | st.integers(-3, 50), IMAGE_KEY: json_values}
)


def _check_reader(tub: Path) -> None:
    """Whatever the catalog holds: a clean TubError, or records that are all usable."""
    reports, report = _collecting()
    try:
        records = list(TubReader(tub, report=report).records())
    except TubError as error:
        assert "\n" not in str(error)
        return
    for record in records:
        assert isinstance(record, dict)
        assert isinstance(record["_index"], int) and record["_index"] >= 0
        assert isinstance(record.get(IMAGE_KEY, ""), str)
    assert all("\n" not in line for line in reports)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=40), max_size=8))
def test_random_bytes_in_a_catalog(tmp_path_factory: pytest.TempPathFactory, lines) -> None:
    tub = valid_tub(tmp_path_factory.mktemp("tub") / "tub", frames=1)
    (tub / "catalog_0.catalog").write_bytes(b"\n".join(lines) + b"\n")
    _check_reader(tub)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(json_values | records_like, max_size=6))
def test_random_json_in_a_catalog(tmp_path_factory: pytest.TempPathFactory, values) -> None:
    tub = valid_tub(tmp_path_factory.mktemp("tub") / "tub", frames=1)
    text = "".join(json.dumps(value) + "\n" for value in values)
    (tub / "catalog_0.catalog").write_text(text)
    _check_reader(tub)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(json_values, min_size=0, max_size=6))
def test_random_json_manifests(tmp_path_factory: pytest.TempPathFactory, lines) -> None:
    tub = valid_tub(tmp_path_factory.mktemp("tub") / "tub", frames=1)
    original = manifest_lines(tub)
    # Random lines, and random values in the catalog metadata of a real manifest.
    for candidate in (lines, [*original[:4], dict(enumerate(lines))]):
        (tub / "manifest.json").write_text("\n".join(json.dumps(line) for line in candidate))
        _check_reader(tub)


# --- the CLIs ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return mean_channel_model(tmp_path_factory.mktemp("model") / "m.onnx")


def test_mac_run_skips_bad_lines_with_one_warning_each(tmp_path: Path, model: Path) -> None:
    tub = valid_tub(tmp_path / "tub", frames=10)
    records = catalog_lines(tub)
    bad = [BAD_LINES["invalid UTF-8"], BAD_LINES["deep object"], BAD_LINES["image null"]]
    rewrite_catalog(tub, [*records[:3], *bad, *records[3:]])
    result = run_tool(
        "mac-run", "--model", str(model), "--source", f"replay:{tub}", "--bridge", "null://"
    )
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert [line.split(": line ")[1].split(":")[0] for line in warnings] == ["4", "5", "6"]


@pytest.mark.parametrize("tool", ["mac-run", "mac-train", "mac-sil"])
def test_an_unusable_manifest_is_one_error_line_from_each_cli(
    tmp_path: Path, model: Path, tool: str
) -> None:
    tub = valid_tub(tmp_path / "tub")
    lines = manifest_lines(tub)
    lines[4]["deleted_indexes"] = ["x"]
    write_manifest_lines(tub, lines)
    before = tree(tmp_path)
    if tool == "mac-run":
        arguments = ["--model", str(model), "--source", f"replay:{tub}", "--bridge", "null://"]
    elif tool == "mac-train":
        arguments = ["--data", str(tub), "--arch", "rnn_lstm", "--out", str(tmp_path / "m.pt")]
    else:  # mac-sil reads no tub: recording into one that exists is refused, not appended
        arguments = ["record", "--track", "mini_monaco", "--frames", "3", "--out", str(tub)]
    named = "already exists" if tool == "mac-sil" else "deleted_indexes"
    assert_one_error(run_tool(tool, *arguments), 2, named)
    assert tree(tmp_path) == before


def _declaring_huge(path: Path, width: int = 20000, height: int = 20000) -> None:
    """Rewrite an image file's header to declare `width` x `height` (a few hundred bytes
    that OpenCV would decode into gigabytes)."""
    data = bytearray(path.read_bytes())
    if data.startswith(b"\x89PNG"):
        data[16:24] = width.to_bytes(4, "big") + height.to_bytes(4, "big")
    else:  # a baseline JPEG's start of frame: FF C0, length, precision, height, width
        frame = data.index(b"\xff\xc0")
        data[frame + 5 : frame + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("key", [IMAGE_KEY, "cam/depth_array"])
def test_a_frame_declaring_a_huge_picture_is_refused_before_decoding(
    tmp_path: Path, key: str
) -> None:
    tub = valid_tub(tmp_path / "tub")
    reader = TubReader(tub)
    record = next(iter(reader.records()))
    _declaring_huge(tub / "images" / record[key])
    read = reader.image if key == IMAGE_KEY else reader.depth
    with pytest.raises(TubError, match="declares 20000 x 20000 pixels"):
        read(record)
    second = list(reader.records())[1]
    assert reader.image(second).shape == (12, 16, 3)  # the others still read


def test_mac_run_refuses_a_tub_whose_frame_declares_a_huge_picture(
    tmp_path: Path, model: Path
) -> None:
    tub = valid_tub(tmp_path / "tub")
    first = catalog_lines(tub)[0]
    _declaring_huge(tub / "images" / first[IMAGE_KEY])
    result = run_tool(
        "mac-run", "--model", str(model), "--source", f"replay:{tub}", "--bridge", "null://"
    )
    assert_one_error(result, 2, "declares 20000 x 20000 pixels")
