"""Distance from points to the nearest true surface of a Scene (site ENU metres).

For checking what a sensor saw against what was simulated: decoded LiDAR points should lie on
the terrain, a stem outline, a shrub's foliage volume or a log. Distances are approximations of
the normal distance that are never smaller than it by much: vertical for the ground, radial in
the horizontal section for stems, 0 inside a shrub (foliage fills its volume) and radial for logs.
"""

from __future__ import annotations

import numpy as np

from edge.sim.scene import Scene, crown_volumes


def distance_to_surfaces(scene: Scene, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distance (m) from each point (N, 3) to the nearest surface, and (N,) the kind of
    that surface: 1 ground, 2 stem, 3 shrub, 4 log (the raycast KIND_* codes)."""
    p = np.asarray(p, dtype=np.float64)
    n = len(p)
    best = np.abs(p[:, 2] - scene.terrain.height(p[:, 0], p[:, 1]))
    kind = np.ones(n, dtype=np.int8)
    for st in scene.stems:
        h = p[:, 2] - st.base_enu[2]
        near = (h > -0.2) & (h < st.height_m + 0.2)
        ax = st.base_enu[:2] + np.clip(h, 0, None)[:, None] * st.lean_vector
        q = p[:, :2] - ax
        rho = np.hypot(q[:, 0], q[:, 1])
        near &= rho < st.max_radius(np.array(0.0)) + 1.0
        if not near.any():
            continue
        i = np.nonzero(near)[0]
        r = st.radius(np.arctan2(q[i, 1], q[i, 0]), np.clip(h[i], 0, None))
        dist = np.abs(rho[i] - r)
        upd = dist < best[i]
        best[i[upd]] = dist[upd]
        kind[i[upd]] = 2
    for sh in scene.shrubs + crown_volumes(scene):
        q = (p - sh.center_enu) / np.array([sh.radius_m, sh.radius_m, sh.height_m / 2])
        m = np.linalg.norm(q, axis=1)
        # outside: distance to the ellipsoid along the ray from its centre (an over-estimate)
        scale = np.linalg.norm(p - sh.center_enu, axis=1) / np.maximum(m, 1e-9)
        dist = np.where(m <= 1.0, 0.0, (m - 1.0) * scale)
        upd = dist < best
        best[upd] = dist[upd]
        kind[upd] = 3
    for lg in scene.logs:
        u = lg.p1_enu - lg.p0_enu
        length = np.linalg.norm(u)
        u = u / length
        s = np.clip((p - lg.p0_enu) @ u, 0.0, length)
        closest = lg.p0_enu + s[:, None] * u
        dist = np.abs(np.linalg.norm(p - closest, axis=1) - lg.radius_m)
        upd = dist < best
        best[upd] = dist[upd]
        kind[upd] = 4
    return best, kind
