"""The lens-model table: every model module exposes the same names and signatures.

Each module defines
    NAME, PARAM_NAMES            the model's name and its parameters in order (pixels for fx, fy, cx, cy)
    TYPICAL                      a few parameter sets with image sizes (published where possible), for tests
    check_params(params)         host side: a list of human-readable problems (empty when valid)
    pack(params)                 host side: the 12-slot float64 vector the kernels take (parameters, then
                                 derived constants such as validity bounds)
    project(k, p)                @wp.func: packed params, camera-frame point -> (pixel vec2, valid)
    unproject(k, uv)             @wp.func: packed params, pixel -> (unit ray vec3, valid)
    project_jacobians(k, p)      @wp.func: -> (pixel, d_uv_d_point 2x3, d_uv_d_params 2x12, valid)
All functions are generic over float32 and float64 (typing.Any); kernels specialise on the model at
compile time through ``wp.static(MODELS[name].project)``, never by branching per pixel.

How to add a model: write ``uwkernels/lens/<name>.py`` with the names above (validity as a flag, never
NaN; derived bounds computed once in ``pack``), add it to MODELS below, add its equations to the README,
and the generic tests in tests/uwkernels/test_lens.py pick it up (add its float64 reference to
tests/reference/lens_ref.py).
"""

from . import ds, kb4, pinhole, ts

MODELS = {m.NAME: m for m in (pinhole, kb4, ds, ts)}

__all__ = ["MODELS"]
