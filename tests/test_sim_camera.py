"""The simulator's camera renderer: masks and labels agree with the rendered pixels and with an
independent ray cast, the lens follows OpenCV's model, and frames are deterministic."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.messages import CameraCalibration
from edge.sim.camera import (
    CameraRenderer,
    RenderedFrame,
    RenderStyle,
    encode_jpeg,
    undistorted_rays,
)
from edge.sim.scene import Scene, Stem, Terrain, make_scene

CALIB = CameraCalibration(640, 400, 400.0, 400.0, 320.0, 200.0, (-0.12, 0.03, 0.001, -0.001, 0.0))
STRONG = CameraCalibration(640, 400, 380.0, 385.0, 322.0, 197.0, (-0.28, 0.09, 0.002, -0.0015, 0.0))
NO_FOLIAGE = RenderStyle(crown_density=0.0, clutter=0.0, blur_px=0.0, noise_sigma=0.0)


def look_pose(eye: np.ndarray, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """R_site_cam for an optical frame looking along ENU heading ``yaw_deg`` (ccw from east),
    tilted up by ``pitch_deg``."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch),
                    math.sin(pitch)])
    left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    up = np.cross(fwd, left)
    return np.stack([-left, -up, fwd], axis=1)


def stem(tree_id: int, e: float, n: float, z: float = 0.0, *, dbh_cm: float = 30.0,
         lean_deg: float = 0.0, lean_az: float = 0.0, lobes: bool = False) -> Stem:
    """A stem with a known outline: circular (constant radius) unless ``lobes``."""
    return Stem(
        tree_id=tree_id, base_enu=np.array([e, n, z]), dbh_cm=dbh_cm, height_m=24.0,
        crown_base_m=12.0, lean_rad=math.radians(lean_deg), lean_azimuth_rad=lean_az,
        r_bh_m=dbh_cm / 200.0,
        harmonic_k=(2, 3) if lobes else (), harmonic_amp=(0.08, 0.03) if lobes else (),
        harmonic_phase=(0.4, 1.1) if lobes else (), buttress=0.3 if lobes else 0.0,
        taper_exp=0.8 if lobes else 0.0,
    )


def scene_of(stems: tuple[Stem, ...], terrain: Terrain | None = None) -> Scene:
    return Scene(seed=7, origin_llh=(61.8, 24.3, 180.0), terrain=terrain or Terrain(),
                 stems=stems, shrubs=(), logs=(), bounds=(-20.0, 40.0, -20.0, 20.0))


@pytest.fixture(scope="module")
def forest() -> Scene:
    return make_scene(3, n_trees=30, bounds=(-20.0, 20.0, -15.0, 15.0))


@pytest.fixture(scope="module")
def forest_frame(forest: Scene) -> tuple[CameraRenderer, RenderedFrame, np.ndarray, np.ndarray]:
    r = CameraRenderer(forest, CALIB, style=RenderStyle(), seed=1)
    lane = forest.lanes_north_m[0]
    eye = np.array([-15.0, lane, float(forest.terrain.height(np.array(-15.0),
                                                               np.array(lane))) + 0.9])
    R = look_pose(eye, 10.0, 3.0)
    return r, r.render(R, eye, 0), R, eye


# ------------------------------------------------------------------------- labels vs pixels
def mask_box(instance: np.ndarray, tree_id: int) -> tuple[float, float, float, float]:
    rows, cols = np.nonzero(instance == tree_id)
    return float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1)


def iou(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union


def test_every_label_box_matches_its_instance_mask(forest_frame) -> None:
    _, frame, _, _ = forest_frame
    ids = set(np.unique(frame.instance).tolist()) - {0}
    assert len(frame.labels) >= 5, "the test view should see several stems"
    assert {lb.tree_id for lb in frame.labels} == ids
    for lb in frame.labels:
        assert iou(lb.box_xyxy, mask_box(frame.instance, lb.tree_id)) >= 0.9
        assert lb.visible_px == int(np.count_nonzero(frame.instance == lb.tree_id))
        assert lb.distance_m > 0.5


def test_frame_shapes_and_types(forest_frame) -> None:
    _, frame, _, _ = forest_frame
    assert frame.rgb.shape == (400, 640, 3) and frame.rgb.dtype == np.uint8
    assert frame.instance.shape == (400, 640) and frame.instance.dtype == np.int32
    assert frame.rgb.std() > 10.0                     # a textured image, not a flat fill
    jpeg = encode_jpeg(frame.rgb)
    back = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert back.shape == (400, 640, 3)
    err = np.abs(back[..., ::-1].astype(int) - frame.rgb.astype(int)).mean()
    assert err < 6.0                                   # RGB order kept through the JPEG


# ------------------------------------------------------------------------- independent ray cast
def rays_by_projectpoints(calib: CameraCalibration, uv: np.ndarray) -> np.ndarray:
    """Optical-frame unit rays through pixels uv (N, 2): Newton on cv2.projectPoints."""
    K = np.array([[calib.fx, 0, calib.cx], [0, calib.fy, calib.cy], [0, 0, 1.0]])
    dist = np.array(calib.dist)

    def proj(xy: np.ndarray) -> np.ndarray:
        pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, dist)
        return out.reshape(-1, 2)

    xy = (uv - [calib.cx, calib.cy]) / [calib.fx, calib.fy]
    h = 1e-6
    for _ in range(30):
        f = proj(xy) - uv
        jx = (proj(xy + np.array([h, 0.0])) - proj(xy)) / h
        jy = (proj(xy + np.array([0.0, h])) - proj(xy)) / h
        det = jx[:, 0] * jy[:, 1] - jy[:, 0] * jx[:, 1]
        dx = (jy[:, 1] * f[:, 0] - jy[:, 0] * f[:, 1]) / det
        dy = (jx[:, 0] * f[:, 1] - jx[:, 1] * f[:, 0]) / det
        xy = xy - np.stack([dx, dy], axis=1)
    assert np.abs(proj(xy) - uv).max() < 1e-3
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def truth_ids(scene: Scene, o: np.ndarray, d: np.ndarray, t_max: float = 60.0) -> np.ndarray:
    """tree_id of the nearest surface along each ray (N, 3), 0 for ground or sky, by marching
    the exact scene: horizontal sections ``Stem.radius`` about ``Stem.axis_at`` and
    ``Terrain.height`` (no renderer code)."""
    ts = np.arange(0.05, t_max, 0.01)
    p = o + ts[None, :, None] * d[:, None, :]                       # (N, T, 3)
    below = p[..., 2] < scene.terrain.height(p[..., 0], p[..., 1])
    t_ground = np.where(below.any(axis=1), ts[np.argmax(below, axis=1)], np.inf)
    best_t = np.full(len(d), np.inf)
    best_id = np.zeros(len(d), np.int64)
    for s in scene.stems:
        base = s.base_enu
        # closest approach of each ray to the (nearly vertical) axis, horizontally
        w = o[:2] - base[:2]
        dh = d[:, :2]
        tc = -(dh @ w) / np.maximum((dh * dh).sum(axis=1), 1e-12)
        r_max = float(np.max(s.max_radius(np.linspace(0, s.height_m, 50)))) + 0.05
        lean_off = abs(math.tan(s.lean_rad)) * 12.0
        span = (r_max + lean_off + 0.1) / np.maximum(np.linalg.norm(dh, axis=1), 1e-3)
        for i in np.flatnonzero(np.isfinite(tc)):
            tt = np.linspace(max(tc[i] - span[i], 0.05), tc[i] + span[i], 4000)
            q = o + tt[:, None] * d[i]
            h = q[:, 2] - base[2]
            ax = s.axis_at(h)
            off = q[:, :2] - ax[:, :2]
            inside = (np.hypot(off[:, 0], off[:, 1])
                      <= s.radius(np.arctan2(off[:, 1], off[:, 0]), h)) & (h >= 0) & (
                h <= 0.97 * s.height_m)
            if inside.any():
                t_in = tt[np.argmax(inside)]
                if t_in < best_t[i]:
                    best_t[i], best_id[i] = t_in, s.tree_id
    return np.where(best_t < t_ground, best_id, 0)


def boundary(instance: np.ndarray) -> np.ndarray:
    """Pixels whose 3x3 neighbourhood holds more than one instance value."""
    mx = cv2.dilate(instance.astype(np.float32), np.ones((3, 3), np.uint8))
    mn = cv2.erode(instance.astype(np.float32), np.ones((3, 3), np.uint8))
    return mx != mn


def test_instance_mask_equals_nearest_surface_by_independent_ray_cast() -> None:
    stems = (
        stem(1, 6.0, 0.8, dbh_cm=34.0),
        stem(2, 9.0, -1.2, dbh_cm=45.0, lean_deg=4.0, lean_az=1.0, lobes=True),
        stem(3, 12.0, 0.2, dbh_cm=25.0),                 # partly hidden behind stem 1
        stem(4, 5.0, -2.6, dbh_cm=20.0, lobes=True),
    )
    terrain = Terrain(slope_e=0.04)
    sc = scene_of(stems, terrain)
    r = CameraRenderer(sc, STRONG, style=NO_FOLIAGE, seed=3)
    eye = np.array([0.0, 0.0, 1.1])
    R = look_pose(eye, 0.0, 4.0)
    frame = r.render(R, eye, 0)
    assert {lb.tree_id for lb in frame.labels} == {1, 2, 3, 4}
    rng = np.random.default_rng(0)
    pix = []
    for lb in frame.labels:                              # inside and around every stem
        x0, y0, x1, y1 = lb.box_xyxy
        n = 90
        pix.append(np.stack([rng.integers(max(0, x0 - 4), min(640, x1 + 4), n),
                             rng.integers(max(0, y0 - 4), min(400, y1 + 4), n)], axis=1))
    pix.append(np.stack([rng.integers(0, 640, 60), rng.integers(0, 400, 60)], axis=1))
    uv = np.concatenate(pix).astype(np.float64)
    d_cam = rays_by_projectpoints(STRONG, uv)
    truth = truth_ids(sc, eye, d_cam @ R.T)
    got = frame.instance[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    edge = boundary(frame.instance)[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    wrong = got != truth
    assert (truth > 0).sum() > 100                       # the sample really covers stems
    assert wrong.mean() <= 0.03
    assert not np.any(wrong & ~edge), "only silhouette pixels may disagree"


# ------------------------------------------------------------------------- lens model
def test_stem_projects_where_opencv_says() -> None:
    d_axis = 5.0
    az = math.radians(28.0)                               # well off the optical axis
    c = np.array([d_axis * math.cos(az), d_axis * math.sin(az), 0.0])
    radius = 0.2
    sc = scene_of((stem(1, c[0], c[1], dbh_cm=2 * radius * 100.0),))
    r = CameraRenderer(sc, STRONG, style=NO_FOLIAGE, seed=0)
    eye = np.array([0.0, 0.0, 1.0])
    R = look_pose(eye, 0.0)
    frame = r.render(R, eye, 0)
    K = np.array([[STRONG.fx, 0, STRONG.cx], [0, STRONG.fy, STRONG.cy], [0, 0, 1.0]])
    rvec, _ = cv2.Rodrigues(R.T)
    tvec = -R.T @ eye
    to_c = (eye[:2] - c[:2]) / np.linalg.norm(eye[:2] - c[:2])
    perp = np.array([-to_c[1], to_c[0]])
    beta = math.acos(radius / np.linalg.norm(eye[:2] - c[:2]))
    checked = 0
    for h in (0.4, 0.8, 1.3, 1.9):
        tangents = np.array([[*(c[:2] + radius * (math.cos(beta) * to_c + s * math.sin(beta)
                                                  * perp)), h] for s in (-1.0, 1.0)])
        uv, _ = cv2.projectPoints(tangents, rvec, tvec, K, np.array(STRONG.dist))
        uv = uv.reshape(-1, 2)
        pin, _ = cv2.projectPoints(tangents, rvec, tvec, K, np.zeros(5))
        assert np.abs(pin.reshape(-1, 2) - uv).max() > 3.0   # distortion matters here
        row = round(float(uv[:, 1].mean()))
        cols = np.flatnonzero(frame.instance[row] == 1)
        assert cols.size > 0
        u_lo, u_hi = sorted(uv[:, 0])
        assert abs(cols.min() - u_lo) <= 1.0 and abs(cols.max() - u_hi) <= 1.0
        checked += 1
    assert checked == 4


def test_undistorted_rays_reproject_onto_their_pixels() -> None:
    K = np.array([[STRONG.fx, 0, STRONG.cx], [0, STRONG.fy, STRONG.cy], [0, 0, 1.0]])
    u, v = np.meshgrid(np.linspace(0, 639, 33), np.linspace(0, 399, 21))
    d = undistorted_rays(STRONG, u, v).reshape(-1, 3)
    uv, _ = cv2.projectPoints(d, np.zeros(3), np.zeros(3), K, np.array(STRONG.dist))
    assert np.abs(uv.reshape(-1, 2) - np.stack([u.ravel(), v.ravel()], 1)).max() < 0.01


# ------------------------------------------------------------------------- determinism, style
def test_same_seed_and_pose_give_identical_pixels(forest: Scene, forest_frame) -> None:
    _, frame, R, eye = forest_frame
    again = CameraRenderer(forest, CALIB, style=RenderStyle(), seed=1).render(R, eye, 0)
    assert np.array_equal(again.rgb, frame.rgb)
    assert np.array_equal(again.instance, frame.instance)
    assert again.labels == frame.labels
    other_seed = CameraRenderer(forest, CALIB, style=RenderStyle(), seed=2).render(R, eye, 0)
    assert not np.array_equal(other_seed.rgb, frame.rgb)


def test_frame_index_changes_noise_not_geometry(forest_frame) -> None:
    r, frame, R, eye = forest_frame
    nxt = r.render(R, eye, 1)
    assert not np.array_equal(nxt.rgb, frame.rgb)
    assert np.array_equal(nxt.instance, frame.instance)


def test_styles_change_appearance_but_not_stem_geometry() -> None:
    sc = scene_of((stem(1, 6.0, 0.5), stem(2, 9.0, -1.5, lobes=True), stem(3, 14.0, 2.0)))
    eye = np.array([0.0, 0.0, 1.0])
    R = look_pose(eye, 0.0, 2.0)
    rng = np.random.default_rng(5)
    frames = []
    for _ in range(3):
        style = dataclasses.replace(RenderStyle.random(rng), crown_density=0.0, clutter=0.0)
        frames.append(CameraRenderer(sc, CALIB, style=style, seed=0).render(R, eye, 0))
    for f in frames[1:]:
        assert np.array_equal(f.instance, frames[0].instance)
        assert np.abs(f.rgb.astype(int) - frames[0].rgb.astype(int)).mean() > 3.0
    a = RenderStyle.random(np.random.default_rng(11))
    assert a == RenderStyle.random(np.random.default_rng(11))


@settings(max_examples=6, deadline=None)
@given(yaw=st.floats(-180.0, 180.0), east=st.floats(-12.0, 12.0), pitch=st.floats(-8.0, 12.0))
def test_labels_agree_with_pixels_for_any_pose(forest_frame, yaw, east, pitch) -> None:
    r, _, _, _ = forest_frame
    lane = r.scene.lanes_north_m[0]
    eye = np.array([east, lane, float(r.scene.terrain.height(np.array(east),
                                                               np.array(lane))) + 0.9])
    frame = r.render(look_pose(eye, yaw, pitch), eye, 3)
    ids = set(np.unique(frame.instance).tolist()) - {0}
    assert {lb.tree_id for lb in frame.labels} == ids
    for lb in frame.labels:
        assert iou(lb.box_xyxy, mask_box(frame.instance, lb.tree_id)) >= 0.9


# ------------------------------------------------------------------------- stem pre-tests
PINHOLE = CameraCalibration(640, 400, 400.0, 400.0, 320.0, 200.0, (0.0, 0.0, 0.0, 0.0, 0.0))


class CountingRenderer(CameraRenderer):
    """The renderer, counting the candidate pixels its stems are ray-cast at."""

    n_candidates = 0

    def _cast_stems(self, fb, rot, o, parts):
        self.n_candidates += sum(int(p[1].size) for p in parts)
        return super()._cast_stems(fb, rot, o, parts)


class UntrimmedRenderer(CountingRenderer):
    """The same renderer without the stems' conservative pre-tests (the per-row trim to the
    bounding cylinder and the whole-stem view cull)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._pinhole = False                           # no row trim

    def _stems_in_view(self, idx, R, o):
        return np.ones(idx.size, bool)


@pytest.fixture(scope="module")
def pinhole_pair(forest: Scene) -> tuple[CountingRenderer, UntrimmedRenderer]:
    style = RenderStyle.random(np.random.default_rng(5))
    return (CountingRenderer(forest, PINHOLE, style=style, seed=2),
            UntrimmedRenderer(forest, PINHOLE, style=style, seed=2))


def assert_same_frame(a: RenderedFrame, b: RenderedFrame) -> None:
    assert np.array_equal(a.instance, b.instance)
    assert np.array_equal(a.rgb, b.rgb)
    assert a.labels == b.labels


@settings(max_examples=8, deadline=None)
@given(yaw=st.floats(-180.0, 180.0), east=st.floats(-14.0, 14.0), north=st.floats(-3.0, 3.0),
       pitch=st.floats(-40.0, 70.0))
def test_stem_pretests_change_no_pixel(pinhole_pair, yaw, east, north, pitch) -> None:
    trimmed, full = pinhole_pair
    sc = trimmed.scene
    n = sc.lanes_north_m[0] + north
    eye = np.array([east, n, float(sc.terrain.height(np.array(east), np.array(n))) + 0.9])
    R = look_pose(eye, yaw, pitch)
    assert_same_frame(trimmed.render(R, eye, 1), full.render(R, eye, 1))


def test_stem_pretests_cut_candidates_and_keep_near_stems(pinhole_pair) -> None:
    """Close to a leaning, lobed stem (looking along it, across it, and from inside its
    bounding cylinder's reach) the pre-tests change no pixel, and over a drive they leave out
    a good part of the candidate pixels."""
    s1 = stem(1, 0.7, 0.1, dbh_cm=40.0, lean_deg=5.0, lean_az=2.0, lobes=True)
    s2 = stem(2, 3.0, -1.0, dbh_cm=25.0)
    sc = scene_of((s1, s2))
    a = CountingRenderer(sc, PINHOLE, style=NO_FOLIAGE, seed=1)
    b = UntrimmedRenderer(sc, PINHOLE, style=NO_FOLIAGE, seed=1)
    eye = np.array([0.0, 0.0, 1.2])
    for yaw, pitch in ((8.0, 0.0), (8.0, 60.0), (8.0, 85.0), (40.0, -30.0), (-60.0, 20.0),
                       (180.0, 0.0)):
        R = look_pose(eye, yaw, pitch)
        fa, fb = a.render(R, eye, 0), b.render(R, eye, 0)
        assert_same_frame(fa, fb)
    near = a.render(look_pose(eye, 8.0, 0.0), eye, 0)
    assert {lb.tree_id for lb in near.labels} == {1, 2}
    trimmed, full = pinhole_pair
    trimmed.n_candidates = full.n_candidates = 0
    lane = trimmed.scene.lanes_north_m[0]
    for east in (-10.0, -4.0, 2.0, 8.0):
        eye = np.array([east, lane, float(trimmed.scene.terrain.height(
            np.array(east), np.array(lane))) + 0.9])
        R = look_pose(eye, 90.0, 2.0)
        assert_same_frame(trimmed.render(R, eye, 0), full.render(R, eye, 0))
    assert 0 < trimmed.n_candidates < 0.85 * full.n_candidates


def test_frame_at_rest_equals_a_full_render(forest: Scene, forest_frame) -> None:
    """At an unchanged pose the renderer reuses the scene render: the frame must equal what a
    fresh renderer makes of that frame index, and must not share arrays with the last one."""
    _, _, R, eye = forest_frame
    style = RenderStyle.random(np.random.default_rng(8))
    r = CameraRenderer(forest, PINHOLE, style=style, seed=4)
    first = r.render(R, eye, 10)
    first.instance[:] = -1                              # a caller scribbling on its frame
    again = r.render(R, eye, 11)
    assert set(r.last_timings_ms) == {"post"}           # the reuse path really ran
    fresh = CameraRenderer(forest, PINHOLE, style=style, seed=4).render(R, eye, 11)
    assert_same_frame(again, fresh)
    assert not np.array_equal(again.rgb, first.rgb)     # new noise and exposure flicker
    moved = r.render(R, eye + np.array([1e-3, 0.0, 0.0]), 12)
    assert "stems" in r.last_timings_ms and moved.labels


# ------------------------------------------------------------------------- bad input
def test_bad_input_raises_typed_errors(forest: Scene) -> None:
    with pytest.raises(ValueError, match="calibration"):
        CameraRenderer(forest, dataclasses.replace(CALIB, fx=0.0), style=RenderStyle(), seed=0)
    r = CameraRenderer(forest, CALIB, style=NO_FOLIAGE, seed=0)
    with pytest.raises(ValueError, match="finite"):
        r.render(np.eye(3), np.array([0.0, np.nan, 1.0]), 0)
    with pytest.raises(ValueError, match="uint8"):
        encode_jpeg(np.zeros((4, 4, 3), np.float32))


def test_extreme_views_and_empty_scene_render(forest: Scene) -> None:
    small = CameraCalibration(161, 101, 100.0, 100.0, 80.3, 50.1, (0.04, 0.0, 0.0, 0.0, 0.0))
    r = CameraRenderer(forest, small, style=RenderStyle.random(np.random.default_rng(1)), seed=0)
    lane = forest.lanes_north_m[1]
    eye = np.array([0.0, lane, float(forest.terrain.height(np.array(0.0), np.array(lane))) + 0.9])
    down = r.render(look_pose(eye, 30.0, -85.0), eye, 0)     # the lane's floor only
    assert down.rgb.shape == (101, 161, 3) and not down.labels
    assert down.rgb.std() > 2.0
    up = r.render(look_pose(eye, 30.0, 85.0), eye, 0)
    assert up.rgb.mean() > down.rgb.mean()                    # sky above, floor below
    empty = dataclasses.replace(forest, stems=(), shrubs=(), logs=())
    f = CameraRenderer(empty, small, style=RenderStyle(), seed=0).render(
        look_pose(eye, 0.0), eye, 0)
    assert not f.labels and not f.instance.any()
