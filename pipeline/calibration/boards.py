"""Calibration boards: the SPEC strings of ``uw360 calibrate --board`` and each board's corner geometry.

SPEC forms (lengths in metres):

- ``chessboard:COLSxROWS:SQUARE`` -- COLS x ROWS *inner* corners (OpenCV's pattern size), squares of side
  SQUARE. Example: ``chessboard:9x6:0.02``.
- ``charuco:COLSxROWS:SQUARE:MARKER[:DICT]`` -- a ChArUco board of COLS x ROWS *squares* (OpenCV's
  ``cv2.aruco.CharucoBoard`` size), square side SQUARE, marker side MARKER, ArUco dictionary DICT
  (default ``DICT_4X4_50``; any ``cv2.aruco.DICT_*`` name). Its (COLS-1) x (ROWS-1) inner corners are the
  calibration points, with OpenCV's ChArUco ids.
- ``aprilgrid:COLSxROWS:TAG:SPACING[:FAMILY]`` -- a Kalibr AprilGrid of COLS x ROWS tags of side TAG and
  gap SPACING*TAG between tags (Kalibr's tagCols, tagRows, tagSize, tagSpacing), tag family FAMILY
  (default ``36h11``; also 16h5, 25h9, 36h10). Example: ``aprilgrid:6x6:0.088:0.3``.

Board frame: the board plane is z = 0. Chessboard and ChArUco points follow OpenCV (x along a row of the
pattern, y down the rows, origin at the first corner). AprilGrid points follow Kalibr: tag i sits in
column i % COLS and row i // COLS counted from the bottom of the printed grid, x right, y up; its corners
get ids 4*i + k with k = 0 bottom-left, 1 bottom-right, 2 top-right, 3 top-left (in print).

A ``Board`` gives ``object_points`` (N, 3) float64 indexed by corner id, ``lines`` (lists of ids on one
straight line of the board, used by the focal-length initialisation), and ``symmetries``: permutations
``p`` of the ids under which the board's geometry maps onto itself (a chessboard looks the same turned half
a turn), so that observations whose corner order is ambiguous can be made consistent across cameras.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np

from ..errors import CalibrationError

KINDS = ("chessboard", "charuco", "aprilgrid")
DEFAULT_CHARUCO_DICT = "DICT_4X4_50"
DEFAULT_APRILTAG_FAMILY = "36h11"
APRILTAG_FAMILIES = {"16h5": "DICT_APRILTAG_16h5", "25h9": "DICT_APRILTAG_25h9",
                     "36h10": "DICT_APRILTAG_36h10", "36h11": "DICT_APRILTAG_36h11"}
# Boards beyond this size are almost certainly given in millimetres instead of metres.
MAX_PLAUSIBLE_SQUARE_M = 2.0

SPEC_HELP = (
    "chessboard:COLSxROWS:SQUARE (inner corners, metres; e.g. chessboard:9x6:0.02), "
    "charuco:COLSxROWS:SQUARE:MARKER[:DICT] (squares; e.g. charuco:8x11:0.03:0.022:DICT_4X4_50), "
    "aprilgrid:COLSxROWS:TAG:SPACING[:FAMILY] (Kalibr; e.g. aprilgrid:6x6:0.088:0.3)"
)


@dataclasses.dataclass
class Board:
    """A planar calibration board. object_points: (N, 3) float64 in the board frame (metres), row = id."""

    kind: str
    spec: str
    cols: int
    rows: int
    square: float  # chessboard / ChArUco square side, or AprilGrid tag side (m)
    object_points: np.ndarray
    lines: list
    symmetries: list
    marker: float | None = None  # ChArUco marker side (m)
    spacing: float | None = None  # AprilGrid gap / tag side
    dictionary: str | None = None  # cv2.aruco dictionary name (ChArUco, AprilGrid)

    @property
    def n_points(self) -> int:
        return int(self.object_points.shape[0])

    @property
    def has_ids(self) -> bool:
        """True when detections carry marker ids (partly visible boards count)."""
        return self.kind in ("charuco", "aprilgrid")

    @property
    def extent(self) -> float:
        """Diagonal of the board's corner set (m)."""
        P = self.object_points
        return float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))

    def aruco_dictionary(self):
        import cv2

        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_charuco_board(self):
        """The matching ``cv2.aruco.CharucoBoard`` (ChArUco boards only)."""
        import cv2

        if self.kind != "charuco":
            raise CalibrationError(f"board {self.spec!r} is not a ChArUco board")
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker, self.aruco_dictionary())

    def to_dict(self) -> dict:
        d = {"kind": self.kind, "spec": self.spec, "cols": self.cols, "rows": self.rows, "square_m": self.square,
             "points": self.n_points}
        if self.marker is not None:
            d["marker_m"] = self.marker
        if self.spacing is not None:
            d["spacing"] = self.spacing
        if self.dictionary is not None:
            d["dictionary"] = self.dictionary
        return d


def _bad(spec: str, problem: str) -> CalibrationError:
    return CalibrationError(f"board spec {spec!r}: {problem}; expected one of: {SPEC_HELP}")


def _size(spec: str, text: str, what: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise _bad(spec, f"{what} must read COLSxROWS (e.g. 9x6), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _length(spec: str, text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _bad(spec, f"{what} must be a number in metres, got {text!r}") from None
    if not math.isfinite(value) or value <= 0.0:
        raise _bad(spec, f"{what} must be > 0, got {value}")
    if value > MAX_PLAUSIBLE_SQUARE_M:
        raise _bad(spec, f"{what} = {value} m is implausibly large (lengths are in metres, not millimetres)")
    return value


def parse_board(spec: str) -> Board:
    """Parse a board SPEC (see the module docstring) into a Board. Raises CalibrationError on bad input."""
    if not isinstance(spec, str) or not spec.strip():
        raise _bad(str(spec), "empty")
    parts = spec.strip().split(":")
    kind = parts[0].lower()
    if kind not in KINDS:
        raise _bad(spec, f"unknown board kind {parts[0]!r} (known: {', '.join(KINDS)})")
    if kind == "chessboard":
        if len(parts) != 3:
            raise _bad(spec, "a chessboard takes COLSxROWS and SQUARE")
        cols, rows = _size(spec, parts[1], "the inner-corner count")
        if cols < 2 or rows < 2:
            raise _bad(spec, f"a chessboard needs at least 2x2 inner corners, got {cols}x{rows}")
        return chessboard(cols, rows, _length(spec, parts[2], "the square size"), spec)
    if kind == "charuco":
        if len(parts) not in (4, 5):
            raise _bad(spec, "a ChArUco board takes COLSxROWS, SQUARE, MARKER and optionally DICT")
        cols, rows = _size(spec, parts[1], "the square count")
        if cols < 3 or rows < 3:
            raise _bad(spec, f"a ChArUco board needs at least 3x3 squares, got {cols}x{rows}")
        square = _length(spec, parts[2], "the square size")
        marker = _length(spec, parts[3], "the marker size")
        if marker >= square:
            raise _bad(spec, f"the marker ({marker} m) must be smaller than the square ({square} m)")
        dictionary = parts[4].upper() if len(parts) == 5 else DEFAULT_CHARUCO_DICT
        _check_dictionary(spec, dictionary)
        return charuco(cols, rows, square, marker, dictionary, spec)
    if len(parts) not in (4, 5):
        raise _bad(spec, "an AprilGrid takes COLSxROWS, TAG, SPACING and optionally FAMILY")
    cols, rows = _size(spec, parts[1], "the tag count")
    if cols < 1 or rows < 1:
        raise _bad(spec, f"an AprilGrid needs at least one tag, got {cols}x{rows}")
    tag = _length(spec, parts[2], "the tag size")
    try:
        spacing = float(parts[3])
    except ValueError:
        raise _bad(spec, f"SPACING must be a ratio (gap / tag size, e.g. 0.3), got {parts[3]!r}") from None
    if not math.isfinite(spacing) or not 0.0 < spacing < 10.0:
        raise _bad(spec, f"SPACING must be a ratio in (0, 10) (gap / tag size), got {spacing}")
    family = parts[4].lower().removeprefix("tag") if len(parts) == 5 else DEFAULT_APRILTAG_FAMILY
    if family not in APRILTAG_FAMILIES:
        raise _bad(spec, f"unknown AprilTag family {parts[4]!r} (known: {', '.join(APRILTAG_FAMILIES)})")
    return aprilgrid(cols, rows, tag, spacing, family, spec)


def _check_dictionary(spec: str, name: str) -> None:
    import cv2

    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise _bad(spec, f"unknown ArUco dictionary {name!r} (use a cv2.aruco DICT_* name such as DICT_4X4_50)")


def _grid_lines(cols: int, rows: int) -> list:
    ids = np.arange(cols * rows).reshape(rows, cols)
    return [ids[r] for r in range(rows)] + [ids[:, c] for c in range(cols)]


def _grid_symmetries(cols: int, rows: int) -> list:
    """Id permutations of a cols x rows point grid that are rigid motions in the plane (half turn; quarter
    turns when square)."""
    ids = np.arange(cols * rows).reshape(rows, cols)
    perms = [ids.reshape(-1), ids[::-1, ::-1].reshape(-1)]
    if cols == rows:
        perms += [np.rot90(ids, 1).reshape(-1), np.rot90(ids, 3).reshape(-1)]
    return [np.asarray(p) for p in perms]


def chessboard(cols: int, rows: int, square: float, spec: str | None = None) -> Board:
    """A chessboard of cols x rows inner corners; id = row*cols + col at (col*square, row*square, 0)."""
    c, r = np.meshgrid(np.arange(cols), np.arange(rows))
    P = np.column_stack([c.reshape(-1) * square, r.reshape(-1) * square, np.zeros(cols * rows)])
    return Board("chessboard", spec or f"chessboard:{cols}x{rows}:{square}", cols, rows, float(square), P,
                 _grid_lines(cols, rows), _grid_symmetries(cols, rows))


def charuco(cols: int, rows: int, square: float, marker: float, dictionary: str = DEFAULT_CHARUCO_DICT,
            spec: str | None = None) -> Board:
    """A ChArUco board of cols x rows squares; its (cols-1)(rows-1) inner corners with OpenCV's ids."""
    import cv2

    cv_board = cv2.aruco.CharucoBoard((cols, rows), square, marker,
                                      cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)))
    P = np.asarray(cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
    # Ids are unique: the markers fix the orientation, so no symmetry permutation applies.
    return Board("charuco", spec or f"charuco:{cols}x{rows}:{square}:{marker}:{dictionary}", cols, rows,
                 float(square), P, _grid_lines(cols - 1, rows - 1), [np.arange(P.shape[0])],
                 marker=float(marker), dictionary=dictionary)


def aprilgrid(cols: int, rows: int, tag: float, spacing: float, family: str = DEFAULT_APRILTAG_FAMILY,
              spec: str | None = None) -> Board:
    """A Kalibr AprilGrid: tag i at column i % cols, row i // cols; corner id 4*i + k (see module doc)."""
    pitch = tag * (1.0 + spacing)
    P = np.zeros((cols * rows * 4, 3))
    offsets = np.array([[0.0, 0.0], [tag, 0.0], [tag, tag], [0.0, tag]])  # bl, br, tr, tl (y up)
    for i in range(cols * rows):
        x0, y0 = (i % cols) * pitch, (i // cols) * pitch
        P[4 * i:4 * i + 4, :2] = offsets + [x0, y0]
    lines = []
    for r in range(rows):
        tags = r * cols + np.arange(cols)
        lines.append(np.column_stack([4 * tags, 4 * tags + 1]).reshape(-1))  # bottom edges
        lines.append(np.column_stack([4 * tags + 3, 4 * tags + 2]).reshape(-1))  # top edges
    for c in range(cols):
        tags = np.arange(rows) * cols + c
        lines.append(np.column_stack([4 * tags, 4 * tags + 3]).reshape(-1))  # left edges
        lines.append(np.column_stack([4 * tags + 1, 4 * tags + 2]).reshape(-1))  # right edges
    return Board("aprilgrid", spec or f"aprilgrid:{cols}x{rows}:{tag}:{spacing}:{family}", cols, rows, float(tag),
                 P, lines, [np.arange(P.shape[0])], spacing=float(spacing), dictionary=APRILTAG_FAMILIES[family])
