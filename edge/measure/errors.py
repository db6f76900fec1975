"""Typed exceptions of edge.measure."""

from __future__ import annotations

from edge.errors import EdgeError

__all__ = ["MeasureError"]


class MeasureError(EdgeError):
    """A measurement stage could not work on its input (degenerate points, bad arrays, no
    convergence). measure_stem turns it into a Rejection; direct callers may catch it."""
