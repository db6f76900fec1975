"""Whether two confirmed tracks are one stem: the offset their random errors and the GNSS drift
between their observation times explain (``[fusion] shadow_overlap``)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from edge.fusion.drift import gm_cross_factor
from edge.fusion.track import Track


def drift_offset_covariance(a: Track, b: Track, gnss_tau_s: float) -> np.ndarray:
    """(2, 2) covariance (m^2) of the horizontal offset between two tracks' estimates that their
    random errors and the GNSS drift between their observation times give: P_a + P_b + C (K_aa
    + K_bb - 2 K_ab), C the mean GNSS-bias covariance of the two, K the correlation factors of
    their weighted observation times (edge.fusion.drift.gm_cross_factor). Two tracks seen in
    the same scans share their GNSS error and keep only the random part; a track seen for a
    second while the other was averaged over a pass carries the drift of that second. The
    other systematic parts (shape, heading, extrinsics) are left out: a partial arc's shape
    error is what puts a bad reading where it is. Zero drift share when either track has no
    drift moments or tau is infinite."""
    p = a.p_random[:2, :2] + b.p_random[:2, :2]
    if a.drift is None or b.drift is None or not math.isfinite(gnss_tau_s):
        return p
    ta, wa = a.gnss_weights()
    tb, wb = b.gnss_weights()
    share = (
        a.gnss_average_factor(gnss_tau_s)
        + b.gnss_average_factor(gnss_tau_s)
        - 2.0 * gm_cross_factor(ta, wa, tb, wb, gnss_tau_s)
    )
    return p + max(share, 0.0) * 0.5 * (a.drift.mean_c + b.drift.mean_c)


def on_rim(weak: Track, strong: Track, distance_m: float, tau_s: float, d2: float) -> bool:
    """Whether the weaker track's centre lies inside the stronger's stem or outside it by no
    more than their random errors and the GNSS drift between their observation times
    explain (:func:`drift_offset_covariance` along the line between them; ``d2`` the
    chi-square 1 dof quantile at ``merge_probability``): a partial-arc reading's centre lies
    inside the stem it is a piece of, until the drift of its few scans moves it."""
    excess = distance_m - max(strong.x[2], 0.0) / 200.0
    if excess <= 0.0:
        return True
    u = (weak.x[:2] - strong.x[:2]) / distance_m
    var = float(u @ drift_offset_covariance(weak, strong, tau_s) @ u)
    var += (strong.p_random[2, 2] + strong.s_systematic[2, 2]) / 200.0**2
    return excess * excess <= d2 * var


def shadow(a: Track, b: Track, tau_s: float, d2: float, rim: bool) -> int | None:
    """Which of two confirmed tracks is not reported, if either: the weaker (fewer
    observations; ties: the higher id) where one's centre lies inside the other's stem or, with
    ``rim``, on the stronger's rim (:func:`on_rim`, ``tau_s`` and ``d2`` as there)."""
    distance = math.hypot(a.x[0] - b.x[0], a.x[1] - b.x[1])
    weaker, stronger = (b, a) if (b.n_obs, -b.track_id) < (a.n_obs, -a.track_id) else (a, b)
    inside = distance < max(a.x[2], b.x[2], 0.0) / 200.0
    if inside or (rim and on_rim(weaker, stronger, distance, tau_s, d2)):
        return weaker.track_id
    return None


def shadowed_ids(confirmed: dict[int, Track], near: Callable[[float, float], list[int]],
                 gnss_tau_s: float, overlap_d2: float, rim: bool) -> list[int]:
    """The ids of the ``confirmed`` tracks (by id) that :func:`shadow` hides, each pair visited
    once in id order (``near``: the ids within reach of a position), sorted."""
    out: set[int] = set()
    for track_id in sorted(confirmed):
        a = confirmed[track_id]
        for other_id in near(a.x[0], a.x[1]):
            b = confirmed.get(other_id)
            if b is not None and other_id > track_id:
                hidden = shadow(a, b, gnss_tau_s, overlap_d2, rim)
                if hidden is not None:
                    out.add(hidden)
    return sorted(out)
