"""What the service asks of the live booth beyond the camera interface: whether its supervised
camera process runs, and how many hardware resets each camera had in the last 24 hours.

The live backend exposes them as ``supervisor.alive()`` and ``resets.resets_today(serial)``; the
simulated booths have neither (no camera process, nothing to reset), which these report as None.
"""

from __future__ import annotations

from typing import Any


def camera_process_alive(backend: Any) -> bool | None:
    """Whether the backend's camera process runs; None for a backend without one."""
    supervisor = getattr(backend, "supervisor", None)
    return None if supervisor is None else bool(supervisor.alive())


def resets_today(backend: Any, serial: str) -> int | None:
    """Hardware resets of ``serial`` in the last 24 h; None for a backend that never resets a camera."""
    policy = getattr(backend, "resets", None)
    return None if policy is None else int(policy.resets_today(serial))
