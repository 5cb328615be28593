"""Names and values shared by the RealSense recording formats (the SDK's ``rs2_*`` vocabulary)."""

from __future__ import annotations

from calibration.camera_model import Distortion

# librealsense's rs2_distortion_to_string spellings, as they appear in CameraInfo.distortion_model
DISTORTION_NAMES: dict[Distortion, str] = {
    Distortion.NONE: "None",
    Distortion.MODIFIED_BROWN_CONRADY: "Modified Brown Conrady",
    Distortion.INVERSE_BROWN_CONRADY: "Inverse Brown Conrady",
    Distortion.BROWN_CONRADY: "Brown Conrady",
    Distortion.KANNALA_BRANDT4: "Kannala Brandt4",
    Distortion.FTHETA: "Ftheta",
}
DISTORTION_BY_NAME: dict[str, Distortion] = {name: model for model, name in DISTORTION_NAMES.items()}

# rs2_timestamp_domain spellings used in frame metadata
TIMESTAMP_DOMAIN_NAMES: dict[str, str] = {
    "hardware_clock": "Hardware Clock",
    "system_time": "System Time",
    "global_time": "Global Time",
}

DEPTH_SENSOR_NAME = "Stereo Module"
COLOR_SENSOR_NAME = "RGB Camera"
BAG_FILE_VERSION = 3  # the version librealsense >= 2.10 writes and the shared D435 file carries
