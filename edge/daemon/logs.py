"""Log lines that read well in journald and in a terminal.

Under systemd (``$JOURNAL_STREAM`` set, stderr connected to the journal) each line starts with
the syslog priority in angle brackets (``<3>`` error ... ``<7>`` debug), which journald turns
into the entry's PRIORITY (``journalctl -p warning`` works) and drops from the text; journald
adds its own timestamps. Elsewhere lines carry an ISO 8601 UTC time. The text is
``LEVEL logger: message``; status lines are logfmt (``key=value`` pairs) so they grep and parse.
"""

from __future__ import annotations

import logging
import os
import sys
import time

_PRIORITY = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}


def under_journald() -> bool:
    """True when stderr is the journal stream systemd set up for this service."""
    stream = os.environ.get("JOURNAL_STREAM", "")
    if ":" not in stream:
        return False
    dev, _, ino = stream.partition(":")
    try:
        st = os.fstat(sys.stderr.fileno())
    except (OSError, ValueError):
        return False
    return f"{st.st_dev}:{st.st_ino}" == f"{dev}:{ino}"


class JournalFormatter(logging.Formatter):
    """``<priority>LEVEL logger: message`` (journald parses and strips the prefix)."""

    def format(self, record: logging.LogRecord) -> str:
        prio = _PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)
        text = super().format(record).replace("\n", "\n" + f"<{prio}>")
        return f"<{prio}>{text}"


class UtcFormatter(logging.Formatter):
    converter = time.gmtime

    def formatTime(self, record: logging.LogRecord, datefmt: str | None = None) -> str:
        t = time.strftime("%Y-%m-%dT%H:%M:%S", self.converter(record.created))
        return f"{t}.{int(record.msecs):03d}Z"


def setup_logging(level: int = logging.INFO, *, journald: bool | None = None) -> None:
    """Route the root logger to stderr in the journald or the terminal format."""
    journald = under_journald() if journald is None else journald
    handler = logging.StreamHandler(sys.stderr)
    if journald:
        handler.setFormatter(JournalFormatter("%(levelname)s %(name)s: %(message)s"))
    else:
        handler.setFormatter(UtcFormatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)


def logfmt(fields: dict[str, object]) -> str:
    """``key=value`` pairs; values with spaces or quotes are quoted, None is left out."""
    parts = []
    for key, value in fields.items():
        if value is None:
            continue
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        if not text or any(c in text for c in ' "=\t'):
            text = '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
        parts.append(f"{key}={text}")
    return " ".join(parts)
