"""Typed exceptions of the Velodyne driver."""

from __future__ import annotations


class VelodyneError(Exception):
    """Base of every error the Velodyne driver raises."""


class UnknownModelError(VelodyneError, ValueError):
    """A model name that has no laser table."""


class PacketError(VelodyneError, ValueError):
    """Bytes that are not a valid Velodyne packet (wrong length, flags or layout)."""


class EncodeError(VelodyneError, ValueError):
    """Arrays handed to the encoder with the wrong shape or out-of-range values."""
