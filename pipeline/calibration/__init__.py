"""Calibration: board corner detection, fisheye intrinsics (ds, ts, kb4, pinhole), rig extrinsics and the
camera-to-housing pose (the Fukushima back-projection method), with reports.

Public API:

- ``parse_board(spec)`` -> Board (``boards``); ``detect_folder`` / ``detect_image`` -> Detection (``detect``)
- ``calibrate_camera(detections, board, model)`` -> CameraCalibration (``intrinsics``)
- ``calibrate_rig(detections_per_camera, board, model)`` -> RigCalibration (``extrinsics``)
- ``calibrate_housing(camera, detections, board, housing)`` -> HousingCalibration (``housing``)
- the ``uw360 calibrate`` command: ``command.add_parser`` / ``command.run``
"""

from .boards import Board, parse_board
from .detect import Detection, detect_folder, detect_image
from .extrinsics import RigCalibration, calibrate_rig
from .housing import HousingCalibration, calibrate_housing
from .intrinsics import CameraCalibration, calibrate_camera

__all__ = ["Board", "parse_board", "Detection", "detect_folder", "detect_image", "CameraCalibration",
           "calibrate_camera", "RigCalibration", "calibrate_rig", "HousingCalibration", "calibrate_housing"]
