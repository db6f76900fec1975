"""When a unit asks its peers for their state again, besides when a peer (re)appears.

Every status message carries the digest of its unit's own records (edge.mesh.state.Digest). A
unit that holds less of a peer than the peer's digest says has lost some of its messages: in a
partition that healed before the peer's liveliness came back everywhere, to a flood limit, or in
a state reply that came before the peer was routable. It asks for the state once the peer has
announced the same digest twice in a row (the peer published nothing between two statuses, so
no delta can still be on its way), not more often than every ``min_interval_s`` whatever the
peers announce, and for one announcement again only ``RETRY_INTERVALS`` such intervals later (a
record this unit rejects keeps it behind for good). A unit that keeps publishing is repaired by
its next full refresh instead.
"""

from __future__ import annotations

from typing import Any

from edge.mesh.state import Digest

#: the same announcement is asked for again after this many ``min_interval_s``
RETRY_INTERVALS = 4


def announced_digest(status: dict[str, Any]) -> Digest | None:
    """The digest a peer's status announces (``"digest": [epoch_ns, records, version_sum]``);
    None where it has none or it is not three non-negative integers."""
    value = status.get("digest")
    if (not isinstance(value, list) or len(value) != 3
            or not all(type(x) is int and 0 <= x < 2**63 for x in value)):
        return None
    return Digest(*value)


class Resync:
    """The rule of the module doc, per peer, over the statuses as they come."""

    def __init__(self, min_interval_s: float) -> None:
        self.min_interval_s = min_interval_s
        self._previous: dict[str, Digest] = {}
        self._asked_for: dict[str, tuple[Digest, float]] = {}  # unit -> (announced, when)
        self._last_query_s = -float("inf")

    def wants_query(self, unit: str, announced: Digest, held: Digest | None, now_s: float
                    ) -> bool:
        """Whether a status of ``unit`` announcing ``announced``, of which ``held`` is held
        here, calls for a state query now (monotonic ``now_s``); True is taken as asked."""
        previous, self._previous[unit] = self._previous.get(unit), announced
        if announced != previous or not announced.behind(held):
            return False
        asked, when = self._asked_for.get(unit, (None, -float("inf")))
        if ((asked == announced and now_s - when < RETRY_INTERVALS * self.min_interval_s)
                or now_s - self._last_query_s < self.min_interval_s):
            return False
        self._asked_for[unit] = (announced, now_s)
        self._last_query_s = now_s
        return True
