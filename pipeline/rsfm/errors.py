"""Errors and warnings of the refractive reconstruction: each says what was wrong with the input and why."""

from __future__ import annotations

from ..errors import Uw360Error


class ReconstructionError(Uw360Error):
    """The reconstruction cannot proceed with this input (the message gives the reason)."""


class InsufficientMatchesError(ReconstructionError):
    """Too few correspondences (or inliers) to estimate a pose."""


class DegenerateConfigurationError(ReconstructionError):
    """The rays or the motion do not determine the pose: an axial or central camera for a solver that
    needs a non-axial one, a pure rotation, or a configuration whose pose covariance is unbounded."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


class ReconstructionWarning(UserWarning):
    """A result that is usable but weak (low parallax, metric scale not observable, few inliers)."""
