"""Every timeout and period of the live backend, in one place (seconds)."""

from __future__ import annotations

from dataclasses import dataclass

START_TIMEOUT_S = 10.0  # pipeline.start on a D4xx takes 1-3 s, longer just after a reset or on a busy DDS link
STOP_TIMEOUT_S = 5.0  # stop() returns within about 0.5 s; much longer is librealsense's known deadlock
ENUMERATE_TIMEOUT_S = 5.0  # query_devices answers in well under a second unless a device is wedged
PROCESS_START_TIMEOUT_S = 30.0  # spawning and importing pyrealsense2 + numpy on a busy booth PC
IPC_MARGIN_S = 2.0  # pickling a 12-camera 848x480 burst through the pipe plus scheduling jitter
KILL_GRACE_S = 2.0  # after SIGTERM, before SIGKILL
REPLUG_SETTLE_S = 3.0  # a replugged D4xx enumerates its sensors over 1-2 s; wait until it stayed complete
POLL_S = 0.5  # the camera process lists devices and supervises every stream this often
MONITOR_S = 1.0  # the API process asks the camera process for its status this often
STALL_S = 5.0  # a streaming camera silent this long has its stream restarted
BUSY_RETRY_S = 10.0  # a camera another process holds is tried again this often
RETRY_MAX_S = 60.0  # the longest wait between two starts of a camera that keeps failing
INCOMPLETE_GRACE_S = 10.0  # listed without a colour sensor for longer: it has none (a depth-only camera)
TEMPERATURE_S = 10.0  # each streaming camera's temperature is read this often


@dataclass(frozen=True, slots=True)
class LiveTiming:
    """Every timeout and period of the live backend, seconds."""

    frame_timeout_s: float = 2.0
    start_timeout_s: float = START_TIMEOUT_S
    stop_timeout_s: float = STOP_TIMEOUT_S
    enumerate_timeout_s: float = ENUMERATE_TIMEOUT_S
    process_start_timeout_s: float = PROCESS_START_TIMEOUT_S
    ipc_margin_s: float = IPC_MARGIN_S
    kill_grace_s: float = KILL_GRACE_S
    replug_settle_s: float = REPLUG_SETTLE_S
    poll_s: float = POLL_S
    monitor_s: float = MONITOR_S
    stall_s: float = STALL_S
    busy_retry_s: float = BUSY_RETRY_S
    retry_max_s: float = RETRY_MAX_S
    incomplete_grace_s: float = INCOMPLETE_GRACE_S
    temperature_s: float = TEMPERATURE_S

    @property
    def message_timeout_s(self) -> float:
        """Longest silence of the camera process during a request. ``pipeline.start`` holds the GIL
        (pyrealsense2 releases it in waits and in stop only), so a start stalls the whole process."""
        return max(self.start_timeout_s, self.frame_timeout_s, self.stop_timeout_s) + self.ipc_margin_s

    @property
    def stuck_s(self) -> float:
        """A reader inside one SDK wait for longer than this is blocked there: the SDK's
        ``try_wait_for_frames`` on a lost DDS device ignores its timeout."""
        return 2 * self.frame_timeout_s + self.ipc_margin_s
