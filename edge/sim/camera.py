"""Synthetic camera for the forest simulator: a z-buffered ray-cast renderer of a ``Scene``.

What it draws (site ENU metres; the camera in the OpenCV optical frame, x right, y down,
z forward):
- sky: a horizon-to-zenith gradient, procedural clouds and a sun glow;
- a distant forest "wall" just outside the scene bounds (hazed trunks and canopy), unlabelled;
- the terrain, textured with leaf litter, moss and grass, lit by the sun through a dappled canopy
  and darkened by baked stem shadows and ambient occlusion at stem bases;
- every stem, ray-cast analytically against its real outline (``Stem.radius``: taper, lobes,
  buttress), bark-textured per species look (grey beech, red-brown pine, dark spruce, white birch),
  shaded by the sun and the ambient light;
- crowns above the crown base, shrubs (undergrowth) and camera-only ground clutter as ellipsoids
  with leafy, partly transparent foliage; fallen logs as bark-textured cylinders;
- then distance haze, exposure (a stateless auto-exposure), white balance, vignetting, defocus
  blur and sensor noise.

The lens model is OpenCV's pinhole with ``[k1, k2, p1, p2, k3]``: each output (distorted) pixel is
rendered along its own undistorted ray, so the image matches ``cv2.projectPoints`` of the scene.
Terrain hits, light, sky and wall colours are cast on a coarse grid (every 16th pixel) and
upsampled; the ground texture (a mip pyramid sampled with ``cv2.remap``), the wall's silhouette
(its treeline looked up at each pixel's own azimuth) and the foliage sprites are resolved at
half resolution; logs and stems are ray-cast at full
resolution, stems near to far only inside the row spans of their bounding-sphere chains (with
an undistorted lens trimmed per row to the wedge where the stem's bounding cylinder can be hit;
stems wholly outside the view are skipped: both pre-tests are conservative, so they change no
pixel), and shaded in one vectorised pass over all winning pixels.

Modules (``edge.sim.render``): ``style`` (RenderStyle), ``frame`` (output types, JPEG),
``lens`` (rays, projection helpers), ``textures`` and ``sprites`` (procedural textures),
``common`` (constants, buffers, radius tables), ``screen`` (screen-space bounds),
``background`` (sky, wall, ground), ``terrain`` (terrain hits, lighting, haze), ``foliage``,
``stems`` (set-up, culling), ``stemspans`` (candidate pixels), ``stemcast`` (cast, shading),
``logs`` and ``renderer`` (``CameraRenderer``: set-up, pipeline, post).
This module re-exports the public names and holds the per-stage benchmark.

The instance mask holds, per pixel, the ``tree_id`` of the stem that is the nearest surface there
(0 elsewhere), and the labels are the bounding boxes of those pixels, so labels agree with the
rendered pixels by construction. Everything is deterministic in (scene, calibration, style, seed,
pose, frame_index).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from drivers.messages import CameraCalibration
from edge.sim.render.frame import RenderedFrame, StemLabel, encode_jpeg
from edge.sim.render.lens import undistorted_rays
from edge.sim.render.renderer import CameraRenderer
from edge.sim.render.style import RenderStyle

__all__ = [
    "CameraRenderer",
    "RenderStyle",
    "RenderedFrame",
    "StemLabel",
    "encode_jpeg",
    "undistorted_rays",
]


def benchmark(n_frames: int = 20, *, seed: int = 0) -> dict[str, float]:
    """Median CPU milliseconds per 1280x800 frame (render stages and JPEG encoding) along a
    drive down lane 0 of ``make_scene(seed)`` with a random style. Prints nothing; see main."""
    from edge.sim.scene import make_scene

    scene = make_scene(seed)
    calib = CameraCalibration(1280, 800, 800.0, 800.0, 640.0, 400.0, (-0.05, 0.01, 0.0, 0.0, 0.0))
    t0 = time.process_time()
    renderer = CameraRenderer(scene, calib, style=RenderStyle.random(np.random.default_rng(seed)),
                              seed=seed)
    init_ms = (time.process_time() - t0) * 1e3
    e0, e1, _, _ = scene.bounds
    lane = float(scene.lanes_north_m[0])
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # looking east
    stages: dict[str, list[float]] = {}
    for i in range(n_frames):
        e = e0 + 2.0 + (e1 - e0 - 4.0) * i / max(n_frames - 1, 1)
        z = float(np.asarray(scene.terrain.height(np.array([e]), np.array([lane]))).reshape(-1)[0])
        t = time.process_time()
        frame = renderer.render(R, np.array([e, lane, z + 0.9]), i)
        render_ms = (time.process_time() - t) * 1e3
        t = time.process_time()
        encode_jpeg(frame.rgb)
        stages.setdefault("jpeg", []).append((time.process_time() - t) * 1e3)
        stages.setdefault("render", []).append(render_ms)
        for k, v in renderer.last_timings_ms.items():
            stages.setdefault(k, []).append(v)
    out = {f"{k}_ms": float(np.median(v)) for k, v in stages.items()}
    out["frame_total_ms"] = out["render_ms"] + out["jpeg_ms"]
    out["init_ms"] = init_ms
    return out



if __name__ == "__main__":
    cv2.setNumThreads(1)
    for name, value in benchmark().items():
        print(f"{name:>22s} {value:8.1f}")
