"""uw360 device code: Warp functions and kernels for lens models, housings, ray tables and the sweep.

No file or network I/O and no global state live here: launch functions take and return Warp arrays.
"""

import warp as wp

__all__ = ["wp"]
