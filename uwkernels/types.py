"""Fixed-size parameter vectors shared by every kernel (float32 on the per-frame path, float64 for optimisation)."""

import numpy as np
import warp as wp

# A lens model's parameters followed by its derived constants (see each model's ``pack``).
LENS_SLOTS = 12
# Housing layout (see uwkernels.housing): R_housing_cam row-major (0-8), t_housing_cam (9-11),
# n_air (12), n_housing (13), n_water (14), shape size (15: port distance or inner radius), thickness (16),
# half length of a closed tube (17; 0 = open, infinitely long).
HOUSING_SLOTS = 20
H_R, H_T, H_N_AIR, H_N_HOUSING, H_N_WATER, H_SIZE, H_THICKNESS, H_HALF_LENGTH = 0, 9, 12, 13, 14, 15, 16, 17

lens_params32 = wp.types.vector(LENS_SLOTS, wp.float32)
lens_params64 = wp.types.vector(LENS_SLOTS, wp.float64)
housing_params32 = wp.types.vector(HOUSING_SLOTS, wp.float32)
housing_params64 = wp.types.vector(HOUSING_SLOTS, wp.float64)
mat2x12f = wp.types.matrix(shape=(2, LENS_SLOTS), dtype=wp.float32)
mat2x12d = wp.types.matrix(shape=(2, LENS_SLOTS), dtype=wp.float64)

FLOAT_TYPES = {
    "float32": dict(scalar=wp.float32, np=np.float32, vec2=wp.vec2f, vec3=wp.vec3f, mat23=wp.types.matrix((2, 3), wp.float32),
                    mat32=wp.types.matrix((3, 2), wp.float32), mat2x12=mat2x12f, lens=lens_params32, housing=housing_params32),
    "float64": dict(scalar=wp.float64, np=np.float64, vec2=wp.vec2d, vec3=wp.vec3d, mat23=wp.types.matrix((2, 3), wp.float64),
                    mat32=wp.types.matrix((3, 2), wp.float64), mat2x12=mat2x12d, lens=lens_params64, housing=housing_params64),
}


def float_types(dtype) -> dict:
    """The Warp types of one precision; dtype is "float32"/"float64", wp.float32/wp.float64 or a NumPy dtype."""
    if dtype in (wp.float32, np.float32) or str(dtype) == "float32":
        return FLOAT_TYPES["float32"]
    if dtype in (wp.float64, np.float64) or str(dtype) == "float64":
        return FLOAT_TYPES["float64"]
    raise TypeError(f"unsupported precision {dtype!r}: use float32 or float64")
