"""uw360 host code: rigs and file formats, calibration, stitching orchestration, sources, sinks and the CLI."""

__version__ = "0.1.0"
