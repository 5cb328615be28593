"""Camera hosts: the PCs that serve a booth's cameras over DDS, and what losing one during a capture means.

A booth across PCs has one ``booth camera-host`` per PC (one per pillar, say). A camera's host is the
name its camera host announces (:mod:`cameras.dds_hosts`), or else the one booth.toml's ``[hosts]``
gives it (for hosts that announce none, and for a host that is down: then nothing announces it). A
camera with neither is on its own, like a USB camera of the service's PC.

A host that restarts or drops off the network *during* a capture fails that capture whole
(:func:`host_losses`): its cameras stop in the middle, maybe after some of them delivered their frames,
so keeping the rest would record a position with a pillar missing for no reason the operator can see.
Nothing of such a capture is kept, and every camera's error names the host and its cameras. A host
already gone when the capture starts is different: its cameras are known to be down (their health says
so, naming the host), and the others capture on.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence

from cameras.booth_config import BoothConfig
from cameras.dds_hosts import HostWatcher, Snapshot
from cameras.errors import CameraDeviceError, CameraUnavailableError
from cameras.recording import Recording

MIN_QUIET_S = 1.0  # a camera of a live host delivers every frame period; silent this long (or 3 periods) it is not
QUIET_PERIODS = 3


class HostDirectory:
    """Which host serves each camera of ``booth``: announced over DDS on ``dds_domain`` (when given),
    else named by booth.toml ``[hosts]``. ``watcher`` replaces the DDS watcher (tests)."""

    def __init__(self, booth: BoothConfig, dds_domain: int | None = None, watcher: HostWatcher | None = None) -> None:
        self._booth = booth
        self.watcher = watcher if watcher is not None else (HostWatcher(dds_domain) if dds_domain is not None
                                                            else None)

    def start(self) -> None:
        if self.watcher is not None:
            self.watcher.start()

    def close(self) -> None:
        if self.watcher is not None:
            self.watcher.close()

    def announced(self) -> Snapshot:
        """Every DDS camera seen so far with the host it announced (empty without DDS)."""
        return self.watcher.snapshot() if self.watcher is not None else {}

    def host_of(self, serial: str, announced: Snapshot | None = None) -> str | None:
        """The host serving ``serial`` (see the class docstring), or None."""
        served = (announced if announced is not None else self.announced()).get(serial)
        if served is not None and served.host:
            return served.host
        return self._booth.host_of(serial)

    def configured_host(self, serial: str) -> str | None:
        """The host booth.toml ``[hosts]`` names for ``serial``, or None."""
        return self._booth.host_of(serial)

    def hosts(self, serials: Sequence[str]) -> dict[str, tuple[str, ...]]:
        """Host name -> its cameras among ``serials`` (in that order); cameras without a host left out."""
        announced = self.announced()
        grouped: dict[str, list[str]] = {}
        for serial in serials:
            host = self.host_of(serial, announced)
            if host is not None:
                grouped.setdefault(host, []).append(serial)
        return {host: tuple(cameras) for host, cameras in grouped.items()}


def quiet_after_s(fps: int) -> float:
    """How long a camera of a live host can go without a frame: three frame periods, at least a second."""
    return max(MIN_QUIET_S, QUIET_PERIODS / max(fps, 1))


def lost_hosts(outcomes: Mapping[str, Recording | CameraDeviceError], hosts: Mapping[str, Sequence[str]],
               streaming_before: Collection[str], silent_after: Collection[str]) -> dict[str, tuple[str, ...]]:
    """The hosts lost during a capture: a camera of theirs that streamed when the capture began failed,
    and none of their cameras that streamed then has delivered a frame since (``silent_after``; a
    single camera's failure on a host whose other cameras stream on is that camera's, not the host's).
    Host -> its cameras in the capture."""
    lost = {}
    for host, cameras in hosts.items():
        members = [serial for serial in cameras if serial in outcomes]
        were_streaming = [serial for serial in members if serial in streaming_before]
        failed = [serial for serial in were_streaming if not isinstance(outcomes[serial], Recording)]
        if failed and all(serial in silent_after for serial in were_streaming):
            lost[host] = tuple(members)
    return lost


def host_losses(outcomes: Mapping[str, Recording | CameraDeviceError], hosts: Mapping[str, Sequence[str]],
                streaming_before: Collection[str], silent_after: Collection[str]) -> dict[str, CameraDeviceError]:
    """When a host was lost during the capture (:func:`lost_hosts`), an error for every camera of the
    capture (nothing of it is kept): the lost host's cameras say what happened to them and name it,
    the others which host's loss abandoned the capture. Empty when no host was lost."""
    lost = lost_hosts(outcomes, hosts, streaming_before, silent_after)
    if not lost:
        return {}
    named = "; ".join(f"host {host} (cameras {', '.join(cameras)})" for host, cameras in lost.items())
    again = "nothing of this capture was kept: capture again once it is back"
    owner = {serial: host for host, cameras in lost.items() for serial in cameras}
    errors: dict[str, CameraDeviceError] = {}
    for serial, outcome in outcomes.items():
        host = owner.get(serial)
        if host is None:
            errors[serial] = CameraDeviceError(serial, f"the capture was abandoned whole: {named} was lost during "
                                                       f"it; {again}")
            continue
        what = outcome.message if isinstance(outcome, CameraDeviceError) else "its frames were taken"
        errors[serial] = CameraUnavailableError(
            serial, f"host {host} was lost during the capture (cameras {', '.join(lost[host])} went silent; this "
                    f"camera: {what}): check that {host} is on and its booth-camera-host service runs; {again}")
    return errors
