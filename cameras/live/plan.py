"""The bandwidth plan: which cameras stream all the time and which, where a USB controller cannot
carry them all, are started in groups per capture (the fallback).

A D4xx sends depth as z16 (2 bytes a pixel) and colour as YUYV (2 bytes a pixel; the host
converts it to RGB), so a camera needs ``(depth pixels + colour pixels) x 2 x fps`` bytes a second
of its USB link (:func:`camera_link_mb_s`: 24.4 MB/s at 848x480 and 15 fps). Every port of one USB
host controller shares that controller's bandwidth, so cameras are grouped by controller, found
from each camera's ``physical_port`` (its sysfs path on Linux: the PCI function just above the
``usbN`` root hub, :func:`usb_controller_of`). The usable budget of one USB 3 controller is
``[capture] usb_controller_mb_s`` (default 300 MB/s: about 60 % of a 5 Gbit/s link after
protocol overhead, the share a controller sustains for isochronous video). Cameras served over the
network (DDS) use their own host's USB, not ours, and are not in the USB plan.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from cameras.booth_config import BoothConfig
from cameras.interface import StreamProfile

BYTES_PER_PIXEL_ON_THE_WIRE = 2  # z16 depth and YUYV colour
BYTES_PER_MB = 1e6
PCI_FUNCTION = re.compile(r"^[0-9a-f]{4}:[0-9a-f]{2}:[0-9a-f]{2}\.[0-7]$", re.IGNORECASE)  # 0000:00:14.0
ROOT_HUB = re.compile(r"^usb\d+$")  # usb2: the root hub of one controller's bus
NETWORK = "network"  # the controller name of cameras served over DDS


class SyncRole(StrEnum):
    """A camera's part in hardware sync (D4xx ``inter_cam_sync_mode``)."""

    DEFAULT = "default"  # free running
    MASTER = "master"  # drives the sync cable
    SLAVE = "slave"  # follows the master's trigger


SYNC_MODE_VALUES = {SyncRole.DEFAULT: 0.0, SyncRole.MASTER: 1.0, SyncRole.SLAVE: 2.0}  # D4xx option values


@dataclass(frozen=True, slots=True)
class CaptureGroup:
    """Cameras that stream together, in start order, with their sync roles."""

    serials: tuple[str, ...]
    roles: tuple[SyncRole, ...]

    def __post_init__(self) -> None:
        if len(self.serials) != len(self.roles) or not self.serials:
            raise ValueError("a capture group has one role per camera and at least one camera")
        if list(self.roles).count(SyncRole.MASTER) > 1:
            raise ValueError("a capture group has at most one master")


def sync_roles(count: int, hardware_sync: bool) -> tuple[SyncRole, ...]:
    """Roles of ``count`` cameras streaming together: with hardware sync and two or more, the
    first is master and the others slaves."""
    if hardware_sync and count > 1:
        return (SyncRole.MASTER,) + (SyncRole.SLAVE,) * (count - 1)
    return (SyncRole.DEFAULT,) * count


def plan_groups(serials: Sequence[str], group_size: int, hardware_sync: bool) -> tuple[CaptureGroup, ...]:
    """Split ``serials`` (in order) into groups of at most ``group_size``, with their sync roles."""
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, not {group_size}")
    return tuple(
        CaptureGroup(members, sync_roles(len(members), hardware_sync))
        for members in (tuple(serials[start : start + group_size]) for start in range(0, len(serials), group_size))
    )


@dataclass(frozen=True, slots=True)
class DeviceMap:
    """Connected cameras against booth.toml: each present one's (row, column), and by serial the
    booth cameras that are missing and the connected cameras booth.toml does not know."""

    positions: dict[str, tuple[int, int]]
    missing: tuple[str, ...]
    unknown: tuple[str, ...]

    def describe(self) -> str:
        parts = [f"{len(self.positions)} booth cameras connected"]
        if self.missing:
            parts.append(f"missing: {', '.join(self.missing)}")
        if self.unknown:
            parts.append(f"not in booth.toml: {', '.join(self.unknown)}")
        return "; ".join(parts)


def map_devices(booth: BoothConfig, connected: Sequence[str]) -> DeviceMap:
    """Map connected serials onto the booth's rows and columns."""
    present = set(connected)
    positions = {serial: booth.position_of(serial) for serial in booth.serials if serial in present}
    missing = tuple(serial for serial in booth.serials if serial not in present)
    unknown = tuple(sorted(present - set(booth.serials)))
    return DeviceMap(positions, missing, unknown)


# --------------------------------------------------------------------------------------------
# Bandwidth


def camera_link_mb_s(profile: StreamProfile) -> float:
    """MB/s one camera streaming ``profile`` needs on its USB link (depth z16 + colour YUYV)."""
    pixels = profile.depth_width * profile.depth_height + profile.color_width * profile.color_height
    return pixels * BYTES_PER_PIXEL_ON_THE_WIRE * profile.fps / BYTES_PER_MB


def usb_controller_of(physical_port: str, connection: str = "USB") -> str:
    """The USB host controller a camera hangs off, from its ``physical_port``: the PCI function
    above its root hub (``0000:00:14.0``), :data:`NETWORK` for a DDS device, "" when unknown.

    On Linux librealsense reports the video node's sysfs path, e.g.
    ``/sys/devices/pci0000:00/0000:00:14.0/usb2/2-1/2-1.4/2-1.4:1.0/video4linux/video2``; a path
    that names no root hub (a symlink such as ``/sys/class/video4linux/video2``) is resolved first.
    """
    if connection.strip().upper() == "DDS":
        return NETWORK
    for candidate in (physical_port, _resolved(physical_port)):
        parts = [part for part in candidate.replace("\\", "/").split("/") if part]
        for index, part in enumerate(parts[1:], start=1):
            if ROOT_HUB.match(part) and PCI_FUNCTION.match(parts[index - 1]):
                return parts[index - 1].lower()
    return ""


def _resolved(path: str) -> str:
    if not path.startswith("/sys/"):
        return ""
    try:
        return os.path.realpath(path)
    except OSError:
        return ""


@dataclass(frozen=True, slots=True)
class ControllerLoad:
    """One USB controller's cameras (booth order), the bandwidth they need and the budget (MB/s)."""

    controller: str
    serials: tuple[str, ...]
    demand_mb_s: float
    budget_mb_s: float | None  # None: no budget (network cameras, or a controller we could not identify)

    @property
    def fits(self) -> bool:
        return self.budget_mb_s is None or self.demand_mb_s <= self.budget_mb_s

    def describe(self) -> str:
        name = self.controller or "unknown controller"
        load = f"{len(self.serials)} cameras, {self.demand_mb_s:.0f} MB/s"
        if self.budget_mb_s is None:
            return f"{name}: {load}"
        verdict = "streaming" if self.fits else "over budget: started in groups per capture"
        return f"{name}: {load} of {self.budget_mb_s:.0f} MB/s ({verdict})"


@dataclass(frozen=True, slots=True)
class BandwidthPlan:
    """Which cameras stream continuously, and the groups the others are captured in (fallback)."""

    streaming: tuple[str, ...]
    groups: tuple[CaptureGroup, ...]
    controllers: tuple[ControllerLoad, ...]
    camera_mb_s: float
    streaming_roles: tuple[SyncRole, ...] = ()

    def role_of(self, serial: str) -> SyncRole:
        """The sync role a continuously streaming camera starts with."""
        if serial in self.streaming and self.streaming_roles:
            return self.streaming_roles[self.streaming.index(serial)]
        return SyncRole.DEFAULT

    def group_of(self, serial: str) -> CaptureGroup | None:
        return next((group for group in self.groups if serial in group.serials), None)

    def describe(self) -> str:
        lines = [f"{self.camera_mb_s:.1f} MB/s per camera"]
        lines += [load.describe() for load in self.controllers]
        return "; ".join(lines)


def plan_bandwidth(
    cameras: Sequence[tuple[str, str]],
    profile: StreamProfile,
    usb_controller_mb_s: float,
    hardware_sync: bool = False,
    group_size: int | None = None,
) -> BandwidthPlan:
    """Plan ``cameras`` ((serial, controller) in booth order): every camera of a controller whose
    cameras fit its budget streams continuously; a controller over budget has its cameras
    captured in groups of as many as fit (at most ``group_size``), one group after the other.

    A camera whose controller is unknown ("") is counted alone: the plan never forces the fallback
    on a guess. Network (DDS) cameras stream (their own host's USB carries them)."""
    per_camera = camera_link_mb_s(profile)
    by_controller: dict[str, list[str]] = {}
    for serial, controller in cameras:
        key = controller if controller else f"?{serial}"
        by_controller.setdefault(key, []).append(serial)
    loads, streaming, grouped = [], [], []
    for key, serials in by_controller.items():
        controller = "" if key.startswith("?") else key
        budget = usb_controller_mb_s if controller not in ("", NETWORK) else None
        load = ControllerLoad(controller, tuple(serials), per_camera * len(serials), budget)
        loads.append(load)
        if load.fits:
            streaming += serials
        else:
            fitting = max(1, int(usb_controller_mb_s // per_camera))
            size = min(fitting, group_size) if group_size else fitting
            grouped += plan_groups(serials, size, hardware_sync)
    order = {serial: index for index, (serial, _) in enumerate(cameras)}
    streaming.sort(key=order.__getitem__)
    return BandwidthPlan(
        tuple(streaming), tuple(grouped), tuple(loads), per_camera, sync_roles(len(streaming), hardware_sync)
    )
