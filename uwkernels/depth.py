"""Winner-takes-all over the candidates with parabolic sub-candidate refinement (UWA360CAM IV.C)."""

import warp as wp

from .sweep import INVALID_COST


@wp.func
def parabola_offset(c_minus: float, c0: float, c_plus: float):
    """Vertex of the parabola through (-1, c_minus), (0, c0), (1, c_plus), clamped to [-0.5, 0.5]."""
    den = c_minus - 2.0 * c0 + c_plus
    if den <= 0.0:
        return 0.0
    return wp.clamp(0.5 * (c_minus - c_plus) / den, -0.5, 0.5)


@wp.kernel(enable_backward=False)
def winner_takes_all(cost: wp.array3d(dtype=wp.float32), selected: wp.array2d(dtype=wp.int32),
                     valid: wp.array2d(dtype=wp.uint8), inv_near: float, inv_far: float,
                     distance: wp.array2d(dtype=wp.float32)):
    """Distance along the cell's water ray (metres), 0 where no camera could match the cell.

    Candidates are uniform in inverse distance, so the sub-candidate offset is linear there:
    1/d = inv_near + (i* + delta) / (N - 1) * (inv_far - inv_near)."""
    y, x = wp.tid()
    n = cost.shape[0]
    if selected[y, x] < 0 or valid[y, x] == wp.uint8(0):
        distance[y, x] = 0.0
        return
    best = int(0)
    cbest = cost[0, y, x]
    for i in range(1, n):
        c = cost[i, y, x]
        if c < cbest:
            cbest = c
            best = i
    if cbest >= INVALID_COST * 0.999:
        distance[y, x] = 0.0
        return
    delta = float(0.0)
    if best > 0 and best < n - 1:
        delta = parabola_offset(cost[best - 1, y, x], cbest, cost[best + 1, y, x])
    t = (float(best) + delta) / float(wp.max(n - 1, 1))
    distance[y, x] = 1.0 / (inv_near + t * (inv_far - inv_near))
