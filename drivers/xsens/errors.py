"""The Xsens driver's errors.

Error policy: ``parse_frame`` raises ``XsensFrameError`` for anything that is not one whole valid
frame; the encoders raise ``XsensError`` for a value or an item that cannot be what it claims;
``read_xbus_log`` raises ``XsensTimeError`` for a stream it cannot place in time.
``decode_mtdata2`` and ``XbusFramer`` never raise: they count what they skip.
"""

from __future__ import annotations


class XsensError(ValueError):
    """Bad Xsens input (a frame or an item that cannot be what it claims)."""


class XsensFrameError(XsensError):
    """A byte string that is not one complete, valid Xbus frame."""


class XsensTimeError(XsensError):
    """A recorded stream whose frames cannot be placed in time (no UtcTime, no start given)."""
