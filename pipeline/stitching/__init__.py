"""Sphere-sweep 360-degree stitching (UWA360CAM section IV.C), refraction-aware.

``Stitcher(rig, StitchConfig(...), device).build()`` computes the plan once per calibration (reference
grids, camera selection, sweep grids, blend weights, all resident on the device); calling it with a
stacked uint8 frame array runs the fixed per-frame kernel sequence and returns device arrays.
"""

from ..lazy import lazy_exports

__all__ = ["StitchConfig", "StitchOutput", "Stitcher"]
__getattr__ = lazy_exports(__name__, dict.fromkeys(__all__, "stitcher"))
