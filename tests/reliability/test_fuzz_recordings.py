"""Fuzzing the pyrealsense2-backed recording reader (issue 9, 2d) through the isolation layer.

librealsense can crash the process, or spin forever, on a damaged file, which is why the service
reads recordings in worker processes (``cameras.isolation.map_isolated``). Mutated ``.bag`` and
``.db3`` files (hypothesis strategies over valid seeds written by the project's own writers) are
read in batches (one capture's 12 files; 100 in the 10,000 run), each with an intact control:
every file must come back as a Recording, a RecordingError naming it, or a WorkerCrashedError
naming it (crashed or stuck twice), and the control must always be read: a bad file costs its own
read, never its neighbours' nor the pool. The default suite reads ``DEFAULT_RECORDINGS`` files per
format, ``-m reliability`` 10,000 per format.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given

from cameras import playback
from cameras.bag_writer import write_bag
from cameras.db3_writer import write_db3
from cameras.errors import RecordingError
from cameras.isolation import IsolatedPool, WorkerCrashedError, map_isolated
from cameras.recording import Recording
from tests.conftest import make_recording
from tests.reliability.fuzzing import (
    RELIABILITY_EXAMPLES,
    Sample,
    fuzz_settings,
    mutated_bytes,
    ros1_header_fields,
    sqlite_header_fields,
)

DEFAULT_RECORDINGS = 60  # per format in the default suite
BATCH = 12  # mutated files per map_isolated call: what one capture of a 12-camera booth reads
BATCHES_MAX = 100  # larger runs read larger batches (as `booth calibrate` does): fewer pools to spawn
WORKERS = 2
# librealsense opens an intact small file in about 0.1 s; in these tests a worker stuck opening one
# for this long is ended (the service's own limit, playback.LOAD_TIMEOUT_S, is longer)
FUZZ_LOAD_TIMEOUT_S = 5.0
SERIAL = "213622070101"
COUNTS = [
    pytest.param(DEFAULT_RECORDINGS, id="default"),
    pytest.param(RELIABILITY_EXAMPLES, id="10000", marks=[pytest.mark.reliability, pytest.mark.timeout(4 * 3600)]),
]


def read_in_worker(path: Path) -> Recording | RecordingError:
    """``read_recording`` as the service's workers run it, with the shorter open limit of these tests."""
    playback.LOAD_TIMEOUT_S = FUZZ_LOAD_TIMEOUT_S  # this runs in the spawned worker: the caller is untouched
    try:
        return playback.read_recording(path)
    except RecordingError as error:
        return error


def _samples(seed: bytes, fields: list[tuple[int, int]], count: int) -> list[Sample]:
    """``count`` mutated files drawn by hypothesis (generation only: reading happens in batches)."""
    samples: list[Sample] = []

    @fuzz_settings(count, shrink=False)
    @given(sample=mutated_bytes(seed, fields))
    def collect(sample: Sample) -> None:
        samples.append(sample)

    collect()
    return samples


@pytest.mark.parametrize("suffix", [".bag", ".db3"])
@pytest.mark.parametrize("count", COUNTS)
def test_damaged_recordings_are_clear_errors_and_never_cost_their_neighbours(
    tmp_path: Path, suffix: str, count: int
) -> None:
    recording = make_recording(np.random.default_rng(9), frames=2, depth_size=(16, 12), color_size=(16, 12))
    control = tmp_path / f"{SERIAL}{suffix}"
    (write_bag if suffix == ".bag" else write_db3)(control, recording)
    seed = control.read_bytes()
    fields = ros1_header_fields(seed) if suffix == ".bag" else sqlite_header_fields()
    samples = _samples(seed, fields, count)
    outcomes: Counter[str] = Counter()

    batch = max(BATCH, len(samples) // BATCHES_MAX)
    for start in range(0, len(samples), batch):
        folder = tmp_path / f"batch{start:05d}"
        folder.mkdir()
        paths = []
        for index, sample in enumerate(samples[start : start + batch]):
            path = folder / f"{start + index:05d}{suffix}"
            path.write_bytes(sample.data)
            paths.append(path)
        results = map_isolated(read_in_worker, [(path,) for path in [*paths, control]], WORKERS)

        assert isinstance(results[-1], Recording), f"the intact control next to {folder} was not read: {results[-1]}"
        for path, sample, result in zip(paths, samples[start : start + batch], results, strict=False):
            if isinstance(result, Recording):
                outcomes["read"] += 1
            elif isinstance(result, RecordingError | WorkerCrashedError):
                assert str(path) in str(result), (sample, result)
                outcomes[type(result).__name__] += 1
            else:
                raise AssertionError(f"{path} ({sample!r}): {type(result).__name__}: {result}")
        for path in paths:
            path.unlink()  # 10,000 files: keep the disk use of one batch

    print(f"\n{suffix}: {dict(outcomes)}")
    assert sum(outcomes.values()) == len(samples) and outcomes["read"] and outcomes["RecordingError"], outcomes


def _spinning_db3(intact: bytes) -> bytes:
    """A .db3 that sqlite reads but librealsense spins on forever when opening it (found by this fuzzer:
    one flipped bit in the second ``sensor_0/option/Frames_Queue_Size`` topic name)."""
    name = b"sensor_0/option/Frames_Queue_Size"
    second = intact.index(name, intact.index(name) + 1)
    damaged = bytearray(intact)
    damaged[second + len(b"sensor_0/optio")] = ord(".")
    return bytes(damaged)


def _map_isolated(tasks: list[tuple[Path]]) -> list[object]:
    return map_isolated(read_in_worker, tasks, WORKERS)


def _isolated_pool(tasks: list[tuple[Path]]) -> list[object]:
    pool = IsolatedPool(WORKERS)  # the playback backend's: workers kept across captures
    try:
        results = dict(pool.run(read_in_worker, tasks))
        return [results[index] for index in range(len(tasks))]
    finally:
        pool.shutdown()


@pytest.mark.parametrize("run", [  # the pool underneath in the reliability run only: the default run's time
    pytest.param(_map_isolated, id="map_isolated"),
    pytest.param(_isolated_pool, id="IsolatedPool", marks=pytest.mark.reliability),
])
def test_files_librealsense_spins_on_are_reported_and_their_neighbours_are_read(tmp_path: Path, run: Any) -> None:
    """Two stuck files in one batch: each is named, and every intact neighbour is still read (a
    broken pool's tasks are retried alone, so the neighbours are never blamed for the crash)."""
    recording = make_recording(np.random.default_rng(9), frames=2, depth_size=(16, 12), color_size=(16, 12))
    control = tmp_path / f"{SERIAL}.db3"
    write_db3(control, recording)
    spinning = [tmp_path / f"spinning{k}" / f"{SERIAL}.db3" for k in (1, 2)]
    for path in spinning:
        path.parent.mkdir()
        path.write_bytes(_spinning_db3(control.read_bytes()))

    results = run([(spinning[0],), (spinning[1],), *[(control,)] * 4])

    for path, result in zip(spinning, results, strict=False):
        assert isinstance(result, WorkerCrashedError) and str(path) in str(result), result
    assert all(isinstance(result, Recording) for result in results[2:]), results


def test_a_bag_whose_extrinsics_connection_is_damaged_is_a_clear_error(tmp_path: Path) -> None:
    """Found by this fuzzer: librealsense opens it, then raises RuntimeError ("Requested extrinsics
    are not available!") when asked for the depth-to-colour extrinsic."""
    intact = tmp_path / f"{SERIAL}.bag"
    write_bag(intact, make_recording(np.random.default_rng(9), frames=2, depth_size=(16, 12), color_size=(16, 12)))
    seed = bytearray(intact.read_bytes())
    topic = seed.index(b"topic=/device_0/sensor_1/Color_0/tf/0")
    conn = seed.rindex(b"conn=", 0, topic) + len(b"conn=")
    seed[conn : conn + 4] = (0x00EB5B43).to_bytes(4, "little")  # a connection id no record has
    damaged = tmp_path / "damaged" / f"{SERIAL}.bag"
    damaged.parent.mkdir()
    damaged.write_bytes(bytes(seed))

    with pytest.raises(RecordingError, match="extrinsics are not available") as raised:
        playback.read_recording(damaged)
    assert str(damaged) in str(raised.value)
