"""Our .bag files carry the real recorder's topic layout and message types (the shared D435 file)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Reader

from cameras.bag_writer import write_bag
from cameras.container import LEAD_FRAMES_TOPIC
from tests.conftest import make_recording

# what every librealsense recording of a depth + colour device holds
CORE_LAYOUT = {
    "/file_version": "std_msgs/msg/UInt32",
    "/device_0/info": "diagnostic_msgs/msg/KeyValue",
    "/device_0/sensor_0/info": "diagnostic_msgs/msg/KeyValue",
    "/device_0/sensor_1/info": "diagnostic_msgs/msg/KeyValue",
    "/device_0/sensor_0/Depth_0/info": "realsense_msgs/msg/StreamInfo",
    "/device_0/sensor_0/Depth_0/info/camera_info": "sensor_msgs/msg/CameraInfo",
    "/device_0/sensor_0/Depth_0/image/data": "sensor_msgs/msg/Image",
    "/device_0/sensor_0/Depth_0/image/metadata": "diagnostic_msgs/msg/KeyValue",
    "/device_0/sensor_0/Depth_0/tf/0": "geometry_msgs/msg/Transform",
    "/device_0/sensor_1/Color_0/info": "realsense_msgs/msg/StreamInfo",
    "/device_0/sensor_1/Color_0/info/camera_info": "sensor_msgs/msg/CameraInfo",
    "/device_0/sensor_1/Color_0/image/data": "sensor_msgs/msg/Image",
    "/device_0/sensor_1/Color_0/image/metadata": "diagnostic_msgs/msg/KeyValue",
    "/device_0/sensor_1/Color_0/tf/0": "geometry_msgs/msg/Transform",
    "/device_0/sensor_0/option/Depth Units/value": "std_msgs/msg/Float32",
    "/device_0/sensor_0/option/Depth Units/description": "std_msgs/msg/String",
}


def _layout(path: Path) -> tuple[dict[str, str], dict[str, str]]:
    with Reader(path) as bag:
        return {c.topic: c.msgtype for c in bag.connections}, {c.msgtype: c.digest for c in bag.connections}


def test_generated_bag_has_the_real_files_topics_types_and_digests(
    tmp_path: Path, rng: np.random.Generator, real_d435_bag: Path
) -> None:
    path = tmp_path / "213622070101.bag"
    write_bag(path, make_recording(rng, frames=2))

    ours, our_digests = _layout(path)
    real, real_digests = _layout(real_d435_bag)

    for topic, msgtype in CORE_LAYOUT.items():
        assert real[topic] == msgtype, f"the real file disagrees with the expected layout at {topic}"
        assert ours.get(topic) == msgtype, f"generated bag lacks {topic} ({msgtype})"
    # our one addition, outside librealsense's /device_N tree (which it ignores): DESIGN.md's lead frames
    extra = {t for t in ours if t not in real and t != LEAD_FRAMES_TOPIC
             and not re.fullmatch(r"/device_0/sensor_\d/option/.+", t)}
    assert not extra, f"topics a real recording never has: {sorted(extra)}"
    for msgtype, digest in our_digests.items():
        assert real_digests[msgtype] == digest, f"{msgtype} definition differs from librealsense's"


def test_generated_bag_chunks_are_lz4_like_the_real_file(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "a.bag"
    write_bag(path, make_recording(rng, frames=1))
    data = path.read_bytes()
    assert data.count(b"compression=lz4") >= 1
    assert b"compression=none" not in data
