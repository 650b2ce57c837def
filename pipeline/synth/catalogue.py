"""The scenes by name and their defaults, without the renderer's kernels (the command line reads them)."""

SCENES = {
    "tank": "a 10 x 5 x 16 m textured tank with objects 0.5 to 10 m away (the UWA360CAM setting)",
    "pcv": "a flooded containment: pipes, a wall and two beams meeting at a known angle (Fukushima style)",
    "board": "a chessboard target with exact corner ground truth, at random or given poses",
}

DEFAULT_BEAM_ANGLE_DEG = 90.0  # the pcv scene's angle between its two beams
