"""PLY point clouds (binary little-endian; opens in CloudCompare and MeshLab)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_ply(path, points, colors=None, extra: dict | None = None) -> Path:
    """points (N,3) float (metres), colors (N,3) uint8 RGB, extra {name: (N,) float32 per-point values}."""
    path = Path(path)
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
    n = len(pts)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for name in (extra or {}):
        fields.append((name, "<f4"))
    data = np.empty(n, dtype=fields)
    data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        data["red"], data["green"], data["blue"] = c[:, 0], c[:, 1], c[:, 2]
    for name, values in (extra or {}).items():
        data[name] = np.asarray(values, dtype=np.float32).reshape(-1)
    types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {types[t]} {name}" for name, t in fields]
    header.append("end_header")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())
    return path


def read_ply(path) -> dict:
    """Read back a PLY written by write_ply: {"points": (N,3), "colors": (N,3) or None, name: (N,)}."""
    path = Path(path)
    with open(path, "rb") as f:
        raw = f.read()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    lines = raw[:end].decode("ascii").splitlines()
    n = 0
    fields = []
    for line in lines:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[:1] == ["property"]:
            fields.append((parts[2], "<f4" if parts[1] == "float" else "u1"))
    data = np.frombuffer(raw[end + len(b"end_header\n"):], dtype=fields, count=n)
    out = {"points": np.stack([data["x"], data["y"], data["z"]], axis=1)}
    names = {f[0] for f in fields}
    out["colors"] = np.stack([data["red"], data["green"], data["blue"]], axis=1) if "red" in names else None
    for name, _ in fields:
        if name not in ("x", "y", "z", "red", "green", "blue"):
            out[name] = np.array(data[name])
    return out
