"""The virtual-booth backend: renders what each camera sees on demand, with exact ground truth.

"Capture at height N" renders the next capture of that height (``h<NN>-c<K>`` of the scenario),
K frames per camera, so the demo and the tests run a whole capture session without any file.
Cameras behave like live ones: a camera in a position's ``missing_serials`` still renders (the
synth writer is what leaves such recordings out). Fault injection (:class:`cameras.interface.Fault`)
makes cameras vanish mid-burst, time out or be missing.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from cameras.errors import CameraDeviceError, CameraError
from cameras.interface import Fault, SimulatedBooth, StreamProfile
from cameras.recording import DeviceInfo, Recording
from cameras.synth import booth_config_for
from cameras.virtual_booth import Scenario, VirtualBooth, build_booth, load_scenario, render_recording


class VirtualBackend(SimulatedBooth):
    """A virtual booth as a camera backend.

    ``scenario`` is a bundled name (``"quick"``, ``"standard"``, ``"hard"``), a scenario file or a
    Scenario; ``seed`` fixes the booth (poses, cube positions) and the noise of every burst.
    """

    name = "virtual"

    def __init__(
        self,
        scenario: str | Path | Scenario = "quick",
        seed: int = 0,
        faults: Sequence[Fault] = (),
        clock: Callable[[], float] = time.time,
    ) -> None:
        loaded = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self._virtual = build_booth(loaded, seed)
        self._seed = seed
        super().__init__(booth_config_for(self._virtual), faults, clock)

    @property
    def virtual_booth(self) -> VirtualBooth:
        """The rendered booth: cameras, cube positions, scene."""
        return self._virtual

    def ground_truth(self) -> dict[str, object]:
        """The exact answer (``ground_truth.json`` of a synth set): poses, cube poses, depth scales."""
        return self._virtual.ground_truth()

    def _devices(self) -> dict[str, DeviceInfo]:
        return {camera.serial: camera.device for camera in self._virtual.cameras}

    def _captures_of(self, height: int) -> tuple[str, ...]:
        positions = sorted((p for p in self._virtual.positions if p.height_index == height), key=lambda p: p.capture)
        return tuple(position.name for position in positions)

    def _check_profile(self, profile: StreamProfile) -> None:
        scenario = self._virtual.scenario
        rendered = StreamProfile(
            scenario.depth.width,
            scenario.depth.height,
            scenario.color.width,
            scenario.color.height,
            scenario.depth.fps,
            scenario.depth.depth_units_m,
            profile.visual_preset,
            profile.emitter,
        )
        if rendered != profile:
            raise CameraError(f"virtual backend: scenario {scenario.name} renders {rendered}, not {profile}")

    def _produce(
        self, source: str, serials: Sequence[str], frames: int, burst: int
    ) -> Iterator[tuple[str, Recording | CameraDeviceError]]:
        # the same booth (poses, positions, scene) with the burst length asked for
        booth = dataclasses.replace(
            self._virtual, scenario=dataclasses.replace(self._virtual.scenario, frames_per_position=frames)
        )
        order = {camera.serial: index for index, camera in enumerate(self._virtual.cameras)}
        for serial in serials:
            rng = np.random.default_rng([self._seed, burst, order[serial]])
            yield serial, render_recording(booth, serial, source, rng)
