"""Synthetic underwater scenes with ground truth: scenes (``scenes``), rendering and output (``render``),
and the ``uw360 synth`` command (``command``).

The renderer images triangle-mesh scenes through the exact camera models of ``pipeline.rig`` (any lens,
any housing) with the kernels of ``uwkernels.render``, and writes per-pixel distances along the water ray,
3-D points, masks, poses, board corners and an equirectangular ground-truth panorama.
"""

from ..lazy import lazy_exports

_EXPORTS = {"SceneRenderer": "render", "SynthSettings": "render", "panorama_centre": "render",
            "resize_rig": "render", "synthesize": "render", "SCENES": "scenes", "Scene": "scenes",
            "make_scene": "scenes"}
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
