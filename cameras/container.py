"""Facts read from a recording's container (ROS1 bag or ROS2 sqlite) rather than through the SDK.

librealsense exposes neither the file-format version nor how many frames each stream holds; the
reader needs the counts to prove a playback delivered every frame.
"""

from __future__ import annotations

import contextlib
import re
import sqlite3
import struct
from pathlib import Path

from rosbags.rosbag1 import Reader, ReaderError

from cameras.errors import RecordingError

CDR_HEADER_BYTES = 4  # ROS2 CDR encapsulation header before the payload
FILE_VERSION_TOPIC = "/file_version"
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


def _read_bag(path: Path) -> tuple[int | None, dict[str, int]]:
    try:
        with Reader(path) as bag:
            topic_counts: dict[str, int] = {}
            for connection in bag.connections:
                topic_counts[connection.topic] = topic_counts.get(connection.topic, 0) + connection.msgcount
            versions = [c for c in bag.connections if c.topic == FILE_VERSION_TOPIC]
            version = None
            for _, _, raw in bag.messages(connections=versions):
                version = int(struct.unpack("<I", raw[:4])[0])
                break
    except BAG_READ_ERRORS as error:
        raise RecordingError(f"{path}: cannot be opened as a ROS1 bag: {error!r}") from error
    return version, _stream_counts(topic_counts)


def _read_db3(path: Path) -> tuple[int | None, dict[str, int]]:
    try:
        # as_uri() percent-encodes the name: a "?" or "#" in it must not end the path part of the URI
        uri = f"{Path(path).resolve().as_uri()}?mode=ro"
        with contextlib.closing(sqlite3.connect(uri, uri=True)) as database:
            rows = database.execute(
                "SELECT t.name, COUNT(m.id) FROM topics t LEFT JOIN messages m ON m.topic_id = t.id GROUP BY t.name"
            ).fetchall()
            version_row = database.execute(
                "SELECT m.data FROM messages m JOIN topics t ON m.topic_id = t.id WHERE t.name = ? LIMIT 1",
                (FILE_VERSION_TOPIC,),
            ).fetchone()
    except (sqlite3.DatabaseError, UnicodeDecodeError) as error:  # damaged text (the schema, a name)
        raise RecordingError(f"{path}: cannot be opened as a ROS2 sqlite recording: {error}") from error
    version = None
    if version_row is not None:
        payload = version_row[0]
        if not isinstance(payload, bytes) or len(payload) < CDR_HEADER_BYTES + 4:
            raise RecordingError(f"{path}: cannot be opened as a ROS2 sqlite recording: {FILE_VERSION_TOPIC} damaged")
        version = int(struct.unpack_from("<I", payload, CDR_HEADER_BYTES)[0])
    if not all(isinstance(name, str) and isinstance(count, int) for name, count in rows):
        raise RecordingError(f"{path}: cannot be opened as a ROS2 sqlite recording: its topics table is damaged")
    return version, _stream_counts(dict(rows))


def container_facts(path: Path) -> tuple[int | None, dict[str, int]]:
    """The file-format version and the number of frames of each stream (``"Depth_0"``: 3, ...)."""
    path = Path(path)
    return _read_bag(path) if path.suffix == ".bag" else _read_db3(path)
