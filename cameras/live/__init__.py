"""The live backend: the booth's RealSense cameras through pyrealsense2, streaming all the time.

Every pyrealsense2 call runs in one supervised camera process (:mod:`cameras.live.server`),
where every camera of the bandwidth plan (:mod:`cameras.live.plan`) streams continuously into
a small ring buffer, read by its own thread (:mod:`cameras.live.streams`). The API process talks
to it through the :class:`~cameras.live.supervisor.Supervisor`, which replaces a process that
crashed or hung; :class:`~cameras.live.backend.LiveBackend` is the CameraBackend on top. The
SDK's failures and what to do about each are in :mod:`cameras.live.faults`; the check that the
cube stayed still during a capture in :mod:`cameras.live.stillness`.

The pure parts (planning, error mapping, reset policy, replug tracking, stillness) are tested
directly; the camera process and its supervision with a fake ``rs`` injected at the SDK boundary
through ``rs_loader``, and against the real SDK over DDS with ``booth camera-host`` processes;
``tests/hardware`` is the suite a booth owner runs on the real booth.
"""

from cameras.live.backend import LiveBackend, load_pyrealsense2
from cameras.live.faults import (
    DeviceTracker,
    Problem,
    ProblemKind,
    ResetPolicy,
    SdkFailure,
    classify_sdk_error,
    map_sdk_error,
)
from cameras.live.plan import (
    BandwidthPlan,
    CaptureGroup,
    DeviceMap,
    SyncRole,
    camera_link_mb_s,
    map_devices,
    plan_bandwidth,
    plan_groups,
    usb_controller_of,
)
from cameras.live.server import CameraServer, StreamRequest
from cameras.live.supervisor import CameraProcessDownError, Supervisor, Watchdog
from cameras.live.timing import LiveTiming

__all__ = [
    "BandwidthPlan",
    "CameraProcessDownError",
    "CameraServer",
    "CaptureGroup",
    "DeviceMap",
    "DeviceTracker",
    "LiveBackend",
    "LiveTiming",
    "Problem",
    "ProblemKind",
    "ResetPolicy",
    "SdkFailure",
    "StreamRequest",
    "Supervisor",
    "SyncRole",
    "Watchdog",
    "camera_link_mb_s",
    "classify_sdk_error",
    "load_pyrealsense2",
    "map_devices",
    "map_sdk_error",
    "plan_bandwidth",
    "plan_groups",
    "usb_controller_of",
]
