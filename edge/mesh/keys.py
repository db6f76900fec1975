"""The mesh key space (Zenoh key expressions), one site per plot or stand::

    forest/<site>/<unit>/summary   put: wire batches (delta, full refresh) of the unit's own trees
    forest/<site>/<unit>/status    put: JSON status of the unit (state, counters, offsets)
    forest/<site>/<unit>/state     queryable: the unit's summaries (and those it holds of others,
                                   verbatim, so a late joiner gets a dead unit's trees too)
    forest/<site>/<unit>/alive     liveliness token: present while the unit is connected

Site and unit ids are one key segment each: letters, digits, '_', '-', '.' (no '/', '*', '$').
"""

from __future__ import annotations

import re

from edge.errors import InputError

ROOT = "forest"
_SEGMENT = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_segment(kind: str, value: str) -> str:
    """``value`` if it is a valid site or unit id; InputError naming ``kind`` otherwise."""
    if not _SEGMENT.match(value):
        raise InputError(
            f"mesh {kind} id {value!r}: use 1-64 letters, digits, '_', '-' or '.'"
        )
    return value


def key(site: str, unit: str, leaf: str) -> str:
    """``forest/<site>/<unit>/<leaf>``."""
    return f"{ROOT}/{site}/{unit}/{leaf}"


def all_units(site: str, leaf: str) -> str:
    """``forest/<site>/*/<leaf>``: the same leaf of every unit."""
    return f"{ROOT}/{site}/*/{leaf}"


def unit_of(site: str, key_expr: str, leaf: str) -> str | None:
    """The unit segment of ``forest/<site>/<unit>/<leaf>``, None for any other key."""
    parts = str(key_expr).split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[1] != site or parts[3] != leaf:
        return None
    return parts[2]
