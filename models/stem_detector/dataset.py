"""Training data for the stem detector: frames rendered straight through the simulator's camera
(``edge.sim.camera.CameraRenderer``, no LiDAR), with domain randomisation, split scene-wise.

Every scene is its own forest (``make_scene(seed, ...)`` with randomised density, DBH, lean,
undergrowth, logs) and its own camera (image aspect 16:10 or 4:3, horizontal field of view
60-100 deg, radial distortion); each group of ``GROUP`` = 3 consecutive scenes shares one render
style (``RenderStyle.random``: bark colour and texture, sun, overcast, haze, white balance, blur,
noise, clutter, foliage) and its procedural texture set, which is most of a renderer's set-up
time. Each frame is taken from a random pose near a strip road: height 0.5-2.5 m, any heading
(along the road, oblique, sideways), pitch -15..+20 deg, roll +-8 deg (so stems appear tilted).

Frames are rendered at ``--render-w`` = 640 px wide, letterboxed to ``--imgsz`` square (320 for
cycles 1-3, 640 for cycle 4, where a 640-wide frame is used unscaled; aspect kept, grey 114
padding, centred, as ultralytics letterboxes) and cached as one uint8 array per split:
``OUT/<split>_images.npy`` (N, imgsz, imgsz, 3) RGB and ``OUT/<split>_boxes.npy`` (M, 8) float32
rows ``frame, x1, y1, x2, y2, visible_px, distance_m, scale`` (box in letterboxed input pixels,
``visible_px`` in rendered pixels, ``distance_m`` camera to the stem axis at 1.3 m, ``scale`` =
input px per rendered px). Splits use disjoint scene seeds (train 10000-10059, val 20000-20008,
test 30000-30014; 20 frames each). Each scene is cached in ``OUT/scenes/<seed>.npz`` first, so an
interrupted run resumes.

Usage (from the repository root)::

    nice -n 10 python -m models.stem_detector.dataset --out /tmp/detector_data --workers 2
    nice -n 10 python -m models.stem_detector.dataset --out /tmp/detector_data640 --imgsz 640
"""

from __future__ import annotations

import argparse
import json
import math
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

IMGSZ = 320
RENDER_W = 640

#: split -> (first scene seed, number of scenes); seeds never overlap between splits
SPLITS = {"train": (10_000, 60), "val": (20_000, 9), "test": (30_000, 15)}
#: frames rendered per scene, per split (frames are cheap next to a scene's set-up)
FRAMES = {"train": 20, "val": 20, "test": 20}
#: scenes per render style: the scenes of a group share one style and its procedural texture set
#: (the textures are most of a renderer's set-up time); forest, terrain, camera and poses differ
GROUP = 3


def letterbox_params(w: int, h: int, size: int = IMGSZ) -> tuple[float, int, int, int, int]:
    """(scale, new_w, new_h, pad_x, pad_y) of the centred ultralytics letterbox of a w x h image."""
    r = min(size / w, size / h)
    nw, nh = round(w * r), round(h * r)
    return r, nw, nh, (size - nw) // 2, (size - nh) // 2


def _camera_rotation(heading: float, pitch_up: float, roll: float) -> np.ndarray:
    """R_site_cam for an optical camera looking at ENU heading ``heading`` (rad, CCW from east),
    tilted up by ``pitch_up`` and rolled by ``roll`` about its optical axis (rad)."""
    f = np.array([math.cos(heading), math.sin(heading), 0.0])
    r = np.array([math.sin(heading), -math.cos(heading), 0.0])
    d = np.array([0.0, 0.0, -1.0])
    r0 = np.column_stack([r, d, f])
    cp, sp = math.cos(pitch_up), math.sin(pitch_up)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    cr, sr = math.cos(roll), math.sin(roll)
    rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return r0 @ rx @ rz


_TEXTURES: dict[int, dict] = {}


def render_scene(seed: int, style=None, texture_seed: int | None = None, n_frames: int = 20,
                 imgsz: int = IMGSZ, render_w: int = RENDER_W
                 ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Render ``n_frames`` frames of scene ``seed`` letterboxed to ``imgsz`` x ``imgsz``:
    (images, boxes, info).

    ``style`` (default: drawn from the seed) and ``texture_seed`` (default: the seed) let a group
    of scenes share one style and one texture set."""
    import cv2

    import edge.sim.render.renderer as renderer_mod
    from drivers.messages import CameraCalibration
    from edge.sim.camera import CameraRenderer, RenderStyle
    from edge.sim.render.sprites import _texture_set
    from edge.sim.scene import make_scene

    cv2.setNumThreads(1)
    rng = np.random.default_rng(seed)
    tseed = seed if texture_seed is None else texture_seed

    def shared_textures(_seed, st):
        if tseed not in _TEXTURES:
            _TEXTURES.clear()
            _TEXTURES[tseed] = _texture_set(tseed, st)
        return _TEXTURES[tseed]

    renderer_mod._texture_set = shared_textures
    scene = make_scene(
        seed,
        n_trees=int(rng.integers(20, 90)),
        dbh_mean_cm=float(rng.uniform(14.0, 40.0)),
        dbh_sd_cm=float(rng.uniform(5.0, 15.0)),
        min_spacing_m=float(rng.uniform(1.5, 3.5)),
        max_lean_deg=float(rng.uniform(2.0, 14.0)),
        tall_undergrowth_fraction=float(rng.uniform(0.1, 0.6)),
        n_logs=int(rng.integers(0, 10)),
    )
    w = render_w
    k = render_w / RENDER_W        # same scene, camera and poses at any render width
    h = round((400 if rng.random() < 0.7 else 480) * k)
    hfov = math.radians(rng.uniform(60.0, 100.0))
    fx = w / 2 / math.tan(hfov / 2)
    dist = (float(rng.uniform(-0.2, 0.05)), float(rng.uniform(-0.02, 0.05)), 0.0, 0.0, 0.0)
    calib = CameraCalibration(w, h, fx, fx * float(rng.uniform(0.98, 1.02)),
                              w / 2 + float(rng.normal(0, 4)) * k,
                              h / 2 + float(rng.normal(0, 4)) * k, dist)
    if style is None:
        style = RenderStyle.random(rng)
    renderer = CameraRenderer(scene, calib, style=style, seed=seed)
    scale, nw, nh, px, py = letterbox_params(w, h, imgsz)
    images = np.full((n_frames, imgsz, imgsz, 3), 114, np.uint8)
    rows: list[list[float]] = []
    e0, e1, _, _ = scene.bounds
    for i in range(n_frames):
        lane = float(rng.choice(scene.lanes_north_m))
        e = float(rng.uniform(e0 + 3.0, e1 - 3.0))
        n = lane + float(rng.uniform(-1.4, 1.4))
        z = float(np.asarray(scene.terrain.height(np.array([e]), np.array([n]))).reshape(-1)[0])
        mode = rng.random()
        if mode < 0.45:      # along the road
            heading = float(rng.choice([0.0, math.pi]) + rng.normal(0.0, 0.35))
        elif mode < 0.8:     # oblique
            heading = float(rng.uniform(0.0, 2 * math.pi))
        else:                # sideways, into the stand
            heading = float(rng.choice([0.5, 1.5]) * math.pi + rng.normal(0.0, 0.3))
        R = _camera_rotation(heading, math.radians(rng.uniform(-15.0, 20.0)),
                             math.radians(float(np.clip(rng.normal(0.0, 4.0), -8.0, 8.0))))
        c = np.array([e, n, z + float(rng.uniform(0.5, 2.5))])
        frame = renderer.render(R, c, i)
        small = frame.rgb if (nw, nh) == (w, h) else cv2.resize(
            frame.rgb, (nw, nh), interpolation=cv2.INTER_AREA)
        images[i, py:py + nh, px:px + nw] = small
        for lab in frame.labels:
            x1, y1, x2, y2 = lab.box_xyxy
            rows.append([i, x1 * scale + px, y1 * scale + py, x2 * scale + px, y2 * scale + py,
                         lab.visible_px, lab.distance_m, scale])
    boxes = np.asarray(rows, np.float32).reshape(-1, 8)
    info = {"seed": seed, "width": w, "height": h, "hfov_deg": math.degrees(hfov),
            "k1": dist[0], "n_labels": len(rows)}
    return images, boxes, info


def _group_job(job: tuple[list[int], str, int, int, int]) -> list[str]:
    """Render a group of scenes (one style, one texture set) into one cache file per scene
    (kept, so an interrupted run resumes)."""
    from edge.sim.camera import RenderStyle

    seeds, folder, n_frames, imgsz, render_w = job
    style = RenderStyle.random(np.random.default_rng([seeds[0], 0x57]))
    out = []
    for seed in seeds:
        path = Path(folder) / f"{seed}.npz"
        if not path.exists():
            images, boxes, info = render_scene(seed, style, texture_seed=seeds[0],
                                                n_frames=n_frames, imgsz=imgsz,
                                                render_w=render_w)
            tmp = path.with_suffix(".tmp.npz")
            np.savez(tmp, images=images, boxes=boxes, info=json.dumps(info))
            tmp.rename(path)
        out.append(str(path))
    return out


def build_split(name: str, out: Path, workers: int, imgsz: int = IMGSZ,
                render_w: int = RENDER_W) -> None:
    first, count = SPLITS[name]
    seeds = list(range(first, first + count))
    t0 = time.time()
    scenes = out / "scenes"
    scenes.mkdir(parents=True, exist_ok=True)
    groups = [seeds[i:i + GROUP] for i in range(0, len(seeds), GROUP)]
    jobs = [(g, str(scenes), FRAMES[name], imgsz, render_w) for g in groups]
    with Pool(workers) as pool:
        paths = [p for g in pool.map(_group_job, jobs, chunksize=1) for p in g]
    images, parts, infos = [], [], []
    for p in paths:
        with np.load(p) as z:
            images.append(z["images"])
            b = z["boxes"].copy()
            infos.append(json.loads(str(z["info"])))
        b[:, 0] += sum(len(im) for im in images[:-1])
        parts.append(b)
    images_a = np.concatenate(images)
    boxes = np.concatenate(parts)
    np.save(out / f"{name}_images.npy", images_a)
    np.save(out / f"{name}_boxes.npy", boxes)
    (out / f"{name}_scenes.json").write_text(json.dumps(infos, indent=1))
    print(f"{name}: {len(seeds)} scenes, {len(images_a)} frames, {len(boxes)} stem labels, "
          f"{time.time() - t0:.0f} s", flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/detector_data"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--splits", nargs="+", default=["test", "val", "train"])
    ap.add_argument("--imgsz", type=int, default=IMGSZ,
                    help="letterbox size (320: cycles 1-3; 640: cycle 4)")
    ap.add_argument("--render-w", type=int, default=RENDER_W,
                    help="render width, px (640: cycles 1-3; 1280: cycle 4, the camera's width, "
                         "so frames are area-downscaled into the letterbox as at run time)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.splits:
        build_split(name, args.out, args.workers, args.imgsz, args.render_w)


if __name__ == "__main__":
    main()
