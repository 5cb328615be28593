"""Mutation strategies over real seeds, and the contract every parser is held to.

Binary seeds (a ``.bag`` or ``.db3`` written by the project's own writers) get byte flips,
truncation, chunk duplication, random splices and hostile values written over the header fields
of their format. Config seeds (a valid booth.toml, scenario or settings document, as a dict) get a
value at a random path replaced by one of the wrong type, a huge number, unicode, non-finite
floats or deep nesting, keys dropped or added, and the rendered text itself mutated.

The contract (``expect_clear_error``): the parser returns, or raises the project's own error type
with a message that names the file (and the field, for a validation error); any other exception
fails the example.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import pytest
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st

DEFAULT_EXAMPLES = 500  # per parser in the default suite
RELIABILITY_EXAMPLES = 10_000  # per parser with -m reliability (issue 9: at least 10,000 inputs per parser)
COUNTS = [
    pytest.param(DEFAULT_EXAMPLES, id="default"),
    pytest.param(RELIABILITY_EXAMPLES, id="10000", marks=pytest.mark.reliability),
]
MAX_MUTATIONS = 4  # mutations applied in sequence to one seed
MAX_SPLICE_BYTES = 64
MAX_DUPLICATE_BYTES = 4096  # a duplicated chunk at most this long: inputs stay small, runs stay bounded
DEEP_NESTING = 5_000  # levels: far past what a recursive parser survives
HUGE_DIGITS = 5_000  # an integer literal past Python's 4,300-digit conversion limit
MAX_TEXT = 40
HOSTILE_UINT32 = (0, 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFF)
HOSTILE_UINT64 = (0, 0x7FFFFFFFFFFFFFFF, 0xFFFFFFFFFFFFFFFF)


# Two fixed profiles, never an example database (nothing is written to the work tree, and a run does
# not depend on what an earlier run found): the default suite replays the same inputs on every
# machine and every run, so it cannot flake; the reliability run explores new inputs each time. A
# failure prints its reproduction blob (``@reproduce_failure``) for either.
DEFAULT_PROFILE = "booth-fuzz-default"
RELIABILITY_PROFILE = "booth-fuzz-reliability"
_SUPPRESSED = [HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much]
settings.register_profile(DEFAULT_PROFILE, derandomize=True, database=None, deadline=None, print_blob=True,
                          suppress_health_check=_SUPPRESSED)
settings.register_profile(RELIABILITY_PROFILE, derandomize=False, database=None, deadline=None, print_blob=True,
                          suppress_health_check=_SUPPRESSED)


def fuzz_profile(explore: bool) -> settings:
    """The fixed profile of a fuzz run: derandomised (the default suite) unless ``explore`` (the
    reliability run)."""
    return settings.get_profile(RELIABILITY_PROFILE if explore else DEFAULT_PROFILE)


def fuzz_settings(examples: int, shrink: bool = True) -> settings:
    """Hypothesis settings for a fuzz run of ``examples`` inputs (see ``fuzz_profile``)."""
    return settings(
        fuzz_profile(explore=examples >= RELIABILITY_EXAMPLES),
        max_examples=examples,
        phases=(Phase.explicit, Phase.generate, Phase.shrink) if shrink else (Phase.generate,),
    )


# --------------------------------------------------------------------------------------------
# The contract


def expect_clear_error(call: Callable[[], object], error_type: type[Exception], names: str) -> bool:
    """Run ``call``: True when it returns, False when it raises ``error_type`` with a message that
    contains ``names``; any other exception fails the example."""
    try:
        call()
    except error_type as error:
        assert names in str(error), f"the error does not name {names!r}: {error}"
        return False
    return True


@contextmanager
def environment(**values: str) -> Iterator[None]:
    """Set environment variables for a block (hypothesis examples cannot use ``monkeypatch``)."""
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


# --------------------------------------------------------------------------------------------
# Binary mutations

REPR_CHARS = 300  # a failing example is reported by what was done to the seed, not by all its bytes


class Sample:
    """One fuzz input: its bytes, and a short account of how it was made (its repr, which is also
    what hypothesis prints for a failing example: not a dataclass, whose fields it would print)."""

    __slots__ = ("data", "made_by")

    def __init__(self, data: bytes, made_by: str) -> None:
        self.data = data
        self.made_by = made_by

    def __repr__(self) -> str:
        return f"Sample({len(self.data)} bytes, {self.made_by[:REPR_CHARS]})"



def ros1_header_fields(data: bytes) -> list[tuple[int, int]]:
    """``(offset, width)`` of every record-header length and integer field of a ROS1 bag.

    The file is ``#ROSBAG V2.0\\n`` then records: ``<u32 header_len><fields><u32 data_len><data>``,
    each field ``<u32 len>name=value``; chunk records hold more records, lz4-compressed.
    """
    offsets: list[tuple[int, int]] = []
    position = data.index(b"\n") + 1
    while position + 4 <= len(data):
        header_len = struct.unpack_from("<I", data, position)[0]
        offsets.append((position, 4))
        field = position + 4
        end = field + header_len
        while field + 4 <= end:
            field_len = struct.unpack_from("<I", data, field)[0]
            offsets.append((field, 4))
            name_end = data.index(b"=", field + 4, field + 4 + field_len)
            width = field + 4 + field_len - name_end - 1
            if width in (4, 8):  # op is one byte; conn, count, chunk_pos, index_pos, size, time are ints
                offsets.append((name_end + 1, width))
            field += 4 + field_len
        if end + 4 > len(data):
            break
        data_len = struct.unpack_from("<I", data, end)[0]
        offsets.append((end, 4))
        position = end + 4 + data_len
    return offsets


def sqlite_header_fields() -> list[tuple[int, int]]:
    """``(offset, width)`` of the SQLite file header's integer fields (https://sqlite.org/fileformat.html)."""
    return [(16, 2), (18, 1), (19, 1), (20, 1), (21, 1), (22, 1), (23, 1), (24, 4), (28, 4), (32, 4), (36, 4),
            (40, 4), (44, 4), (48, 4), (52, 4), (56, 4), (60, 4), (64, 4), (68, 4), (92, 4), (96, 4),
            (100, 1), (103, 2), (105, 2), (107, 1)]  # and the first b-tree page header after it


def _hostile_value(width: int) -> st.SearchStrategy[bytes]:
    if width == 8:
        values = st.one_of(st.sampled_from(HOSTILE_UINT64), st.integers(0, 2**64 - 1))
        return values.map(lambda v: struct.pack("<Q", v))
    if width == 4:
        return st.one_of(st.sampled_from(HOSTILE_UINT32), st.integers(0, 2**32 - 1)).map(lambda v: struct.pack("<I", v))
    return st.binary(min_size=width, max_size=width)


def _apply(data: bytearray, mutation: tuple[Any, ...]) -> bytearray:
    kind = mutation[0]
    size = len(data)
    if size == 0:
        return data
    if kind == "flip":
        _, where, bit = mutation
        data[where % size] ^= 1 << bit
    elif kind == "truncate":
        data = data[: mutation[1] % size]
    elif kind == "duplicate":
        _, start, length, to = mutation
        start %= size
        data[to % size : to % size] = data[start : start + length]
    elif kind == "splice":
        _, where, chunk = mutation
        data[where % size : where % size + len(chunk)] = chunk
    elif kind == "overwrite":
        _, where, value = mutation
        if where + len(value) <= size:
            data[where : where + len(value)] = value
    return data


def mutated_bytes(seed: bytes, header_fields: list[tuple[int, int]]) -> st.SearchStrategy[Sample]:
    """``seed`` with 1 to ``MAX_MUTATIONS`` mutations applied in turn."""
    positions = st.integers(0, len(seed) - 1)
    overwrite = st.sampled_from(header_fields).flatmap(
        lambda field: _hostile_value(field[1]).map(lambda value: ("overwrite", field[0], value)))
    mutation = st.one_of(
        st.tuples(st.just("flip"), positions, st.integers(0, 7)),
        st.tuples(st.just("truncate"), positions),
        st.tuples(st.just("duplicate"), positions, st.integers(1, MAX_DUPLICATE_BYTES), positions),
        st.tuples(st.just("splice"), positions, st.binary(min_size=1, max_size=MAX_SPLICE_BYTES)),
        overwrite,
        overwrite,  # the header fields are where parsers trust lengths and offsets: weighted up
    )

    def build(mutations: list[tuple[Any, ...]]) -> Sample:
        data = bytearray(seed)
        for one in mutations:
            data = _apply(data, one)
        return Sample(bytes(data), repr(mutations))

    return st.lists(mutation, min_size=1, max_size=MAX_MUTATIONS).map(build)


# --------------------------------------------------------------------------------------------
# Config mutations (TOML and JSON)


@dataclass(frozen=True, slots=True)
class Raw:
    """A literal written into the document as it is (e.g. a 5,000-digit integer, deep nesting)."""

    text: str


_unicode = st.text(alphabet=st.characters(exclude_categories=("Cs",)), max_size=MAX_TEXT)
_leaf = st.one_of(
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1e308, -1e308, 5e-324, float("inf"), float("-inf"), float("nan")]),
    _unicode,
    st.sampled_from(["", " ", "\u202e", "\U0001f4f7", "../../etc/passwd", "a\nb", "\\", '"']),
    st.just(Raw("9" * HUGE_DIGITS)),
    st.just(Raw("[" * DEEP_NESTING + "]" * DEEP_NESTING)),
)
hostile_values: st.SearchStrategy[Any] = st.recursive(
    _leaf,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(_unicode, inner, max_size=3)),
    max_leaves=8,
)


def _paths(document: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    found = [prefix] if prefix else []
    if isinstance(document, dict):
        for key, value in document.items():
            found += _paths(value, (*prefix, key))
    elif isinstance(document, list):
        for index, value in enumerate(document):
            found += _paths(value, (*prefix, index))
    return found


def _replace(document: Any, path: tuple[Any, ...], action: str, value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(document, dict):
        copy = dict(document)
        if not rest and action == "drop":
            copy.pop(head, None)
        elif not rest and action == "add":
            copy[f"{head}_unknown"] = value
        else:
            copy[head] = _replace(copy[head], rest, action, value)
        return copy
    copy_list = list(document)
    if not rest and action == "drop":
        del copy_list[head]
    elif not rest and action == "add":
        copy_list.append(value)
    else:
        copy_list[head] = _replace(copy_list[head], rest, action, value)
    return copy_list


def mutated_documents(seed: dict[str, Any]) -> st.SearchStrategy[dict[str, Any]]:
    """``seed`` with 1 to 3 edits: a value replaced by a hostile one, a key dropped or an unknown key added."""
    paths = _paths(seed)
    edit = st.tuples(st.sampled_from(paths), st.sampled_from(["replace", "replace", "drop", "add"]), hostile_values)

    def build(edits: list[tuple[tuple[Any, ...], str, Any]]) -> dict[str, Any]:
        document: Any = seed
        for path, action, value in edits:
            try:
                document = _replace(document, path, action, value)
            except (KeyError, IndexError, TypeError):
                continue  # an earlier edit removed or replaced this path
        return document

    return st.lists(edit, min_size=1, max_size=3).map(build)


def _toml_key(key: str) -> str:
    return json.dumps(key, ensure_ascii=False)


def toml_value(value: Any) -> str:
    """``value`` as a TOML inline value (tables inline, so any nesting is one line)."""
    if isinstance(value, Raw):
        return value.text
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return {"inf": "inf", "-inf": "-inf", "nan": "nan"}.get(repr(value), repr(value))
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(item) for item in value) + "]"
    return "{" + ", ".join(f"{_toml_key(str(k))} = {toml_value(v)}" for k, v in value.items()) + "}"


def to_toml(document: Any) -> str:
    """A document as TOML: one ``key = inline value`` line per top-level key."""
    if not isinstance(document, dict):
        return f"value = {toml_value(document)}\n"
    return "".join(f"{_toml_key(str(key))} = {toml_value(value)}\n" for key, value in document.items())


def _json_value(value: Any) -> str:
    if isinstance(value, Raw):
        return value.text
    if isinstance(value, list):
        return "[" + ", ".join(_json_value(item) for item in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))}: {_json_value(v)}" for k, v in value.items()) + "}"
    return json.dumps(value)  # NaN and Infinity as Python's json writes them


def to_json(document: Any) -> str:
    return _json_value(document)


def config_texts(seed: dict[str, Any], render: Callable[[Any], str]) -> st.SearchStrategy[Sample]:
    """Rendered documents: structurally mutated ones, or the valid text with its bytes mutated."""
    text = render(seed).encode("utf-8")

    def rendered(document: Any) -> Sample:
        data = render(document).encode("utf-8")
        return Sample(data, data.decode("utf-8")[:REPR_CHARS])

    return st.one_of(mutated_documents(seed).map(rendered), mutated_bytes(text, [(0, 1)]))
