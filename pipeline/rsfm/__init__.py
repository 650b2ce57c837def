"""Refractive structure from motion for housed cameras (the RSfM paper's sections 2.3 and 3.2, and beyond).

Public API:

- ``relative_pose(origins1, dirs1, origins2, dirs2)``: (N,3) float64 water rays of two views, each in its
  own camera frame (as ``Camera.unproject`` returns them) -> a ``RelativePose`` with ``R`` (3,3), ``t``
  (3,) such that X1 = R @ X2 + t, and ``inliers`` (N,) bool.
- ``triangulate(origins1, dirs1, origins2, dirs2, R, t)``: -> (N,3) points in the first camera's frame and
  a valid mask (N,) bool.

The modules: ``plucker`` (Plücker lines, ray geometry classes), ``gec`` (the linear 17-point solver and
its degeneracy test), ``robust`` (RANSAC and the relative pose), ``refine`` (the ray-to-ray error and the
pose refinement), ``triangulation``, ``absolute`` (generalized absolute pose), ``bundle`` (refractive
bundle adjustment), ``features`` (enhancement, matching, optical flow), ``dense``, ``conventional`` (the
pinhole baseline), ``reconstruct`` (two-view and incremental orchestration), ``io`` (PLY, poses JSON),
``synthetic`` (ray sets from exact camera models), ``evaluate`` (beam angles, point errors, the rendered
pcv comparison), ``oracles`` (pycolmap, for comparisons), ``progress``, ``command`` (``uw360 reconstruct``).
"""

from .errors import DegenerateConfigurationError, InsufficientMatchesError, ReconstructionError, ReconstructionWarning
from ..lazy import lazy_exports

# The solvers need SciPy: imported on first use, so that building the command line does not.
__getattr__ = lazy_exports(__name__, {"RelativePose": "robust", "relative_pose": "robust",
                                      "triangulate": "triangulation"})

__all__ = [
    "DegenerateConfigurationError",
    "InsufficientMatchesError",
    "ReconstructionError",
    "ReconstructionWarning",
    "RelativePose",
    "relative_pose",
    "triangulate",
]
