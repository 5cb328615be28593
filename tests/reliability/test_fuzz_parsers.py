"""Fuzzing the pure-Python parsers (issue 9, 2d): booth.toml, the recording containers' headers and
frame counts (.bag ROS1, .db3 sqlite), the recording-set opener with ground_truth.json, scenario
files (TOML and JSON) and the service settings file.

Each parser gets ``DEFAULT_EXAMPLES`` mutated inputs in the default suite and ``RELIABILITY_EXAMPLES``
(10,000) with ``-m reliability``. Every input either parses or raises the layer's own error with a
message naming the file (and, for a validation error, the field); any other exception, a hang or a
crash fails. The pyrealsense2-backed reader is fuzzed in ``test_fuzz_recordings.py``.
"""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from cameras.bag_writer import write_bag
from cameras.booth_config import UNION_MEMBERS, BoothConfig, booth_config_to_toml, load_booth_config
from cameras.container import container_facts
from cameras.db3_writer import write_db3
from cameras.errors import BoothConfigError, CameraError, RecordingError, ScenarioError
from cameras.recording_set import GROUND_TRUTH_FILE, load_ground_truth, open_recording_set
from cameras.virtual_booth.scenario import SCENARIO_DIR, load_scenario
from service.settings import SETTINGS_FILE_ENV, SettingsError, load_settings
from tests.conftest import make_recording
from tests.reliability.fuzzing import (
    COUNTS,
    DEEP_NESTING,
    HUGE_DIGITS,
    Sample,
    config_texts,
    environment,
    expect_clear_error,
    fuzz_settings,
    mutated_bytes,
    ros1_header_fields,
    sqlite_header_fields,
    to_json,
    to_toml,
)

ROWS = [[f"2136220701{c}" for c in range(1, 5)], [f"2136220702{c}" for c in range(1, 5)],
        [f"2136220703{c}" for c in range(1, 5)]]
BOOTH = BoothConfig(rows=tuple(tuple(row) for row in ROWS), reference=ROWS[0][0], depth_scale={ROWS[0][1]: 0.995},
                    segmentation={"hue_min": 35.0}, capture={"frames": 4})
GROUND_TRUTH = {"reference_camera": ROWS[0][0],
                "T_reference_from_camera": {ROWS[0][0]: np.eye(4).tolist(), ROWS[1][2]: np.eye(4).tolist()},
                "scenario": "quick"}
SETTINGS_SEED: dict[str, Any] = {
    "data_dir": "/var/lib/booth", "host": "127.0.0.1", "port": 8000, "allowed_hosts": ["booth.local"],
    "max_body_bytes": 65536, "workers": 2, "auto_publish": True, "gate_margin_mm": 1.0,
    "nightly_cron": "0 3 * * *", "nightly_height": 1, "drift_threshold_mm": 5.0,
    "admin_token": "booth_" + "x" * 40,
}
SMALL_IMAGES = {"frames": 2, "depth_size": (16, 12), "color_size": (16, 12)}  # small seeds fuzz fastest


def booth_seed() -> dict[str, Any]:
    return tomllib.loads(booth_config_to_toml(BOOTH))


def _refused_by_validation(error: Exception) -> bool:
    return isinstance(error.__cause__, ValidationError)


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """A valid small .bag and .db3, written by the project's own writers: the binary seeds."""
    folder = tmp_path_factory.mktemp("seeds")
    recording = make_recording(np.random.default_rng(9), **SMALL_IMAGES)
    write_bag(folder / "seed.bag", recording)
    write_db3(folder / "seed.db3", recording)
    return {suffix: (folder / f"seed{suffix}").read_bytes() for suffix in (".bag", ".db3")}


# --------------------------------------------------------------------------------------------
# booth.toml


@pytest.mark.parametrize("examples", COUNTS)
def test_booth_toml_parses_or_names_the_file_and_the_field(tmp_path: Path, examples: int) -> None:
    path = tmp_path / "booth.toml"
    counts = {"parsed": 0, "refused": 0}

    @fuzz_settings(examples)
    @given(text=config_texts(booth_seed(), to_toml))
    def run(text: Sample) -> None:
        path.write_bytes(text.data)
        try:
            load_booth_config(path)
        except BoothConfigError as error:
            message = str(error)
            assert message.startswith(f"{path}: "), message
            if _refused_by_validation(error):
                detail = error.__cause__.errors()[0]  # type: ignore[union-attr]
                keys = [str(part) for part in detail["loc"] if part not in UNION_MEMBERS]  # a member tag is no key
                assert ".".join(keys) in message, message
            counts["refused"] += 1
            return
        counts["parsed"] += 1

    run()
    assert counts["parsed"] and counts["refused"], counts  # the mutations reach both sides


@pytest.mark.parametrize(("text", "says"), [
    ("reference = " + "9" * HUGE_DIGITS, "not valid TOML"),
    # hypothesis 6.177.1's @reproduce_failure(b'AEEAAUEZQQBBAgAA'): a union-typed key given a table was
    # refused as "Input should be a valid number", though a list of numbers is as good
    ('rows = [{cameras = ["a"]}]\nsegmentation = {hue_min = {}}',
     "segmentation.hue_min: must be a number or a list of numbers$"),
    ('rows = [{cameras = ["a"]}]\nsegmentation = {hue_min = [1.0, "x"]}',
     "segmentation.hue_min.1: Input should be a valid"),
    ("rows = " + "[" * DEEP_NESTING + "]" * DEEP_NESTING, "nested too deeply"),
    ("rows = [{cameras = [\"a\"]}]\ncube = {edge_m = nan}", "cube.edge_m"),
])
def test_booth_toml_hostile_values_are_clear_errors(tmp_path: Path, text: str, says: str) -> None:
    path = tmp_path / "booth.toml"
    path.write_text(text, encoding="utf-8")

    with pytest.raises(BoothConfigError, match=says) as raised:
        load_booth_config(path)
    assert str(path) in str(raised.value)


def test_booth_toml_that_is_a_folder_is_a_clear_error(tmp_path: Path) -> None:
    (tmp_path / "booth.toml").mkdir()

    with pytest.raises(BoothConfigError, match="cannot be read"):
        load_booth_config(tmp_path / "booth.toml")


# --------------------------------------------------------------------------------------------
# Recording containers


@pytest.mark.parametrize("suffix", [".bag", ".db3"])
@pytest.mark.parametrize("examples", COUNTS)
def test_container_facts_are_read_or_the_file_is_named(tmp_path: Path, seeds: dict[str, bytes], suffix: str,
                                                        examples: int) -> None:
    seed = seeds[suffix]
    fields = ros1_header_fields(seed) if suffix == ".bag" else sqlite_header_fields()
    path = tmp_path / f"213622070101{suffix}"
    counts = {"parsed": 0, "refused": 0}

    @fuzz_settings(examples)
    @given(data=mutated_bytes(seed, fields))
    def run(data: Sample) -> None:
        path.write_bytes(data.data)
        parsed = expect_clear_error(lambda: container_facts(path), RecordingError, str(path))
        counts["parsed" if parsed else "refused"] += 1

    run()
    assert counts["parsed"] and counts["refused"], counts


@pytest.mark.parametrize("suffix", [".bag", ".db3"])
def test_the_header_fields_found_are_the_formats_own(seeds: dict[str, bytes], suffix: str) -> None:
    """The overwrite mutation lands on lengths and integer fields, not on arbitrary bytes."""
    seed = seeds[suffix]
    if suffix == ".bag":
        fields = ros1_header_fields(seed)
        header_len = int.from_bytes(seed[13:17], "little")
        assert (13, 4) in fields and (17, 4) in fields and (13 + 4 + header_len, 4) in fields
        assert len(fields) > 20  # the bag header, chunks, connections, index records
    else:
        assert seed[:16] == b"SQLite format 3\x00"
        assert int.from_bytes(seed[16:18], "big") in (1, *(2**k for k in range(9, 17)))


# --------------------------------------------------------------------------------------------
# The recording-set opener and ground_truth.json

NAMES = st.sampled_from([*ROWS[0], ROWS[2][3], "999999999999", "", ".hidden", "h01-c1", "\U0001f4f7", "a" * 200])
POSITIONS = st.sampled_from(["h01-c1", "h01-c2", "h02-c1", ".staging", "notes", "\u00e9t\u00e9", "h99-c99"])
SUFFIXES = st.sampled_from([".bag", ".db3", ".txt", ".bag.part", ""])
LAYOUTS = st.lists(st.tuples(POSITIONS, NAMES, SUFFIXES, st.booleans()), max_size=8)


@pytest.mark.parametrize("examples", COUNTS)
def test_recording_sets_open_or_name_the_folder_or_file(tmp_path: Path, examples: int) -> None:
    counts = {"parsed": 0, "refused": 0}

    @fuzz_settings(examples)
    @given(booth=config_texts(booth_seed(), to_toml), truth=config_texts(GROUND_TRUTH, to_json), layout=LAYOUTS)
    def run(booth: Sample, truth: Sample, layout: list[tuple[str, str, str, bool]]) -> None:
        root = tmp_path / "set"
        shutil.rmtree(root, ignore_errors=True)
        root.mkdir()
        (root / "booth.toml").write_bytes(booth.data)
        (root / GROUND_TRUTH_FILE).write_bytes(truth.data)
        for position, name, suffix, as_folder in layout:
            target = root / position / f"{name}{suffix}"
            (root / position).mkdir(exist_ok=True)
            if target.exists():
                continue
            if as_folder:  # a folder named like a recording
                target.mkdir()
            else:
                target.write_bytes(b"")
        opened = expect_clear_error(lambda: open_recording_set(root), CameraError, str(root))
        expect_clear_error(lambda: load_ground_truth(root), RecordingError, str(root / GROUND_TRUTH_FILE))
        counts["parsed" if opened else "refused"] += 1

    run()
    assert counts["parsed"] and counts["refused"], counts


@pytest.mark.parametrize("text", [
    b"\xff\xfe{}",  # not UTF-8
    b'{"reference_camera": "a", "T_reference_from_camera": {"a": ' + b"9" * HUGE_DIGITS + b"}}",
    b"[" * DEEP_NESTING + b"]" * DEEP_NESTING,
    b'{"reference_camera": "a", "T_reference_from_camera": {"a": [["x", 0, 0, 0]]}}',
    b'{"reference_camera": "a", "T_reference_from_camera": {"a": [[0, 0], [0, 0, 0]]}}',
])
def test_hostile_ground_truth_is_a_clear_error(tmp_path: Path, text: bytes) -> None:
    (tmp_path / GROUND_TRUTH_FILE).write_bytes(text)

    with pytest.raises(RecordingError, match="malformed") as raised:
        load_ground_truth(tmp_path)
    assert GROUND_TRUTH_FILE in str(raised.value)


# --------------------------------------------------------------------------------------------
# Virtual-booth scenario files


def _scenario_seed(name: str) -> dict[str, Any]:
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text(encoding="utf-8"))


@pytest.mark.parametrize(("seed", "suffix"), [("standard", ".toml"), ("quick", ".json")])
@pytest.mark.parametrize("examples", COUNTS)
def test_scenario_files_load_or_name_the_file_and_the_field(tmp_path: Path, seed: str, suffix: str,
                                                            examples: int) -> None:
    path = tmp_path / f"fuzzed{suffix}"
    counts = {"parsed": 0, "refused": 0}

    @fuzz_settings(examples)
    @given(text=config_texts(_scenario_seed(seed), to_toml if suffix == ".toml" else to_json))
    def run(text: Sample) -> None:
        path.write_bytes(text.data)
        try:
            load_scenario(path)
        except ScenarioError as error:
            message = str(error)
            assert path.name in message, message
            if _refused_by_validation(error):
                assert "field '" in message, message
            counts["refused"] += 1
            return
        counts["parsed"] += 1

    run()
    assert counts["parsed"] and counts["refused"], counts


@pytest.mark.parametrize(("suffix", "text"), [
    (".json", '{"base": "standard", "rows": ' + "9" * HUGE_DIGITS + "}"),
    (".toml", "rows = " + "9" * HUGE_DIGITS),
    (".json", "[" * DEEP_NESTING + "]" * DEEP_NESTING),
    (".toml", "rows = " + "[" * DEEP_NESTING + "]" * DEEP_NESTING),
])
def test_hostile_scenario_files_are_clear_errors(tmp_path: Path, suffix: str, text: str) -> None:
    path = tmp_path / f"hostile{suffix}"
    path.write_text(text, encoding="utf-8")

    with pytest.raises(ScenarioError, match=f"scenario {path.name}: cannot read"):
        load_scenario(path)


# --------------------------------------------------------------------------------------------
# The service settings file


@pytest.mark.parametrize("examples", COUNTS)
def test_settings_files_load_or_name_the_file(tmp_path: Path, examples: int) -> None:
    path = tmp_path / "service.toml"
    counts = {"parsed": 0, "refused": 0}

    @fuzz_settings(examples)
    @given(text=config_texts(SETTINGS_SEED, to_toml))
    def run(text: Sample) -> None:
        path.write_bytes(text.data)
        with environment(**{SETTINGS_FILE_ENV: str(path)}):
            parsed = expect_clear_error(load_settings, SettingsError, str(path))
        counts["parsed" if parsed else "refused"] += 1

    run()
    assert counts["parsed"] and counts["refused"], counts


@pytest.mark.parametrize(("text", "says"), [
    (b"port = ", "not valid TOML"),
    (b"\xff\xfe", "not valid TOML"),
    (b"port = " + b"9" * HUGE_DIGITS, "4300 digits"),
    (b"allowed_hosts = " + b"[" * DEEP_NESTING + b"]" * DEEP_NESTING, "nested too deeply"),
    (b'port = "x"', "setting port"),
])
def test_a_broken_settings_file_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, text: bytes,
                                                 says: str) -> None:
    path = tmp_path / "service.toml"
    path.write_bytes(text)
    monkeypatch.setenv(SETTINGS_FILE_ENV, str(path))

    with pytest.raises(SettingsError, match=says) as raised:
        load_settings()
    assert str(path) in str(raised.value)


def test_ground_truth_with_huge_entries_is_refused_as_not_a_rotation(tmp_path: Path) -> None:
    huge = np.full((4, 4), 1e300).tolist()
    (tmp_path / GROUND_TRUTH_FILE).write_text(
        json.dumps({"reference_camera": "a", "T_reference_from_camera": {"a": huge}}), encoding="utf-8")

    with pytest.raises(RecordingError, match="not a rotation"):  # with warnings as errors: no overflow warning either
        load_ground_truth(tmp_path)


LZ4_FRAME_MAGIC = b"\x04\x22\x4d\x18"


@pytest.mark.parametrize(("suffix", "damage"), [
    (".db3", (b"CREATE INDEX", b"\x80REATE INDEX")),  # sqlite3: UnicodeDecodeError reading the schema
    (".bag", (LZ4_FRAME_MAGIC, b"\x00" * 4)),  # lz4: RuntimeError
], ids=["db3-schema-not-utf8", "bag-chunk-not-lz4"])
def test_damage_the_fuzzer_found_is_a_clear_error(tmp_path: Path, seeds: dict[str, bytes], suffix: str,
                                                  damage: tuple[bytes, bytes]) -> None:
    """Found by the fuzzer: sqlite3 and lz4 raise their own exception types, not DatabaseError or ReaderError."""
    assert damage[0] in seeds[suffix]
    path = tmp_path / f"213622070101{suffix}"
    path.write_bytes(seeds[suffix].replace(*damage, 1))

    with pytest.raises(RecordingError, match="cannot be opened as a ROS") as raised:
        container_facts(path)
    assert str(path) in str(raised.value)
