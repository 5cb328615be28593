"""The SDK's fault model: what a pyrealsense2 failure means for a camera, and what to do about it.

pyrealsense2 raises plain ``RuntimeError``; its message is all there is to tell the cases apart.
Each case maps to a camera-layer error naming the camera and to a :class:`Problem`: what the
camera's health says and the action to take (issue 14). The rules, from librealsense's own
documentation and issue tracker:

- "Device or resource busy": another process holds the camera. A reset would take it from that
  process (or fail); the camera is retried, never reset.
- "failed to set power state": the firmware did not power a sensor up. It is retried once; only
  a second failure in a row asks for a ``hardware_reset`` (at most one per failure and a few per
  day, :class:`ResetPolicy`).
- "Cannot open '/dev/videoN'": the device is (re-)enumerating, e.g. after a replug or a reset; it
  is used again once it has been listed completely for a while (:class:`DeviceTracker`).
- A profile the camera does not offer on a USB 2 link (no 848x480 depth there; #4962, #3272) is a
  cable or port problem, not a settings one.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import StrEnum

from cameras.errors import (
    CameraConfigError,
    CameraDeviceError,
    CameraUnavailableError,
    FrameTimeoutError,
)

SECONDS_PER_DAY = 86_400.0
USB2_PREFIX = "2"  # usb_type_descriptor "2.0", "2.1": a USB 2 link


class SdkFailure(StrEnum):
    """What a pyrealsense2 RuntimeError means for the camera."""

    DISCONNECTED = "disconnected"  # the device left the bus
    ENUMERATING = "enumerating"  # its video nodes are not (yet) there: replugged or reset
    BUSY = "busy"  # another process holds the camera
    POWER_STATE = "power state"  # the firmware did not power a sensor up
    TIMEOUT = "timeout"  # no frame in time
    UNSUPPORTED = "unsupported"  # the profile or an option is not offered
    OTHER = "other"


SDK_MESSAGES = (
    ("device or resource busy", SdkFailure.BUSY),
    ("resource temporarily unavailable", SdkFailure.BUSY),
    ("failed to set power state", SdkFailure.POWER_STATE),
    ("cannot open '/dev/video", SdkFailure.ENUMERATING),
    ("cannot open /dev/video", SdkFailure.ENUMERATING),
    ("no such device", SdkFailure.DISCONNECTED),
    ("no device connected", SdkFailure.DISCONNECTED),
    ("disconnected", SdkFailure.DISCONNECTED),
    ("didn't arrive", SdkFailure.TIMEOUT),
    ("timeout", SdkFailure.TIMEOUT),
    ("couldn't resolve requests", SdkFailure.UNSUPPORTED),
    ("doesn't support", SdkFailure.UNSUPPORTED),
    ("not supported", SdkFailure.UNSUPPORTED),
    ("invalid value", SdkFailure.UNSUPPORTED),
    ("out of range", SdkFailure.UNSUPPORTED),
)


def classify_sdk_error(error: BaseException) -> SdkFailure:
    """Classify an SDK exception by its message."""
    text = str(error).lower()
    return next((kind for pattern, kind in SDK_MESSAGES if pattern in text), SdkFailure.OTHER)


def on_usb2(usb_type: str) -> bool:
    """Whether a ``usb_type_descriptor`` names a USB 2 link (a DDS device has none)."""
    return usb_type.strip().startswith(USB2_PREFIX)


def map_sdk_error(serial: str, error: BaseException, stage: str, usb_type: str = "") -> CameraDeviceError:
    """The camera-layer error for an SDK exception raised at ``stage`` (``"start"``, ``"frames"``...),
    naming the camera, with the action to take, chained to the SDK error."""
    problem = problem_of(classify_sdk_error(error), f"{stage}: {error}", usb_type)
    mapped = problem.error(serial)
    mapped.__cause__ = error
    return mapped


class ProblemKind(StrEnum):
    """Why a connected camera does not stream, as its health reports it."""

    DISCONNECTED = "disconnected"
    ENUMERATING = "enumerating"
    BUSY = "busy"
    POWER_STATE = "power state"
    USB2 = "usb2"
    UNSUPPORTED = "unsupported"
    NO_COLOR = "no colour"
    STALLED = "stalled"
    WEDGED = "wedged"
    OTHER = "other"


_ERROR_TYPES: dict[ProblemKind, type[CameraDeviceError]] = {
    ProblemKind.DISCONNECTED: CameraUnavailableError,
    ProblemKind.ENUMERATING: CameraUnavailableError,
    ProblemKind.BUSY: CameraUnavailableError,
    ProblemKind.POWER_STATE: CameraUnavailableError,
    ProblemKind.USB2: CameraConfigError,
    ProblemKind.UNSUPPORTED: CameraConfigError,
    ProblemKind.NO_COLOR: CameraConfigError,
    ProblemKind.STALLED: FrameTimeoutError,
    ProblemKind.WEDGED: CameraDeviceError,
    ProblemKind.OTHER: CameraDeviceError,
}


@dataclass(frozen=True, slots=True)
class Problem:
    """Why a camera does not stream (``detail``) and what to do about it (``action``)."""

    kind: ProblemKind
    detail: str
    action: str

    def error(self, serial: str) -> CameraDeviceError:
        """The camera-layer error a capture reports for this problem."""
        return _ERROR_TYPES[self.kind](serial, f"{self.detail} ({self.action})")

    def describe(self) -> str:
        return f"{self.detail}: {self.action}"


def problem_of(kind: SdkFailure, detail: str, usb_type: str = "") -> Problem:
    """The problem (and action) for an SDK failure of kind ``kind``; ``usb_type`` is the camera's
    ``usb_type_descriptor``, which turns an unsupported profile on a USB 2 link into a cable problem."""
    if kind == SdkFailure.BUSY:
        return Problem(ProblemKind.BUSY, f"in use by another process ({detail})",
                       "close the other program using the camera (e.g. realsense-viewer); it is retried, never reset")
    if kind == SdkFailure.POWER_STATE:
        return Problem(ProblemKind.POWER_STATE, detail,
                       "retried once, then a hardware reset is issued (capped per day); replug it if this persists")
    if kind == SdkFailure.ENUMERATING:
        return Problem(ProblemKind.ENUMERATING, f"re-enumerating ({detail})",
                       "wait: it is used again once it has enumerated completely")
    if kind == SdkFailure.DISCONNECTED:
        return Problem(ProblemKind.DISCONNECTED, detail, "check its cable; it is used again once it is back")
    if kind == SdkFailure.UNSUPPORTED and on_usb2(usb_type):
        return Problem(ProblemKind.USB2, f"on a USB {usb_type} link, which cannot carry the stream profile ({detail})",
                       "replug it into a USB 3 port or check the cable (a USB 2 cable or hub)")
    if kind == SdkFailure.UNSUPPORTED:
        return Problem(ProblemKind.UNSUPPORTED, f"the camera refuses the stream profile or an option ({detail})",
                       "change booth.toml [capture] to a profile this camera offers")
    if kind == SdkFailure.TIMEOUT:
        return Problem(ProblemKind.STALLED, detail, "its stream is restarted; replug it if this persists")
    return Problem(ProblemKind.OTHER, detail, "it is retried; replug it if this persists")


# --------------------------------------------------------------------------------------------
# Reset policy and replug tracking (clocks injected)


class ResetPolicy:
    """At most one ``hardware_reset`` per failure of a camera (a failure lasts until it streams
    again) and at most ``max_per_day`` per camera in any 24 h. ``clock`` is monotonic seconds."""

    def __init__(self, max_per_day: int, clock: Callable[[], float] = time.monotonic) -> None:
        self._max_per_day = max_per_day
        self._clock = clock
        self._resets: dict[str, collections.deque[float]] = {}
        self._reset_this_failure: set[str] = set()
        self._lock = threading.Lock()

    @property
    def max_per_day(self) -> int:
        return self._max_per_day

    def claim(self, serial: str) -> bool:
        """True (and counted) when ``serial`` may be reset now."""
        with self._lock:
            if serial in self._reset_this_failure:
                return False
            now = self._clock()
            history = self._resets.setdefault(serial, collections.deque())
            while history and history[0] <= now - SECONDS_PER_DAY:
                history.popleft()
            if len(history) >= self._max_per_day:
                return False
            history.append(now)
            self._reset_this_failure.add(serial)
            return True

    def succeeded(self, serial: str) -> None:
        """The camera streams again: its failure is over."""
        with self._lock:
            self._reset_this_failure.discard(serial)

    def resets_today(self, serial: str) -> int:
        with self._lock:
            now = self._clock()
            return sum(1 for stamp in self._resets.get(serial, ()) if stamp > now - SECONDS_PER_DAY)

    def exhausted(self, serial: str) -> bool:
        """Whether ``serial`` has used its resets of the last 24 h, or its one reset of this failure."""
        with self._lock:
            reset_now = serial in self._reset_this_failure
        return reset_now or self.resets_today(serial) >= self._max_per_day


class DeviceTracker:
    """Which cameras may be used: listed with all their sensors, and, after having gone (unplug,
    reset), listed completely again for ``settle_s``. Cameras seen at the first update are settled.

    Updated by the camera process's device watch and read by its request threads: every method
    takes the tracker's lock.
    """

    def __init__(self, settle_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self._settle_s = settle_s
        self._clock = clock
        self._complete_since: dict[str, float] = {}
        self._incomplete_since: dict[str, float] = {}
        self._appearances: dict[str, int] = {}
        self._listed: set[str] = set()
        self._first = True
        self._lock = threading.Lock()

    def update(self, listed: Mapping[str, bool]) -> None:
        """``listed`` maps every enumerated serial to whether all its sensors are there."""
        with self._lock:
            now = self._clock()
            for serial in list(self._complete_since):
                if not listed.get(serial, False):
                    del self._complete_since[serial]
            for serial in listed.keys() - self._listed:
                self._appearances[serial] = self._appearances.get(serial, 0) + 1
            self._incomplete_since = {
                serial: self._incomplete_since.get(serial, now) for serial, complete in listed.items() if not complete
            }
            for serial, complete in listed.items():
                if complete and serial not in self._complete_since:
                    self._complete_since[serial] = -float("inf") if self._first else now
            self._listed = set(listed)
            self._first = False

    def forget(self, serial: str) -> None:
        """The camera is about to leave the list (a hardware reset): it must come back and settle."""
        with self._lock:
            self._complete_since.pop(serial, None)
            self._listed.discard(serial)

    def listed(self, serial: str) -> bool:
        with self._lock:
            return serial in self._listed

    def appearances(self, serial: str) -> int:
        """How often ``serial`` has appeared in the list (1 after the first update that listed it):
        a camera refused for a reason only a replug can change is tried again when this grows."""
        with self._lock:
            return self._appearances.get(serial, 0)

    def incomplete_for_s(self, serial: str) -> float:
        """How long ``serial`` has been listed without all its sensors (0 when complete or absent)."""
        with self._lock:
            since = self._incomplete_since.get(serial)
            return 0.0 if since is None else self._clock() - since

    def usable(self, serial: str) -> bool:
        with self._lock:
            return self._usable(serial)

    def _usable(self, serial: str) -> bool:
        since = self._complete_since.get(serial)
        return since is not None and self._clock() - since >= self._settle_s

    def why_not(self, serial: str) -> str:
        """Why ``serial`` is not usable (empty when it is)."""
        with self._lock:
            if self._usable(serial):
                return ""
            if serial in self._incomplete_since:
                return "re-enumerating: not all its sensors are listed yet"
            if serial in self._complete_since:
                waited = self._clock() - self._complete_since[serial]
                return f"reappeared {waited:.1f} s ago; used again after {self._settle_s:g} s"
            return "not connected"
