"""Synthetic underwater scenes with ground truth: scenes (``scenes``), rendering and output (``render``),
and the ``uw360 synth`` command (``command``).

The renderer images triangle-mesh scenes through the exact camera models of ``pipeline.rig`` (any lens,
any housing) with the kernels of ``uwkernels.render``, and writes per-pixel distances along the water ray,
3-D points, masks, poses, board corners and an equirectangular ground-truth panorama.
"""

from .render import SceneRenderer, SynthSettings, panorama_centre, resize_rig, synthesize
from .scenes import SCENES, Scene, make_scene

__all__ = ["SCENES", "Scene", "SceneRenderer", "SynthSettings", "make_scene", "panorama_centre", "resize_rig",
           "synthesize"]
