"""The camera renderer: set-up per scene and the per-frame pipeline (background, foliage,
logs, stems, post-processing, labels)."""

from __future__ import annotations

import math
import time
from typing import Any

import cv2
import numpy as np

from drivers.messages import CameraCalibration
from edge.sim.render.background import BackgroundMixin
from edge.sim.render.common import _MAX_RANGE_M, _Buffer
from edge.sim.render.foliage import FoliageMixin
from edge.sim.render.frame import RenderedFrame, StemLabel
from edge.sim.render.lens import _ray_grids
from edge.sim.render.logs import LogsMixin
from edge.sim.render.screen import ScreenMixin
from edge.sim.render.sprites import _texture_set
from edge.sim.render.stems import StemsMixin
from edge.sim.render.style import RenderStyle
from edge.sim.render.terrain import TerrainMixin
from edge.sim.render.textures import _rgb, _stable_rng


class CameraRenderer(ScreenMixin, BackgroundMixin, TerrainMixin, StemsMixin, LogsMixin,
                     FoliageMixin):
    """Renders a ``Scene`` through an OpenCV camera; see ``edge.sim.camera``.

``scene`` follows ``edge.sim.scene`` (terrain, stems, shrubs, logs, bounds); ``calib`` gives
the image size, intrinsics and distortion; ``style`` the appearance; ``seed`` the texture and
noise draws (same seed, same pixels).
    """

    def __init__(self, scene: Any, calib: CameraCalibration, *, style: RenderStyle | None = None,
                 seed: int = 0) -> None:
        if calib.width < 8 or calib.height < 8 or calib.fx <= 0 or calib.fy <= 0:
            raise ValueError(f"invalid camera calibration {calib}")
        self.scene = scene
        self.calib = calib
        self.style = style if style is not None else RenderStyle()
        self.seed = int(seed)
        self._w, self._h = int(calib.width), int(calib.height)
        self._dist = np.asarray(calib.dist, np.float64)
        rng = _stable_rng(self.seed, 0xCA3E7A)
        self._init_rays()
        self._init_textures()
        self._init_stems()
        self._init_foliage(rng)
        self._init_lightmap()
        self._init_post(rng)
        # (pose key, pre-exposure colour, instance ids, labels) of the last rendered frame
        self._still: tuple[bytes, np.ndarray, np.ndarray, list[StemLabel]] | None = None

    def _init_rays(self) -> None:
        (self._rays_cam, self._rays_half, self._rays_quarter, self._r_valid, self._fov_max,
         self._tiles) = _ray_grids(self.calib)

    def _init_textures(self) -> None:
        st = self.style
        tex = _texture_set(self.seed, st)
        self._bark = tex["bark"]
        self._bark_mips: dict[tuple[int, int], np.ndarray] = {}
        self._ground = tex["ground"]
        self._floor_far = tex["floor_far"]
        self._clouds = tex["clouds"]
        self._macro = tex["macro"]
        self._dapple_lit = tex["dapple_lit"]
        self._wall_trunks = tex["wall_trunks"]
        self._wall_top = tex["wall_top"]
        self._wall_base = tex["wall_base"]
        self._wall_noise = tex["wall_noise"]
        self._templates = tex["templates"]
        self._shaded_cache: dict[tuple[int, ...], list[np.ndarray]] = {}
        sun_el = math.radians(st.sun_elevation_deg)
        sun_az = math.radians(st.sun_azimuth_deg)
        self._sun = np.array([math.cos(sun_el) * math.cos(sun_az),
                              math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)], np.float32)
        self._haze_rgb = np.asarray(st.haze_rgb, np.float32)
        self._haze_low = self._haze_rgb * _rgb(0.55, 0.62, 0.52)
        self._max_range = float(min(_MAX_RANGE_M, 6.0 / max(st.haze, 1e-4)))

    def _init_post(self, rng: np.random.Generator) -> None:
        h, w = self._h, self._w
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        rr = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        vig = (1.0 - self.style.vignette * np.clip(rr / 2.0, 0.0, 1.0) ** 1.2).astype(np.float32)
        wb = np.asarray(self.style.white_balance, np.float32)
        self._gain = np.ascontiguousarray(vig[..., None] * wb[None, None, :] * 255.0)
        pad = 64
        self._noise_pad = pad
        noise = np.rint(rng.standard_normal((h + pad, w + pad, 3)) * self.style.noise_sigma)
        self._noise_pos = np.clip(noise, 0, 255).astype(np.uint8)      # added (saturating)
        self._noise_neg = np.clip(-noise, 0, 255).astype(np.uint8)     # subtracted

    def render(self, R_site_cam: np.ndarray, t_site_cam: np.ndarray,
               frame_index: int) -> RenderedFrame:
        """Render one frame.

        ``R_site_cam`` (3, 3) maps optical-frame vectors (x right, y down, z forward) to site
        ENU; ``t_site_cam`` (3,) is the camera centre in site ENU metres; ``frame_index`` seeds
        the per-frame sensor noise and exposure flicker. A frame at exactly the last frame's
        pose (a vehicle at rest) reuses that frame's scene render and redoes only the
        exposure and noise: the same pixels as a full render, several times faster.
        """
        R = np.asarray(R_site_cam, np.float64).reshape(3, 3)
        o = np.asarray(t_site_cam, np.float64).reshape(3)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(o))):
            raise ValueError("camera pose must be finite")
        h, w = self._h, self._w
        clock = [time.process_time()]
        timings: dict[str, float] = {}

        def lap(name: str) -> None:
            clock.append(time.process_time())
            timings[name] = (clock[-1] - clock[-2]) * 1e3

        key = R.tobytes() + o.tobytes()
        if self._still is not None and self._still[0] == key:
            # the same pose as the last frame (a vehicle at rest): the scene renders to the
            # same pre-exposure image, so only the per-frame exposure and noise are redone
            _, colour, instance, labels = self._still
            rgb = self._post(colour, frame_index)
            lap("post")
            self.last_timings_ms = timings
            return RenderedFrame(rgb=rgb, instance=instance.copy(), labels=list(labels))
        rot = R.astype(np.float32)                         # d_site = _xf(d_cam, rot)
        half = self._background(rot, o)
        lap("background")
        self._draw_foliage(half, rot, o, R)
        lap("foliage")
        colour = cv2.resize(half.colour, (w, h), interpolation=cv2.INTER_LINEAR)
        depth = cv2.resize(half.depth, (w, h), interpolation=cv2.INTER_NEAREST)
        full = _Buffer(colour, depth, np.zeros((h, w), np.int32))
        self._draw_logs(full, rot, o, R)
        lap("upsample+logs")
        stem_boxes = self._draw_stems(full, rot, o, R)
        lap("stems")
        rgb = self._post(full.colour, frame_index)
        lap("post")
        labels = self._labels(full.instance, stem_boxes, o)
        lap("labels")
        self.last_timings_ms = timings
        self._still = (key, full.colour, full.instance, labels)
        return RenderedFrame(rgb=rgb, instance=full.instance.copy(), labels=list(labels))

    def _post(self, colour: np.ndarray, frame_index: int) -> np.ndarray:
        """Stateless auto-exposure, exposure bias, white balance, vignette, blur and noise."""
        st = self.style
        frng = _stable_rng(self.seed, int(frame_index), 0xF0)
        lum = float(colour[::8, ::8].mean())
        auto = float(np.clip(0.42 / max(lum, 1e-3), 0.6, 2.2)) ** 0.7
        gain = st.exposure * auto * float(np.exp(frng.normal(0.0, 0.02)))
        img = cv2.multiply(colour, self._gain, scale=gain, dtype=cv2.CV_8U)   # saturating
        if st.blur_px > 0.05:          # after the (smooth) gain: on 8 bits, ~3x cheaper
            img = cv2.GaussianBlur(img, (0, 0), st.blur_px)
        pad = self._noise_pad
        oy, ox = (int(v) for v in frng.integers(0, pad, 2))
        win = (slice(oy, oy + self._h), slice(ox, ox + self._w))
        cv2.add(img, self._noise_pos[win], dst=img)
        cv2.subtract(img, self._noise_neg[win], dst=img)
        return img

    def _labels(self, instance: np.ndarray, boxes: dict[int, tuple[int, int, int, int]],
                o: np.ndarray) -> list[StemLabel]:
        labels: list[StemLabel] = []
        by_id = {int(s.tree_id): s for s in self.scene.stems}
        for tid, (x0, y0, x1, y1) in sorted(boxes.items()):
            sub = instance[y0:y1, x0:x1] == tid
            n = int(np.count_nonzero(sub))
            if n == 0:
                continue
            rows = np.flatnonzero(sub.any(axis=1))
            cols = np.flatnonzero(sub.any(axis=0))
            bh = np.asarray(by_id[tid].axis_at(np.array([1.3])), np.float64).reshape(3)
            labels.append(StemLabel(
                tree_id=tid,
                box_xyxy=(float(x0 + cols[0]), float(y0 + rows[0]), float(x0 + cols[-1] + 1),
                          float(y0 + rows[-1] + 1)),
                visible_px=n,
                distance_m=float(np.linalg.norm(bh - o)),
            ))
        return labels
