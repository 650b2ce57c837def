"""Synthetic scenes with known geometry: mesh builders and the three named scenes ``tank``, ``pcv``, ``board``.

World frame (all scenes): metres; y points down (gravity), x and z are horizontal. With T_world_rig = I a
rig stands upright at the world origin with its front (+z) towards world +z.

A ``Scene`` is one triangle mesh (per-face material ids) plus analytic spheres, a material table
(``uwkernels.render`` slot layout), a list of objects with their dimensions, and ``facts``: the ground
truth a later measurement is checked against (dimensions, distances, the beam angle, board corners).
Every object has its own material, so a material id identifies the object.

Surface orientation: closed solids have outward winding normals, enclosures (tank, containment) inward
ones; a board's winding normal points out of its printed face (towards -z of the board frame).

Scenes:

- ``tank`` (the UWA360CAM setting): a 10 x 5 x 16 m tank (x in [-5, 5], y in [-2.5, 2.5] with the water
  surface at y = -2.5 and the floor at y = 2.5, z in [-8, 8]) with twelve objects in every direction,
  their surfaces 0.51 m to about 8 m from the origin (walls up to 9.8 m). Path: the rig moves 0.6 m along
  +z while turning 6 degrees about the vertical.
- ``pcv`` (a flooded primary containment vessel in the style of the Fukushima investigation): a vertical
  cylindrical containment (radius 5 m about the line x = 0, z = 0.5), floor y = 2.0, water surface y = -3.0;
  a flat concrete wall with its face on z = 2.4; three pipes; two steel beams of 0.12 x 0.12 m section whose
  axes meet at a vertex V = (-0.4, 0.3, 2.0) at a known angle (default 90 degrees) in the plane z = 2.0;
  debris on the floor. Path: the rig moves 0.3 m along +x while turning 3 degrees about the vertical
  (a lateral pass along the wall, as the investigation robot did).
- ``board``: a chessboard (default 9 x 6 inner corners, 50 mm squares, one square of white margin) in the
  plane z = 0 of the world with its pattern centred on the origin and its printed face towards -z, in a
  plain low-contrast 8 x 6 x 8 m tank. The board frame: origin at inner corner (0, 0), x along the
  corner columns, y along the rows, z into the board. Poses: random rig poses that show the whole board
  to one camera after another (see ``board_poses``), or given ones.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from uwkernels.render import (M_AXIS_X, M_AXIS_Y, M_BACK, M_BASE, M_COLS, M_CONTRAST, M_KIND, M_OCTAVES,
                              M_ORIGIN, M_ROWS, M_SCALE, M_SECOND, M_SEED, M_SQUARE, MAT_CHECKER, MAT_NOISE,
                              MAT_SLOTS, MAT_SOLID)

from ..errors import Uw360Error
from .catalogue import DEFAULT_BEAM_ANGLE_DEG, SCENES  # noqa: F401  (SCENES: part of this module's interface)


# Colours of the chessboard (linear RGB): high contrast with a light margin, grey on the back.
BOARD_LIGHT = (0.92, 0.92, 0.92)
BOARD_DARK = (0.05, 0.05, 0.05)
BOARD_BACK = (0.4, 0.4, 0.4)


# --------------------------------------------------------------------------------------------- materials


@dataclasses.dataclass
class Material:
    """One material. kind: "noise" (procedural solid texture), "checker" (analytic chessboard) or "solid".

    noise: base colour, hue-variation colour ``second``, ``scale`` (features per metre), ``contrast``,
    ``octaves``, ``seed``. checker: light ``base``, dark ``second``, ``back`` colour, square size and inner
    corner counts, the board frame (``origin`` = inner corner (0, 0), unit ``x_axis`` and ``y_axis``, world).
    """

    kind: str
    base: tuple = (0.5, 0.5, 0.5)
    second: tuple = (0.0, 0.0, 0.0)
    scale: float = 8.0
    contrast: float = 0.8
    octaves: int = 5
    seed: int = 0
    square: float = 0.05
    cols: int = 9
    rows: int = 6
    origin: tuple = (0.0, 0.0, 0.0)
    x_axis: tuple = (1.0, 0.0, 0.0)
    y_axis: tuple = (0.0, 1.0, 0.0)
    back: tuple = BOARD_BACK

    def pack(self) -> np.ndarray:
        """The (MAT_SLOTS,) float32 row the render kernels read."""
        kinds = {"noise": MAT_NOISE, "checker": MAT_CHECKER, "solid": MAT_SOLID}
        if self.kind not in kinds:
            raise ValueError(f"unknown material kind {self.kind!r}; known: {', '.join(kinds)}")
        m = np.zeros(MAT_SLOTS, dtype=np.float64)
        m[M_KIND] = kinds[self.kind]
        m[M_BASE:M_BASE + 3] = self.base
        m[M_SECOND:M_SECOND + 3] = self.second
        m[M_SCALE], m[M_CONTRAST], m[M_OCTAVES], m[M_SEED] = self.scale, self.contrast, self.octaves, self.seed
        m[M_SQUARE], m[M_COLS], m[M_ROWS] = self.square, self.cols, self.rows
        m[M_ORIGIN:M_ORIGIN + 3] = self.origin
        m[M_AXIS_X:M_AXIS_X + 3] = self.x_axis
        m[M_AXIS_Y:M_AXIS_Y + 3] = self.y_axis
        m[M_BACK:M_BACK + 3] = self.back
        return m.astype(np.float32)


# ------------------------------------------------------------------------------------------------ scene


@dataclasses.dataclass
class Board:
    """A chessboard: ``cols`` x ``rows`` inner corners, ``square`` metres, ``margin`` metres of light border
    around the squares; T_world_board maps board-frame points (z = 0 on the board) into the world."""

    cols: int = 9
    rows: int = 6
    square: float = 0.05
    margin: float = 0.05
    T_world_board: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(4))

    def corners_board(self) -> np.ndarray:
        """(cols*rows, 3) inner corners in the board frame, row-major: corner k = (k % cols, k // cols)."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel() * self.square, j.ravel() * self.square, np.zeros(i.size)], axis=1)

    def corners_world(self) -> np.ndarray:
        P = self.corners_board()
        return P @ self.T_world_board[:3, :3].T + self.T_world_board[:3, 3]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of the board's surface in the board frame (squares plus margin)."""
        s, m = self.square, self.margin
        return (-s - m, self.cols * s + m, -s - m, self.rows * s + m)

    def to_dict(self) -> dict:
        return {"inner_corners": [self.cols, self.rows], "square_m": self.square, "margin_m": self.margin,
                "T_world_board": self.T_world_board.tolist(),
                "corner_order": "row-major: corner k is (k % cols, k // cols) at (i*square, j*square, 0) in the board frame"}


@dataclasses.dataclass
class Scene:
    """Geometry, materials and ground-truth facts of one scene (world frame, metres; see module docstring)."""

    name: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int32
    face_material: np.ndarray  # (F,) int32
    spheres: np.ndarray  # (S, 4) centre, radius
    sphere_material: np.ndarray  # (S,) int32
    materials: list[Material]
    objects: list[dict]
    facts: dict
    board: Board | None = None
    default_water: str = "clear"

    def material_table(self) -> np.ndarray:
        return np.stack([m.pack() for m in self.materials])

    def object_names(self) -> dict[int, str]:
        """Material id -> object name."""
        return {o["material"]: o["name"] for o in self.objects}


class SceneBuilder:
    """Accumulates triangles, analytic spheres and materials; ``build`` returns the Scene."""

    def __init__(self, name: str):
        self.name = name
        self._vertices: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._face_mat: list[np.ndarray] = []
        self._n_vertices = 0
        self._n_faces = 0
        self.spheres: list[tuple] = []
        self.sphere_material: list[int] = []
        self.materials: list[Material] = []
        self.objects: list[dict] = []

    def _material(self, material: Material) -> int:
        self.materials.append(material)
        return len(self.materials) - 1

    def _add(self, name, kind, vertices, faces, material, facts, orient_about=None, inward=False) -> dict:
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if orient_about is not None:
            # Convex solid: turn every triangle's winding normal away from (or, inward, towards) its centre.
            a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
            n = np.cross(b - a, c - a)
            out = np.einsum("ij,ij->i", n, (a + b + c) / 3.0 - np.asarray(orient_about)) > 0
            flip = out if inward else ~out
            faces[flip] = faces[flip][:, [0, 2, 1]]
        mat = self._material(material)
        self._vertices.append(vertices)
        self._faces.append(faces + self._n_vertices)
        self._face_mat.append(np.full(len(faces), mat, dtype=np.int32))
        obj = {"name": name, "kind": kind, "material": mat, "faces": [self._n_faces, self._n_faces + len(faces)], **facts}
        self._n_vertices += len(vertices)
        self._n_faces += len(faces)
        self.objects.append(obj)
        return obj

    # --- primitives -----------------------------------------------------------------------------------

    def quad(self, name, corners, material: Material, **facts) -> dict:
        """A planar quadrilateral c0 c1 c2 c3 (counter-clockwise seen from its front = winding normal side)."""
        c = np.asarray(corners, dtype=np.float64).reshape(4, 3)
        return self._add(name, "quad", c, [[0, 1, 2], [0, 2, 3]], material,
                         dict(corners=c.tolist(), **facts))

    def box(self, name, centre, size, material: Material, R=None, inward=False, **facts) -> dict:
        """A box of edge lengths size (3,) along the columns of R (world), centred at centre."""
        centre = np.asarray(centre, dtype=np.float64)
        size = np.asarray(size, dtype=np.float64)
        R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        V = centre + (signs * size / 2.0) @ R.T
        # Faces of the unit cube (vertex index = 4*ix + 2*iy + iz); winding fixed by orient_about.
        quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        F = [[q[0], q[1], q[2]] for q in quads] + [[q[0], q[2], q[3]] for q in quads]
        return self._add(name, "box", V, F, material,
                         dict(centre=centre.tolist(), size=size.tolist(), R=R.tolist(), **facts),
                         orient_about=centre, inward=inward)

    def cylinder(self, name, p0, p1, radius, material: Material, segments=48, caps=True, inward=False, **facts) -> dict:
        """A cylinder (pipe) of ``radius`` from p0 to p1 with ``segments`` facets, optionally capped.

        Facets are chords: the surface lies between radius*cos(pi/segments) and radius.
        """
        p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
        axis = p1 - p0
        length = float(np.linalg.norm(axis))
        a = axis / length
        e1 = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(a, e1)
        ang = 2.0 * np.pi * np.arange(segments) / segments
        ring = radius * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
        V = np.concatenate([p0 + ring, p1 + ring, [p0, p1]])
        F = []
        for i in range(segments):
            j = (i + 1) % segments
            F += [[i, j, segments + j], [i, segments + j, segments + i]]
            if caps:
                F += [[2 * segments, j, i], [2 * segments + 1, segments + i, segments + j]]
        obj = self._add(name, "cylinder", V, F, material,
                        dict(p0=p0.tolist(), p1=p1.tolist(), radius=float(radius), length=length, **facts))
        self._orient_cylinder(obj, p0, a, inward)
        return obj

    def _orient_cylinder(self, obj, p0, a, inward):
        # Outward = away from the axis (sides) or along +-axis (caps): orient each face by its centroid
        # offset from the nearest axis point, which is radial on the sides and axial on the caps.
        f0, f1 = obj["faces"]
        faces = self._faces[-1]
        V = np.concatenate(self._vertices)
        tri = V[faces]
        cen = tri.mean(axis=1)
        s = (cen - p0) @ a
        length = obj["length"]
        radial = cen - (p0 + np.outer(s, a))
        outward = np.where((np.abs(s) < 1e-9)[:, None], -a, np.where((np.abs(s - length) < 1e-9)[:, None], a, radial))
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        good = np.einsum("ij,ij->i", n, outward) > 0
        flip = good if inward else ~good
        faces[flip] = faces[flip][:, [0, 2, 1]]

    def sphere(self, name, centre, radius, material: Material, **facts) -> dict:
        """An analytic sphere (exact intersection in the kernel)."""
        mat = self._material(material)
        self.spheres.append((*np.asarray(centre, dtype=np.float64), float(radius)))
        self.sphere_material.append(mat)
        obj = {"name": name, "kind": "sphere", "material": mat, "sphere": len(self.spheres) - 1,
               "centre": list(map(float, centre)), "radius": float(radius), **facts}
        self.objects.append(obj)
        return obj

    def sphere_mesh(self, name, centre, radius, material: Material, n_lon=64, n_lat=32, **facts) -> dict:
        """A triangulated UV sphere with vertices on the sphere (facets lie inside it)."""
        centre = np.asarray(centre, dtype=np.float64)
        th = np.pi * np.arange(1, n_lat) / n_lat
        ph = 2.0 * np.pi * np.arange(n_lon) / n_lon
        T, P = np.meshgrid(th, ph, indexing="ij")
        ring = np.stack([np.sin(T) * np.cos(P), np.cos(T), np.sin(T) * np.sin(P)], axis=-1).reshape(-1, 3)
        V = np.concatenate([[[0.0, 1.0, 0.0]], ring, [[0.0, -1.0, 0.0]]]) * radius + centre
        F = []
        top, bottom = 0, 1 + (n_lat - 1) * n_lon

        def idx(i, j):
            return 1 + i * n_lon + (j % n_lon)

        for j in range(n_lon):
            F.append([top, idx(0, j), idx(0, j + 1)])
            F.append([bottom, idx(n_lat - 2, j + 1), idx(n_lat - 2, j)])
            for i in range(n_lat - 2):
                F += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
        return self._add(name, "sphere_mesh", V, F, material,
                         dict(centre=centre.tolist(), radius=float(radius), n_lon=n_lon, n_lat=n_lat, **facts),
                         orient_about=centre)

    def beam(self, name, start, direction, length, width, height, up, material: Material, **facts) -> dict:
        """A straight beam of rectangular section (width x height, ``height`` along ``up`` made orthogonal to
        the axis) whose axis runs from ``start`` along the unit ``direction`` for ``length``. The box
        reaches half a width behind ``start`` so that two beams starting at one vertex close the corner."""
        start = np.asarray(start, dtype=np.float64)
        d = np.asarray(direction, dtype=np.float64)
        d /= np.linalg.norm(d)
        up = np.asarray(up, dtype=np.float64)
        up = up - (up @ d) * d
        up /= np.linalg.norm(up)
        side = np.cross(up, d)
        back = width / 2.0
        centre = start + d * (length - back) / 2.0
        R = np.column_stack([d, side, up])
        obj = self.box(name, centre, (length + back, width, height), material, R=R)
        obj.update(kind="beam", axis_start=start.tolist(), axis_direction=d.tolist(), axis_length=float(length),
                   section=[float(width), float(height)], **facts)
        return obj

    def build(self, facts: dict, board: Board | None = None, default_water: str = "clear") -> Scene:
        V = np.concatenate(self._vertices) if self._vertices else np.zeros((0, 3))
        F = np.concatenate(self._faces).astype(np.int32) if self._faces else np.zeros((0, 3), np.int32)
        FM = np.concatenate(self._face_mat) if self._face_mat else np.zeros(0, np.int32)
        S = np.asarray(self.spheres, dtype=np.float64).reshape(-1, 4)
        SM = np.asarray(self.sphere_material, dtype=np.int32)
        return Scene(self.name, V, F, FM, S, SM, self.materials, self.objects, facts, board, default_water)


# ------------------------------------------------------------------------------------------------ helpers


def rotation_y(angle_rad: float) -> np.ndarray:
    """Rotation about the world's vertical (y) axis by angle_rad (right-handed)."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rotation_x(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _noise(base, second=(0.04, 0.04, 0.04), scale=8.0, contrast=0.8, seed=0, octaves=5) -> Material:
    return Material("noise", base=tuple(base), second=tuple(second), scale=scale, contrast=contrast,
                    octaves=octaves, seed=seed)


def _enclosure_box(b: SceneBuilder, x, y, z, walls: dict):
    """Six inward-facing quads of the box x0..x1, y0..y1, z0..z1 (y down: y0 is the top), each its own object."""
    (x0, x1), (y0, y1), (z0, z1) = x, y, z
    faces = {
        "surface": ([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]], [0, 1, 0]),
        "floor": ([[x0, y1, z0], [x0, y1, z1], [x1, y1, z1], [x1, y1, z0]], [0, -1, 0]),
        "wall_x_minus": ([[x0, y0, z0], [x0, y0, z1], [x0, y1, z1], [x0, y1, z0]], [1, 0, 0]),
        "wall_x_plus": ([[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]], [-1, 0, 0]),
        "wall_z_minus": ([[x0, y0, z0], [x0, y1, z0], [x1, y1, z0], [x1, y0, z0]], [0, 0, 1]),
        "wall_z_plus": ([[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], [0, 0, -1]),
    }
    for key, (corners, inward_normal) in faces.items():
        c = np.asarray(corners, dtype=np.float64)
        n = np.cross(c[1] - c[0], c[2] - c[0])
        if n @ np.asarray(inward_normal, dtype=np.float64) < 0:
            c = c[[0, 3, 2, 1]]
        b.quad(key, c, walls[key], inward_normal=inward_normal)


# --------------------------------------------------------------------------------------------------- tank

TANK_X = (-5.0, 5.0)
TANK_Y = (-2.5, 2.5)  # water surface at y = -2.5, floor at y = 2.5
TANK_Z = (-8.0, 8.0)
TANK_PATH_LENGTH_M = 0.6
TANK_PATH_YAW_DEG = 6.0


def tank() -> Scene:
    """The UWA360CAM-style tank (dimensions in the module docstring and in ``facts``)."""
    b = SceneBuilder("tank")
    walls = {
        "surface": _noise((0.75, 0.85, 0.9), (0.05, 0.05, 0.05), scale=1.5, contrast=0.25, seed=11),
        "floor": _noise((0.62, 0.55, 0.42), (0.08, 0.06, 0.03), scale=4.0, contrast=0.9, seed=12),
        "wall_x_minus": _noise((0.45, 0.5, 0.55), (0.06, 0.05, 0.08), scale=3.0, contrast=0.9, seed=13),
        "wall_x_plus": _noise((0.55, 0.5, 0.45), (0.08, 0.06, 0.05), scale=3.0, contrast=0.9, seed=14),
        "wall_z_minus": _noise((0.5, 0.55, 0.48), (0.05, 0.08, 0.05), scale=3.0, contrast=0.9, seed=15),
        "wall_z_plus": _noise((0.58, 0.52, 0.55), (0.07, 0.05, 0.07), scale=3.0, contrast=0.9, seed=16),
    }
    _enclosure_box(b, TANK_X, TANK_Y, TANK_Z, walls)
    y_top, y_floor = TANK_Y
    b.sphere("near_sphere", (0.5, 0.25, 0.35), 0.15, _noise((0.85, 0.35, 0.3), (0.1, 0.05, 0.02), 14.0, 0.9, 21))
    b.box("crate", (-1.0, 0.6, 1.2), (0.5, 0.5, 0.5), _noise((0.7, 0.55, 0.3), (0.06, 0.05, 0.0), 10.0, 0.9, 22),
          R=rotation_y(math.radians(20.0)))
    b.cylinder("pillar", (1.5, y_top, 2.0), (1.5, y_floor, 2.0), 0.2,
               _noise((0.35, 0.55, 0.75), (0.03, 0.06, 0.1), 9.0, 0.9, 23), caps=False)
    b.cylinder("floor_pipe", (-4.0, y_floor - 0.25, 4.0), (4.0, y_floor - 0.25, 4.0), 0.25,
               _noise((0.3, 0.65, 0.4), (0.03, 0.08, 0.04), 6.0, 0.9, 24))
    b.sphere("big_sphere", (-2.5, 0.5, -3.0), 0.6, _noise((0.8, 0.75, 0.3), (0.1, 0.1, 0.0), 6.0, 0.9, 25))
    b.box("block", (1.8, 1.5, -2.5), (1.2, 1.0, 0.8), _noise((0.6, 0.4, 0.65), (0.08, 0.03, 0.1), 7.0, 0.9, 26),
          R=rotation_y(math.radians(-15.0)))
    b.sphere("float_sphere", (0.2, -1.2, -1.0), 0.3, _noise((0.9, 0.6, 0.2), (0.05, 0.05, 0.0), 10.0, 0.9, 27))
    b.box("far_box", (-3.5, 1.5, 6.5), (1.5, 2.0, 1.5), _noise((0.4, 0.7, 0.7), (0.03, 0.1, 0.1), 4.0, 0.9, 28))
    b.cylinder("far_column", (3.8, y_top, -6.5), (3.8, y_floor, -6.5), 0.4,
               _noise((0.75, 0.45, 0.45), (0.08, 0.03, 0.03), 5.0, 0.9, 29), caps=False)
    b.box("tilted_box", (-2.2, -0.2, 0.3), (0.8, 0.8, 0.8), _noise((0.45, 0.75, 0.35), (0.05, 0.1, 0.03), 8.0, 0.9, 30),
          R=rotation_y(math.radians(35.0)) @ rotation_x(math.radians(10.0)))
    b.cylinder("diagonal_pipe", (0.8, 1.5, -0.8), (2.8, -0.5, -1.5), 0.12,
               _noise((0.8, 0.8, 0.8), (0.05, 0.05, 0.05), 12.0, 0.9, 31))
    b.box("low_box", (-0.3, 0.9, -0.6), (0.3, 0.3, 0.3), _noise((0.3, 0.4, 0.85), (0.03, 0.03, 0.1), 16.0, 0.9, 32),
          R=rotation_y(math.radians(45.0)))
    facts = {
        "tank_x_m": list(TANK_X), "tank_y_m": list(TANK_Y), "tank_z_m": list(TANK_Z),
        "water_surface_y_m": TANK_Y[0], "floor_y_m": TANK_Y[1],
        "path": f"rig at (0, 0, 0.6 s), rotated {TANK_PATH_YAW_DEG} s degrees about world y, s = frame/(frames-1)",
    }
    return _with_distances(b.build(facts, default_water="clear"))


def _with_distances(scene: Scene) -> Scene:
    """Add each object's nearest-surface distance from the world origin (the first rig pose) to its entry."""
    V = scene.vertices
    for o in scene.objects:
        if o["kind"] == "sphere":
            dist = np.linalg.norm(o["centre"]) - o["radius"]
        else:
            f0, f1 = o["faces"]
            dist = _nearest_on_triangles(V[scene.faces[f0:f1]])
        o["distance_from_origin_m"] = round(float(dist), 4)
    return scene


def _nearest_on_triangles(tri: np.ndarray) -> float:
    """Smallest distance from the origin to a set of triangles (T, 3, 3): the closest point of each
    triangle's plane when it projects inside, else the closest point of its edges."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    h = np.einsum("ij,ij->i", a, n)
    p = h[:, None] * n
    # Barycentric test of the projected origin.
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    inside = (v >= 0) & (w >= 0) & (v + w <= 1)
    best = np.where(inside, np.abs(h), np.inf)
    for p0, p1 in ((a, b), (b, c), (c, a)):
        e = p1 - p0
        t = np.clip(-np.einsum("ij,ij->i", p0, e) / (e * e).sum(1), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p0 + t[:, None] * e, axis=1))
    return float(best.min())


def tank_path(s: float) -> np.ndarray:
    """T_world_rig at path parameter s in [0, 1]."""
    return pose(rotation_y(math.radians(TANK_PATH_YAW_DEG * s)), (0.0, 0.0, TANK_PATH_LENGTH_M * s))


# ---------------------------------------------------------------------------------------------------- pcv

PCV_RADIUS_M = 5.0
PCV_AXIS_XZ = (0.0, 0.5)
PCV_FLOOR_Y, PCV_SURFACE_Y = 2.0, -3.0
PCV_WALL_Z = 2.4  # the wall's face
PCV_WALL_THICKNESS_M = 0.5
PCV_WALL_X = (-3.0, 3.0)
PCV_BEAM_VERTEX = (-0.4, 0.3, 2.0)
PCV_BEAM_SECTION_M = 0.12
PCV_BEAM_A_LENGTH_M = 0.9
PCV_BEAM_B_LENGTH_M = 0.8
PCV_PATH_LENGTH_M = 0.3
PCV_PATH_YAW_DEG = 3.0


def pcv(beam_angle_deg: float = DEFAULT_BEAM_ANGLE_DEG) -> Scene:
    """The flooded containment. Beam A runs along +x from the vertex; beam B leaves the vertex at
    ``beam_angle_deg`` from A, turning from +x towards up (-y), both in the plane z = 2.0."""
    if not 10.0 <= beam_angle_deg <= 170.0:
        raise Uw360Error(f"beam angle must be between 10 and 170 degrees, got {beam_angle_deg}")
    b = SceneBuilder("pcv")
    cx, cz = PCV_AXIS_XZ
    b.cylinder("containment", (cx, PCV_SURFACE_Y, cz), (cx, PCV_FLOOR_Y, cz), PCV_RADIUS_M,
               _noise((0.5, 0.48, 0.42), (0.06, 0.05, 0.03), 2.5, 0.9, 41), segments=128, caps=False, inward=True)
    span = PCV_RADIUS_M + 1.0
    b.quad("floor", [[-span, PCV_FLOOR_Y, -span], [-span, PCV_FLOOR_Y, span], [span, PCV_FLOOR_Y, span],
                     [span, PCV_FLOOR_Y, -span]], _noise((0.42, 0.38, 0.3), (0.06, 0.05, 0.02), 5.0, 1.0, 42))
    b.quad("water_surface", [[-span, PCV_SURFACE_Y, -span], [span, PCV_SURFACE_Y, -span], [span, PCV_SURFACE_Y, span],
                             [-span, PCV_SURFACE_Y, span]], _noise((0.6, 0.7, 0.7), (0.03, 0.03, 0.03), 1.5, 0.3, 43))
    wall_height = PCV_FLOOR_Y - PCV_SURFACE_Y
    b.box("wall", ((PCV_WALL_X[0] + PCV_WALL_X[1]) / 2, (PCV_FLOOR_Y + PCV_SURFACE_Y) / 2,
                   PCV_WALL_Z + PCV_WALL_THICKNESS_M / 2),
          (PCV_WALL_X[1] - PCV_WALL_X[0], wall_height, PCV_WALL_THICKNESS_M),
          _noise((0.62, 0.6, 0.56), (0.04, 0.04, 0.04), 6.0, 0.9, 44), plane_z_m=PCV_WALL_Z, normal=[0, 0, -1])
    pipe = _noise((0.55, 0.6, 0.5), (0.05, 0.06, 0.03), 9.0, 0.9, 45)
    b.cylinder("pipe_upper", (-3.0, -0.3, 2.25), (3.0, -0.3, 2.25), 0.10, pipe)
    b.cylinder("pipe_lower", (-3.0, 0.58, 2.3), (3.0, 0.58, 2.3), 0.06,
               _noise((0.5, 0.52, 0.6), (0.04, 0.04, 0.08), 12.0, 0.9, 46))
    b.cylinder("pipe_vertical", (0.9, PCV_SURFACE_Y, 2.2), (0.9, PCV_FLOOR_Y, 2.2), 0.08,
               _noise((0.6, 0.55, 0.45), (0.06, 0.05, 0.03), 10.0, 0.9, 47), caps=False)
    angle = math.radians(beam_angle_deg)
    a_dir = np.array([1.0, 0.0, 0.0])
    b_dir = np.array([math.cos(angle), -math.sin(angle), 0.0])
    steel = dict(width=PCV_BEAM_SECTION_M, height=PCV_BEAM_SECTION_M, up=(0.0, 0.0, -1.0))
    b.beam("beam_a", PCV_BEAM_VERTEX, a_dir, PCV_BEAM_A_LENGTH_M,
           material=_noise((0.7, 0.4, 0.22), (0.08, 0.04, 0.0), 14.0, 0.9, 48), **steel)
    b.beam("beam_b", PCV_BEAM_VERTEX, b_dir, PCV_BEAM_B_LENGTH_M,
           material=_noise((0.65, 0.45, 0.25), (0.08, 0.05, 0.0), 14.0, 0.9, 49), **steel)
    debris = _noise((0.45, 0.42, 0.38), (0.06, 0.05, 0.04), 10.0, 1.0, 50)
    rng = np.random.default_rng(7)  # fixed: the debris layout is part of the scene's definition
    for i in range(8):
        size = rng.uniform(0.1, 0.4, 3)
        c = (rng.uniform(-2.0, 2.0), PCV_FLOOR_Y - size[1] / 2, rng.uniform(0.8, 2.2))
        b.box(f"debris_{i}", c, size, dataclasses.replace(debris, seed=50 + i), R=rotation_y(rng.uniform(0, np.pi)))
    b.sphere("debris_ball", (1.4, PCV_FLOOR_Y - 0.25, 1.6), 0.25, _noise((0.5, 0.45, 0.35), (0.05, 0.05, 0.02), 12.0, 1.0, 60))
    facts = {
        "containment_radius_m": PCV_RADIUS_M, "containment_axis_xz_m": list(PCV_AXIS_XZ),
        "floor_y_m": PCV_FLOOR_Y, "water_surface_y_m": PCV_SURFACE_Y,
        "wall_plane": {"point": [0.0, 0.0, PCV_WALL_Z], "normal": [0.0, 0.0, -1.0]},
        "beam_angle_deg": float(beam_angle_deg),
        "beam_vertex_m": list(PCV_BEAM_VERTEX),
        "beam_a_direction": a_dir.tolist(), "beam_b_direction": b_dir.tolist(),
        "beam_section_m": [PCV_BEAM_SECTION_M, PCV_BEAM_SECTION_M],
        "beam_lengths_m": [PCV_BEAM_A_LENGTH_M, PCV_BEAM_B_LENGTH_M],
        "beam_plane_z_m": PCV_BEAM_VERTEX[2],
        "beam_note": "axes are the beams' centre lines; their front faces lie on z = 1.94 m",
        "path": f"rig at ({PCV_PATH_LENGTH_M} s, 0, 0), rotated {PCV_PATH_YAW_DEG} s degrees about world y, s = frame/(frames-1)",
    }
    return _with_distances(b.build(facts, default_water="coastal"))


def pcv_path(s: float) -> np.ndarray:
    return pose(rotation_y(math.radians(PCV_PATH_YAW_DEG * s)), (PCV_PATH_LENGTH_M * s, 0.0, 0.0))


# -------------------------------------------------------------------------------------------------- board

BOARD_TANK = ((-4.0, 4.0), (-3.0, 3.0), (-4.0, 4.0))


def board(cols: int = 9, rows: int = 6, square: float = 0.05, margin: float | None = None,
          backdrop: str = "tank") -> Scene:
    """A chessboard centred on the world origin in the plane z = 0, printed face towards -z.

    backdrop: "tank" (low-contrast textured walls, so no false corners) or "plain" (uniform grey walls,
    cheapest to render).
    """
    if cols < 2 or rows < 2 or square <= 0:
        raise Uw360Error(f"a chessboard needs at least 2 x 2 inner corners and a square > 0, got {cols} x {rows}, {square}")
    margin = square if margin is None else margin
    origin = np.array([-(cols - 1) * square / 2.0, -(rows - 1) * square / 2.0, 0.0])
    spec = Board(cols, rows, square, margin, pose(np.eye(3), origin))
    b = SceneBuilder("board")
    if backdrop == "plain":
        walls = {k: Material("solid", base=(0.35, 0.4, 0.42)) for k in
                 ("surface", "floor", "wall_x_minus", "wall_x_plus", "wall_z_minus", "wall_z_plus")}
    elif backdrop == "tank":
        walls = {k: _noise((0.38, 0.42, 0.45), (0.02, 0.02, 0.02), scale=2.0, contrast=0.25, seed=70 + i, octaves=4)
                 for i, k in enumerate(("surface", "floor", "wall_x_minus", "wall_x_plus", "wall_z_minus", "wall_z_plus"))}
    else:
        raise Uw360Error(f"unknown board backdrop {backdrop!r}; known: tank, plain")
    _enclosure_box(b, *BOARD_TANK, walls)
    x0, x1, y0, y1 = spec.extent
    # Printed face towards -z: counter-clockwise seen from -z.
    corners = np.array([[x0, y0, 0.0], [x0, y1, 0.0], [x1, y1, 0.0], [x1, y0, 0.0]]) + origin
    checker = Material("checker", base=BOARD_LIGHT, second=BOARD_DARK, back=BOARD_BACK, square=square,
                       cols=cols, rows=rows, origin=tuple(origin))
    b.quad("board", corners, checker, inner_corners=[cols, rows], square_m=square)
    facts = {"board": spec.to_dict(), "tank_x_m": list(BOARD_TANK[0]), "tank_y_m": list(BOARD_TANK[1]),
             "tank_z_m": list(BOARD_TANK[2])}
    return b.build(facts, board=spec, default_water="clear")


def board_poses(scene: Scene, rig, frames: int, seed: int = 0, distance_m: tuple | None = None,
                max_tilt_deg: float = 40.0, max_roll_deg: float = 30.0) -> list[np.ndarray]:
    """Random T_world_rig poses that show the whole board (every inner corner projects inside the image and
    the camera's domain) to camera ``frame % len(rig)``.

    The board's centre stands at a random distance along the water ray of a random pixel of the central
    60 % of the image (distance_m = (lo, hi); default 1.3 to 2.6 pattern diagonals, kept within 0.4 to
    2.5 m), facing the camera, tilted up to ``max_tilt_deg`` about its x and y axes and rolled up to
    ``max_roll_deg`` about its normal. Deterministic for a seed.
    """
    if scene.board is None:
        raise Uw360Error(f"scene {scene.name!r} has no board")
    spec = scene.board
    rng = np.random.default_rng(seed)
    diag = math.hypot(spec.cols * spec.square, spec.rows * spec.square)
    lo, hi = distance_m if distance_m is not None else (max(0.4, 1.3 * diag), min(2.5, 2.6 * diag))
    P_board = spec.corners_board()
    centre_board = P_board.mean(axis=0)
    poses = []
    for frame in range(frames):
        cam = rig.cameras[frame % len(rig)]
        for attempt in range(2000):
            # A viewing direction: a pixel in the central part of the image, unprojected (water ray).
            shrink = 0.6 if attempt < 1000 else 0.3
            uv = np.array([[cam.width / 2 + (rng.uniform() - 0.5) * shrink * cam.width,
                            cam.height / 2 + (rng.uniform() - 0.5) * shrink * cam.height]])
            o, d, ok = cam.unproject(uv)
            if not ok[0]:
                continue
            dist = rng.uniform(lo, hi)
            centre_cam = o[0] + dist * d[0]
            z = d[0] / np.linalg.norm(d[0])  # board z (into the board) along the viewing direction
            x = np.cross([0.0, 1.0, 0.0], z)
            if np.linalg.norm(x) < 1e-6:
                x = np.array([1.0, 0.0, 0.0])
            x /= np.linalg.norm(x)
            y = np.cross(z, x)
            R_facing = np.column_stack([x, y, z])
            tilt = rotation_x(math.radians(rng.uniform(-max_tilt_deg, max_tilt_deg))) @ \
                rotation_y(math.radians(rng.uniform(-max_tilt_deg, max_tilt_deg))) @ \
                rotation_z(math.radians(rng.uniform(-max_roll_deg, max_roll_deg)))
            R_cam_board = R_facing @ tilt
            t_cam_board = centre_cam - R_cam_board @ centre_board
            T_cam_board = pose(R_cam_board, t_cam_board)
            P_cam = P_board @ R_cam_board.T + t_cam_board
            uv_c, ok_c = cam.project(P_cam)
            margin_px = 0.03 * min(cam.width, cam.height)
            inside = ok_c & (uv_c[:, 0] > margin_px) & (uv_c[:, 0] < cam.width - 1 - margin_px) & \
                (uv_c[:, 1] > margin_px) & (uv_c[:, 1] < cam.height - 1 - margin_px)
            if not inside.all():
                continue
            T_world_cam = spec.T_world_board @ np.linalg.inv(T_cam_board)
            poses.append(T_world_cam @ np.linalg.inv(cam.T_rig_cam))
            break
        else:
            raise Uw360Error(f"could not place the board fully in view of camera {cam.name!r}; "
                             "try a smaller board (--board-square) or a wider camera")
    return poses


# ------------------------------------------------------------------------------------------------ lookup


def make_scene(name: str, *, beam_angle_deg: float = DEFAULT_BEAM_ANGLE_DEG, board_cols: int = 9,
               board_rows: int = 6, board_square: float = 0.05) -> Scene:
    if name == "tank":
        return tank()
    if name == "pcv":
        return pcv(beam_angle_deg)
    if name == "board":
        return board(board_cols, board_rows, board_square)
    raise Uw360Error(f"unknown scene {name!r}; scenes: {', '.join(SCENES)}")


def default_poses(scene: Scene, rig, frames: int, seed: int = 0) -> list[np.ndarray]:
    """The scene's own sequence of T_world_rig (module docstring): a path for tank and pcv, random board
    views for board. Frame i of N sits at s = i/(N-1) along the path (s = 0 for one frame)."""
    if frames < 1:
        raise Uw360Error(f"frames must be >= 1, got {frames}")
    if scene.name == "board" or scene.board is not None:
        return board_poses(scene, rig, frames, seed)
    path = {"tank": tank_path, "pcv": pcv_path}.get(scene.name)
    if path is None:
        return [np.eye(4) for _ in range(frames)]
    return [path(i / (frames - 1) if frames > 1 else 0.0) for i in range(frames)]
