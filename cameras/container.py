"""Facts read from a recording's container (ROS1 bag or ROS2 sqlite) rather than through the SDK,
and the lead frames our writers put before a burst.

librealsense exposes neither the file-format version nor how many frames each stream holds; the
reader needs the counts to prove a playback delivered every frame.

``rs.pipeline`` playback (what users' scripts and the RealSense Viewer use) drops up to three
leading framesets of a file, so a recording of a short burst could give it none. Our writers
therefore put copies of each stream's first frame before it, one frame period apart, until the
file holds ``MIN_PIPELINE_FRAMES`` per stream, and record how many in the ``/booth/lead_frames``
topic (librealsense ignores topics it does not know); the reader drops that many from the start
of every stream, so it returns exactly the burst. Files without the topic (older ones, the
SDK's own) have none.

The ``.db3`` facts are read with sqlite3, not rosbags' ROS2 reader: that one builds its SQLite
URI from the raw path, so a recording in a folder whose name holds ``?`` or ``#`` cannot be
opened (rosbags 0.11).
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

from rosbags.rosbag1 import Reader, ReaderError

from cameras.errors import RecordingError
from cameras.recording import StreamFrames

CDR_HEADER_BYTES = 4  # ROS2 CDR encapsulation header before the payload
CDR_LITTLE_ENDIAN = b"\x00\x01\x00\x00"
FILE_VERSION_TOPIC = "/file_version"
LEAD_FRAMES_TOPIC = "/booth/lead_frames"  # std_msgs/UInt32: how many lead frames start each stream
MIN_PIPELINE_FRAMES = 4  # rs.pipeline playback dropped up to 2 leading framesets in our trials (issue: 1-3)
# What rosbags raises on a damaged bag besides ReaderError (found by tests/reliability): undecodable
# header strings, lz4 frames it cannot decompress, and its own asserts on index record sizes
BAG_READ_ERRORS = (ReaderError, OSError, struct.error, UnicodeDecodeError, RuntimeError, AssertionError, KeyError,
                   ValueError)
# /device_0/sensor_0/Depth_0/image/data (bag) and .../image/data/compressedDepth (db3)
IMAGE_TOPIC = re.compile(r"/device_\d+/sensor_\d+/(?P<stream>[A-Za-z]+_\d+)/(image/data|imu/data)(/.*)?")


def _stream_counts(topic_counts: dict[str, int]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for topic, count in topic_counts.items():
        match = IMAGE_TOPIC.fullmatch(topic)
        if match:
            counts[match["stream"]] = counts.get(match["stream"], 0) + count
    return counts


def _read_bag(path: Path) -> ContainerFacts:
    try:
        with Reader(path) as bag:
            topic_counts: dict[str, int] = {}
            for connection in bag.connections:
                topic_counts[connection.topic] = topic_counts.get(connection.topic, 0) + connection.msgcount
            wanted = [c for c in bag.connections if c.topic in (FILE_VERSION_TOPIC, LEAD_FRAMES_TOPIC)]
            values: dict[str, int] = {}
            for connection, _, raw in bag.messages(connections=wanted):
                values.setdefault(connection.topic, int(struct.unpack("<I", raw[:4])[0]))
    except BAG_READ_ERRORS as error:
        raise RecordingError(f"{path}: cannot be opened as a ROS1 bag: {error!r}") from error
    return ContainerFacts(values.get(FILE_VERSION_TOPIC), _stream_counts(topic_counts),
                          values.get(LEAD_FRAMES_TOPIC, 0))


def _read_db3(path: Path) -> ContainerFacts:
    try:
        # as_uri() percent-encodes the name: a "?" or "#" in it must not end the path part of the URI
        uri = f"{Path(path).resolve().as_uri()}?mode=ro"
        with contextlib.closing(sqlite3.connect(uri, uri=True)) as database:
            rows = database.execute(
                "SELECT t.name, COUNT(m.id) FROM topics t LEFT JOIN messages m ON m.topic_id = t.id GROUP BY t.name"
            ).fetchall()
            version_row, lead_row = (database.execute(
                "SELECT m.data FROM messages m JOIN topics t ON m.topic_id = t.id WHERE t.name = ? LIMIT 1",
                (topic,),
            ).fetchone() for topic in (FILE_VERSION_TOPIC, LEAD_FRAMES_TOPIC))
    except (sqlite3.DatabaseError, UnicodeDecodeError) as error:  # damaged text (the schema, a name)
        raise RecordingError(f"{path}: cannot be opened as a ROS2 sqlite recording: {error}") from error
    if not all(isinstance(name, str) and isinstance(count, int) for name, count in rows):
        raise RecordingError(f"{path}: cannot be opened as a ROS2 sqlite recording: its topics table is damaged")
    return ContainerFacts(_cdr_uint32(path, version_row, FILE_VERSION_TOPIC), _stream_counts(dict(rows)),
                          _cdr_uint32(path, lead_row, LEAD_FRAMES_TOPIC) or 0)


def _cdr_uint32(path: Path, row: tuple[object, ...] | None, topic: str) -> int | None:
    if row is None:
        return None
    payload = row[0]
    if not isinstance(payload, bytes) or len(payload) < CDR_HEADER_BYTES + 4:
        raise RecordingError(f"{path}: cannot be opened as a ROS2 sqlite recording: {topic} damaged")
    return int(struct.unpack_from("<I", payload, CDR_HEADER_BYTES)[0])


def cdr_uint32(value: int) -> bytes:
    """A std_msgs/UInt32 as ROS2 stores it: the CDR little-endian header, then the value."""
    return CDR_LITTLE_ENDIAN + struct.pack("<I", value)


@dataclass(frozen=True, slots=True)
class ContainerFacts:
    """``file_version`` (None when absent), ``frame_counts`` per stream (``"Depth_0"``: 3, ...,
    lead frames included) and ``lead_frames``: how many frames before the burst start each stream."""

    file_version: int | None
    frame_counts: dict[str, int]
    lead_frames: int = 0


def lead_frames_for(burst_frames: int) -> int:
    """How many lead frames a writer puts before a burst of ``burst_frames`` frames."""
    return max(0, MIN_PIPELINE_FRAMES - burst_frames)


def with_lead_frames(frames: StreamFrames, lead_frames: int) -> StreamFrames:
    """``frames`` after ``lead_frames`` copies of its first frame, each one frame period (``fps``)
    earlier than the next, with frame numbers counting up to the first one's (never below 0)."""
    if lead_frames == 0 or not frames.images:
        return frames
    period_ms = 1000.0 / frames.fps
    first_ms, first_number = frames.timestamps_ms[0], frames.frame_numbers[0]
    steps = range(lead_frames, 0, -1)
    return dataclasses.replace(
        frames,
        images=(frames.images[0],) * lead_frames + tuple(frames.images),
        timestamps_ms=tuple(first_ms - step * period_ms for step in steps) + tuple(frames.timestamps_ms),
        frame_numbers=tuple(max(0, first_number - step) for step in steps) + tuple(frames.frame_numbers),
    )


def container_facts(path: Path) -> ContainerFacts:
    """What the container says of a recording: file version, frames per stream, lead frames."""
    path = Path(path)
    return _read_bag(path) if path.suffix == ".bag" else _read_db3(path)
