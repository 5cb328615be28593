"""systemd's service notification protocol (``sd_notify``): a datagram to ``$NOTIFY_SOCKET``.

With ``Type=notify`` systemd waits for ``READY=1`` before it counts the service started; with
``WatchdogSec=`` it restarts the service when ``WATCHDOG=1`` stops arriving (``$WATCHDOG_USEC``
says how often it must, ``$WATCHDOG_PID`` which process it expects them from). Outside systemd
(no ``$NOTIFY_SOCKET``) every call is a no-op, so the same code runs in a terminal or a container.
"""

from __future__ import annotations

import logging
import os
import socket

logger = logging.getLogger(__name__)
NOTIFY_SOCKET_ENV = "NOTIFY_SOCKET"
WATCHDOG_USEC_ENV = "WATCHDOG_USEC"
WATCHDOG_PID_ENV = "WATCHDOG_PID"
US_PER_S = 1_000_000


def notify(*assignments: str) -> bool:
    """Send ``READY=1``, ``WATCHDOG=1``, ``STATUS=...`` (one datagram, newline-separated).

    Returns False when not run by systemd. A socket error is logged, never raised: a lost
    notification must not take the service down (systemd's watchdog then acts, as it should).
    """
    address = os.environ.get(NOTIFY_SOCKET_ENV, "")
    if not address:
        return False
    if address.startswith("@"):  # an abstract socket: a leading NUL byte in the kernel's namespace
        address = "\0" + address[1:]
    message = "\n".join(assignments).encode("utf-8")
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall(message)
    except OSError as error:
        logger.warning("sd_notify to %s failed: %s", address.replace("\0", "@"), error)
        return False
    return True


def watchdog_interval_s() -> float | None:
    """How often systemd expects ``WATCHDOG=1`` from this process (seconds), or None without a watchdog."""
    usec = os.environ.get(WATCHDOG_USEC_ENV, "")
    pid = os.environ.get(WATCHDOG_PID_ENV, "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    if pid and (not pid.isdigit() or int(pid) != os.getpid()):
        return None  # meant for another process (e.g. a wrapper that started us)
    return int(usec) / US_PER_S
