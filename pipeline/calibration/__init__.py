"""Calibration: board corner detection, fisheye intrinsics (ds, ts, kb4, pinhole), rig extrinsics and the
camera-to-housing pose (the Fukushima back-projection method), with reports.

Public API:

- ``parse_board(spec)`` -> Board (``boards``); ``detect_folder`` / ``detect_image`` -> Detection (``detect``)
- ``calibrate_camera(detections, board, model)`` -> CameraCalibration (``intrinsics``)
- ``calibrate_rig(detections_per_camera, board, model)`` -> RigCalibration (``extrinsics``)
- ``calibrate_housing(camera, detections, board, housing)`` -> HousingCalibration (``housing``)
- the ``uw360 calibrate`` command: ``command.add_parser`` / ``command.run``
"""

from ..lazy import lazy_exports

_EXPORTS = {"Board": "boards", "parse_board": "boards", "Detection": "detect", "detect_folder": "detect",
            "detect_image": "detect", "CameraCalibration": "intrinsics", "calibrate_camera": "intrinsics",
            "RigCalibration": "extrinsics", "calibrate_rig": "extrinsics", "HousingCalibration": "housing",
            "calibrate_housing": "housing"}
__all__ = list(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
