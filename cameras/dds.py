"""librealsense's DDS transport (pyrealdds, in the PyPI wheel): what DDS clients and camera hosts share.

A ``booth camera-host`` process serves RealSense devices (a recording set's, or a host's own cameras)
over DDS; any librealsense context created with :func:`dds_context_json` lists them next to USB
devices (connection type ``DDS``), and ``rs.pipeline`` or sensor-level streaming reads them as it reads
USB cameras. This module holds the client's context settings, the domain rule both sides check, and
the naming the two sides agree on (topic roots; the serving host's name in each device's info under
``DEVICE_INFO_HOST_KEY``, for tools that read DDS device info directly). It imports pyrealsense2 only
inside the functions that need it.
"""

from __future__ import annotations

import json
import re
import socket
import time
from collections.abc import Iterable
from typing import Any

from cameras.errors import CameraError

DOMAIN_MIN = 0
# RTPS over UDP puts a participant's discovery on port 7400 + 250 * domain (+ 10 + 2 * participant for
# unicast): above domain 232 that passes port 65535, and FastDDS refuses the domain.
DOMAIN_MAX = 232
# librealsense waits 1 s for a control's reply by default; a 6th camera starting while five stream on
# a 2-core host timed out on `open-streams` until this was 10 s (issue 14's measurements).
REPLY_TIMEOUT_MS = 10_000
DISCOVERY_TIMEOUT_S = 10.0  # a device is listed about 3 s after its broadcast (measured on loopback)
DISCOVERY_POLL_S = 0.1
TOPIC_PREFIX = "realsense"
DEVICE_INFO_TOPIC = f"{TOPIC_PREFIX}/device-info"  # librealsense's discovery topic: one device-info per served device
CONNECTION_TYPE = "DDS"  # what `camera_info.connection_type` says for a device found over DDS
DEVICE_INFO_HOST_KEY = "host"  # our addition to the device-info message: the machine serving the device


class DdsError(CameraError):
    """Raised when a DDS domain is invalid, a device cannot be served over DDS, or served devices are not
    found in time; the message names the domain, camera or field."""


def check_domain(domain: object, source: str = "DDS domain") -> int:
    """``domain`` as an int in [0, 232]; anything else raises DdsError naming ``source`` and the value."""
    if isinstance(domain, bool) or not isinstance(domain, int | str):
        raise DdsError(f"{source}: {domain!r} is not an integer in [{DOMAIN_MIN}, {DOMAIN_MAX}]")
    try:
        value = int(domain)
    except ValueError as error:
        raise DdsError(f"{source}: {domain!r} is not an integer in [{DOMAIN_MIN}, {DOMAIN_MAX}]") from error
    if not DOMAIN_MIN <= value <= DOMAIN_MAX:
        raise DdsError(f"{source}: {value} is outside [{DOMAIN_MIN}, {DOMAIN_MAX}] (RTPS ports end at domain 232)")
    return value


def dds_context_settings(domain: int, participant: str | None = None) -> dict[str, Any]:
    """The librealsense context settings of a DDS client on ``domain``.

    DDS is enabled on that domain (USB devices are still listed too), and a device's controls wait
    ``REPLY_TIMEOUT_MS`` for their reply: starting a camera while others stream on a loaded host takes
    longer than librealsense's default (2.5 s in 2.59). The device settings sit inside ``dds``: at the top
    level librealsense ignores them (measured: a stopped host's reply timed out after 2.5 s, not 7 s).
    ``participant`` names this process in DDS debug logs.
    """
    dds: dict[str, Any] = {"enabled": True, "domain": check_domain(domain)}
    if participant:
        dds["participant"] = participant
    dds["device"] = {"control": {"reply-timeout-ms": REPLY_TIMEOUT_MS}}
    return {"dds": dds}


def dds_context_json(domain: int, participant: str | None = None) -> str:
    """:func:`dds_context_settings` as the JSON string ``rs.context(...)`` takes."""
    return json.dumps(dds_context_settings(domain, participant))


def open_dds_context(domain: int, participant: str | None = None) -> Any:
    """A ``pyrealsense2.context`` that lists the devices served on DDS ``domain`` (and USB devices)."""
    import pyrealsense2 as rs  # noqa: PLC0415 - the SDK stays out of modules that only name settings

    return rs.context(dds_context_json(domain, participant))


def is_dds_device(device: Any) -> bool:
    """Whether a ``pyrealsense2.device`` was found over DDS (rather than USB)."""
    import pyrealsense2 as rs  # noqa: PLC0415

    field = rs.camera_info.connection_type
    return bool(device.supports(field) and device.get_info(field) == CONNECTION_TYPE)


def _topic_part(text: str) -> str:
    """``text`` with every character a DDS topic name may not hold replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9_]", "_", text) or "_"


def model_of(name: str) -> str:
    """The model in a RealSense device name: ``"Intel RealSense D415"`` -> ``"D415"``."""
    words = name.split()
    return words[-1] if words else "RealSense"


def product_line_of(name: str) -> str:
    """librealsense's product line for a device name (``"D400"`` for any D4xx), or ``""`` when unknown.

    Recordings do not keep the product line, so a served recording's is derived from its model name.
    """
    model = model_of(name).upper()
    match = re.fullmatch(r"([DL])(\d)\d\d\w*", model)
    if match:
        return f"{match.group(1)}{match.group(2)}00"
    return "SR300" if model.startswith("SR3") else ""


def serving_host_name() -> str:
    """This machine's name, as a camera host announces it in its devices' info (``"host"``)."""
    return socket.gethostname().split(".")[0]


def topic_root(name: str, serial: str) -> str:
    """The DDS topic root of a served device, as Intel's ``rs-dds-adapter`` builds it:
    ``realsense/<model>_<serial>`` (a client reads it back as ``camera_info.physical_port``).

    One level only: with a nested root (``realsense/<host>/...``) pyrealdds 2.59 never reported the
    readers of the device's streams, so the host's name travels in the device info instead.
    """
    return f"{TOPIC_PREFIX}/{_topic_part(model_of(name))}_{_topic_part(serial)}"


def wait_for_devices(
    context: Any, serials: Iterable[str], timeout_s: float = DISCOVERY_TIMEOUT_S
) -> dict[str, Any]:
    """Poll ``context`` until a device of every serial is listed; ``{serial: pyrealsense2.device}``.

    Raises DdsError naming the serials still missing after ``timeout_s`` seconds.
    """
    import pyrealsense2 as rs  # noqa: PLC0415

    wanted = set(serials)
    deadline = time.monotonic() + timeout_s
    while True:
        found = {}
        for device in context.query_devices():
            try:
                serial = device.get_info(rs.camera_info.serial_number)
            except RuntimeError:
                continue  # a device going away (or re-enumerating) refuses; it is looked at again next poll
            if serial in wanted:
                found[serial] = device
        if len(found) == len(wanted):
            return found
        if time.monotonic() > deadline:
            missing = ", ".join(sorted(wanted - set(found)))
            raise DdsError(f"cameras {missing} not found over DDS within {timeout_s:.0f} s")
        time.sleep(DISCOVERY_POLL_S)
