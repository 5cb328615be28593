"""The virtual booth: a scene model and renderer of 12 RealSense D415/D435 cameras with exact truth.

``load_scenario`` reads what the booth looks like, ``build_booth`` places cameras and cube
positions for a seed, and ``render_recording`` renders one camera's recording of one position.
"""

from __future__ import annotations

from cameras.errors import ScenarioError
from cameras.virtual_booth.layout import (
    Box,
    CameraDepthError,
    CubePosition,
    Curtain,
    Cylinder,
    Material,
    VirtualBooth,
    VirtualCamera,
    build_booth,
)
from cameras.virtual_booth.render import (
    render_recording,
    render_surfaces,
    render_true_depth_image_m,
    render_true_depth_m,
)
from cameras.virtual_booth.scenario import (
    ColorEffects,
    ColorStream,
    Cube,
    DepthError,
    DepthStream,
    HardExtras,
    Noise,
    Occlusion,
    Perturbation,
    Scenario,
    Tripod,
    Walls,
    available_scenarios,
    load_scenario,
)

__all__ = [
    "Box",
    "CameraDepthError",
    "ColorEffects",
    "ColorStream",
    "Cube",
    "CubePosition",
    "Curtain",
    "Cylinder",
    "DepthError",
    "DepthStream",
    "HardExtras",
    "Material",
    "Noise",
    "Occlusion",
    "Perturbation",
    "Scenario",
    "ScenarioError",
    "Tripod",
    "VirtualBooth",
    "VirtualCamera",
    "Walls",
    "available_scenarios",
    "build_booth",
    "load_scenario",
    "render_recording",
    "render_surfaces",
    "render_true_depth_image_m",
    "render_true_depth_m",
]
