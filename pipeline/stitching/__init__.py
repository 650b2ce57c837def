"""Sphere-sweep 360-degree stitching (UWA360CAM section IV.C), refraction-aware.

``Stitcher(rig, StitchConfig(...), device).build()`` computes the plan once per calibration (reference
grids, camera selection, sweep grids, blend weights, all resident on the device); calling it with a
stacked uint8 frame array runs the fixed per-frame kernel sequence and returns device arrays.
"""

__all__ = ["StitchConfig", "StitchOutput", "Stitcher"]


def __getattr__(name):
    # Imported on first use, so that the commands' option parsing (stitching.options) imports no Warp.
    if name in __all__:
        from . import stitcher

        return getattr(stitcher, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
