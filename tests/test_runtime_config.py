"""car.toml and its flags: one table of fields, unknown keys refused, every field a flag,
errors that name the file and field (or the flag)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from mac_runtime.cli import build_parser
from mac_runtime.config import FIELDS, SECTIONS, CarConfig, build_config
from mac_runtime.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "car.toml"


def flags(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


def test_every_dataclass_field_has_a_toml_key_and_a_flag() -> None:
    declared = {(spec.section, spec.key) for spec in FIELDS}
    for section, cls in SECTIONS.items():
        for field in dataclasses.fields(cls):
            assert (section, field.name) in declared, f"[{section}].{field.name} has no flag"
    assert {field.name for field in dataclasses.fields(CarConfig)} == set(SECTIONS)
    flag_names = [spec.flag_name for spec in FIELDS]
    assert len(set(flag_names)) == len(flag_names)
    help_text = build_parser().format_help()
    for name in flag_names:
        assert name in help_text


def test_the_example_names_every_field_and_loads() -> None:
    text = EXAMPLE.read_text()
    for spec in FIELDS:
        assert f"\n{spec.key} =" in text, f"examples/car.toml lacks [{spec.section}].{spec.key}"
        assert spec.flag_name in text
    config = build_config(EXAMPLE, None)
    assert config.loop.rate_hz == 20.0 and config.loop.start_policy == "neutral"
    assert config.source.url == "camera:0" and config.bridge.url == "null://"
    # relative paths in car.toml are relative to its folder
    assert Path(config.model.path) == EXAMPLE.parent / "pilot.onnx"
    assert Path(config.telemetry.dir) == EXAMPLE.parent / "telemetry"


def test_flags_override_the_file(tmp_path: Path) -> None:
    config = build_config(
        EXAMPLE,
        flags(
            "--model",
            "m.onnx",
            "--latency-ms",
            "25",
            "--throttle-max",
            "0.3",
            "--providers",
            "CUDAExecutionProvider,CPUExecutionProvider",
            "--cpu-affinity",
            "1,2",
            "--resize",
            "--start-policy",
            "pad",
            "--telemetry",
            "",
        ),
    )
    assert config.model.path == "m.onnx"  # flags: relative to the current folder
    assert config.loop.latency_ms == 25.0 and config.safety.throttle_max == 0.3
    assert config.model.providers == ("CUDAExecutionProvider", "CPUExecutionProvider")
    assert config.loop.cpu_affinity == (1, 2) and config.model.resize
    assert config.loop.start_policy == "pad" and config.telemetry.dir == ""
    assert config.loop.stale_ms == 200.0  # untouched: the file's value


def test_flags_alone_are_enough() -> None:
    config = build_config(None, flags("--model", "m.onnx", "--source", "replay:tub"))
    assert config.bridge.url == "null://" and config.safety.throttle_max == 0.5


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "car.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        ("[looop]\nrate_hz = 20\n", ["car.toml", "'looop'"]),
        ("[loop]\nrate = 20\n", ["car.toml: [loop]", "'rate'", "rate_hz"]),
        ("[loop]\nrate_hz = '20'\n", ["[loop].rate_hz", "a number"]),
        ("[loop]\nlatency_ms = 60.0\n", ["[loop].latency_ms", "below the tick period"]),
        ("[safety]\nthrottle_min = 0.2\n", ["[safety].throttle_min", "[-1, 0]"]),
        ("[model]\nthreads = 0\n", ["[model].threads", "at least 1"]),
        ("[loop]\ncpu_affinity = [true]\n", ["[loop].cpu_affinity", "integers"]),
        ("[telemetry]\nframes = 1\n", ["[telemetry].frames", "true or false"]),
        ("loop = 3\n", ["[loop]", "table"]),
    ],
)
def test_bad_files_name_the_field(tmp_path: Path, text: str, fragments: list[str]) -> None:
    base = "[source]\nurl = 'camera:0'\n"
    if "[model]" not in text:
        base += "[model]\npath = 'm.onnx'\n"
    path = write(tmp_path, text + base)
    with pytest.raises(UserError) as error:
        build_config(path, None)
    message = str(error.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


def test_a_bad_flag_is_named_not_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, "[model]\npath = 'm.onnx'\n[source]\nurl = 'camera:0'\n")
    with pytest.raises(UserError, match="^--latency-ms: "):
        build_config(path, flags("--latency-ms", "70"))
    with pytest.raises(UserError, match="^--threads: 'two' is not an integer"):
        build_config(path, flags("--threads", "two"))


def test_contract_overrides_inline_and_from_a_file(tmp_path: Path) -> None:
    inline = build_config(
        None, flags("--model", "m.onnx", "--source", "x:", "--contract", '{"input": {"width": 8}}')
    )
    assert inline.contract_overrides() == {"input": {"width": 8}}
    document = tmp_path / "contract.json"
    document.write_text('{"mode": "window"}')
    path = write(
        tmp_path,
        "[model]\npath = 'm.onnx'\ncontract = 'contract.json'\n[source]\nurl = 'camera:0'\n",
    )
    assert build_config(path, None).contract_overrides() == {"mode": "window"}
    with pytest.raises(UserError, match="not valid JSON"):
        build_config(None, flags("--model", "m", "--source", "x:", "--contract", "{nope"))
