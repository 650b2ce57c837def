"""Reconstruction outputs: point clouds as PLY (``pipeline.ply``), camera poses and reports as JSON.

poses JSON (``write_poses``)::

    {"uw360_poses": 1, "convention": "...", "metric_scale": true, "calibration": "<rig source>",
     "camera": "cam0", "frames": [{"frame": 0, "image": "a.png", "T_world_cam": [[4x4]]}, ...]}

The world frame is the first camera's frame (x right, y down, z forward), metres when metric_scale is
true, else units of the first baseline.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ..errors import FormatError

POSES_VERSION = 1


def write_cloud(path, points, colors=None, sigma=None) -> Path:
    """A binary PLY of points (N,3) metres, colours (N,3) uint8 and, when given, a per-point ``sigma``
    property (metres: the standard deviation of the point along its worst direction)."""
    from ..ply import write_ply

    extra = None if sigma is None else {"sigma": np.asarray(sigma, dtype=np.float32)}
    try:
        return write_ply(path, points, colors, extra)
    except OSError as exc:
        raise FormatError(path, f"cannot write the point cloud: {exc.strerror or exc}") from None


def read_cloud(path) -> dict:
    from ..ply import read_ply

    return read_ply(path)


def _clean(obj):
    """JSON-safe copy: NumPy values to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def write_json(path, doc) -> Path:
    path = Path(path)
    text = json.dumps(_clean(doc), indent=2)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n", encoding="utf-8")
    except OSError as exc:
        raise FormatError(path, f"cannot write: {exc.strerror or exc}") from None
    return path


def write_poses(path, T_world_cam, images=None, metric_scale: bool = True, calibration: str | None = None,
                camera: str | None = None, extra: dict | None = None) -> Path:
    """Write camera poses (list of 4x4 camera -> world) as poses JSON (module docstring)."""
    frames = []
    for i, T in enumerate(T_world_cam):
        entry = {"frame": i, "T_world_cam": None if T is None else np.asarray(T, dtype=np.float64).tolist()}
        if images is not None:
            entry["image"] = str(images[i])
        frames.append(entry)
    doc = {"uw360_poses": POSES_VERSION,
           "convention": "T_world_cam maps camera coordinates into the world frame (the first camera's frame); "
                         "camera x right, y down, z forward",
           "units": "metres" if metric_scale else "units of the first baseline (metric scale not observed)",
           "metric_scale": bool(metric_scale), "calibration": calibration, "camera": camera, "frames": frames}
    if extra:
        doc.update(extra)
    return write_json(path, doc)


def read_poses(path) -> list:
    """The T_world_cam (4x4 arrays, None for unregistered frames) of a poses JSON file."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise FormatError(path, f"cannot read poses JSON: {exc}") from None
    if doc.get("uw360_poses") != POSES_VERSION:
        raise FormatError(path, "not a uw360 poses file (missing 'uw360_poses': 1)")
    return [None if f["T_world_cam"] is None else np.array(f["T_world_cam"], dtype=np.float64) for f in doc["frames"]]
