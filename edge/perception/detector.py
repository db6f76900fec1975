"""ONNX stem detector for the edge: one onnxruntime session, letterbox, ultralytics decoding, NMS.

``OnnxDetector(path)`` runs any model in the ultralytics YOLOv8 / YOLO11 export layout unchanged
(the committed ``models/stem_detector*.onnx`` are in that layout too):

- input ``1 x 3 x H x W`` float (RGB, 0..1, letterboxed: aspect kept, centred, grey 114 padding);
  H x W from the ``imgsz`` metadata, else the input's static shape; a model whose input H and W
  are dynamic (``yolo export dynamic=True``) gets the "rect" letterbox instead, padded only to
  the next multiple of its ``stride`` (a 16:10 frame at imgsz 640: 640 x 416, 35 % fewer pixels
  than 640 x 640), as ultralytics feeds such models;
- detect: one output ``1 x (4 + nc) x N``: (cx, cy, w, h) in input pixels, then nc class scores
  (already after the sigmoid);
- segment: that output carries ``nm`` mask coefficients after the scores,
  ``1 x (4 + nc + nm) x N``, and a second output ``1 x nm x Hm x Wm`` holds the prototypes;
  an instance mask is sigmoid(coefficients . prototypes) > 0.5 inside its box;
- end-to-end exports (``end2end`` metadata, YOLOv10 / YOLO26): ``1 x K x (6 [+ nm])`` rows of
  x1 y1 x2 y2 score class, already suppressed.

Which layout a model has is read from its output shapes and its ``metadata_props`` (``names``,
``imgsz``, ``stride``, ``task``, ``end2end`` as ultralytics writes them). Boxes come back in
pixels of the original image (continuous coordinates, x right, y down), clipped to it.

The session is configured for a small shared CPU: ``intra_threads`` / ``inter_threads`` from the
caller's config, sequential execution and no spin-waiting of idle threads
(``session.intra_op.allow_spinning = 0``), so the detector leaves the cores to the LiDAR path
between frames.
"""

from __future__ import annotations

import ast
import logging
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from edge.errors import InputError
from edge.perception.detection import Detection

log = logging.getLogger(__name__)

PAD_VALUE = 114
MODELS_DIR = Path(__file__).resolve().parents[2] / "models"


def default_model_path() -> Path:
    """The committed INT8 stem detector, ``models/stem_detector_int8.onnx`` of the checkout."""
    return MODELS_DIR / "stem_detector_int8.onnx"


@dataclass(frozen=True)
class DetectorConfig:
    """Run-time settings of the detector.

    ``score_threshold``: minimum class score kept; ``iou_threshold``: NMS overlap (IoU) above
    which the lower-scored box of the same class is dropped; ``max_detections`` per image;
    ``max_candidates``: highest-scored boxes that enter NMS; thread counts of the session.
    """

    score_threshold: float = 0.25
    iou_threshold: float = 0.5
    max_detections: int = 100
    max_candidates: int = 1000
    intra_threads: int = 1
    inter_threads: int = 1


@dataclass(frozen=True)
class ModelLayout:
    """What a model's outputs mean, read from their shapes and the metadata."""

    input_name: str
    input_hw: tuple[int, int]
    input_dtype: type
    names: dict[int, str]
    task: str                 # "detect" | "segment"
    end2end: bool
    dynamic_hw: bool          # input H and W are dynamic: rect letterbox (padded to ``stride``)
    det_output: int           # index of the detection output
    proto_output: int | None  # index of the prototypes (segment)
    n_masks: int              # nm: mask coefficients per box (0 for detect)
    stride: int


@dataclass(frozen=True)
class Letterbox:
    """Scale and padding that map original pixels to input pixels: u_in = u * scale + pad_x;
    ``input_hw`` the input's (H, W) px."""

    scale: float
    pad_x: float
    pad_y: float
    input_hw: tuple[int, int]


def letterbox(image_bgr: np.ndarray, hw: tuple[int, int], stride: int | None = None,
              out: np.ndarray | None = None) -> tuple[np.ndarray, Letterbox]:
    """(1 x 3 x H x W float32 RGB 0..1 tensor, its Letterbox) of an H0 x W0 x 3 uint8 BGR image,
    as ultralytics letterboxes (aspect kept, centred, grey 114) into ``hw``; with ``stride``
    (rect), padded only to the next multiple of it. Shrinking is area-averaged.

    ``out``: a float32 array written and returned as the tensor where its shape is the
    tensor's (a fresh 3 MB array per frame costs more in page faults than the writing)."""
    h0, w0 = image_bgr.shape[:2]
    h, w = hw
    r = min(h / h0, w / w0)
    nw, nh = round(w0 * r), round(h0 * r)
    if stride:
        h, w = min(h, -(-nh // stride) * stride), min(w, -(-nw // stride) * stride)
    small = image_bgr
    if (nw, nh) != (w0, h0):    # resize in BGR (channel order does not matter), flip after
        method = Image.Resampling.BOX if r < 1 else Image.Resampling.BILINEAR
        small = np.asarray(Image.fromarray(np.ascontiguousarray(image_bgr)).resize(
            (nw, nh), method, reducing_gap=2.0 if r < 0.5 else None))
    dw, dh = (w - nw) / 2, (h - nh) / 2
    top, left = round(dh - 0.1), round(dw - 0.1)
    if out is not None and out.shape == (1, 3, h, w) and out.dtype == np.float32:
        x = out
        x.fill(PAD_VALUE)
    else:
        x = np.full((1, 3, h, w), PAD_VALUE, np.float32)  # planar RGB, written in one pass each
    x[0, :, top:top + nh, left:left + nw] = small.transpose(2, 0, 1)[::-1]
    x *= np.float32(1.0 / 255.0)
    return x, Letterbox(r, float(left), float(top), (h, w))


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix (len(a), len(b)) of xyxy boxes."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0.0, None), axis=2)
    area_a = np.prod(np.clip(a[:, 2:] - a[:, :2], 0.0, None), axis=1)
    area_b = np.prod(np.clip(b[:, 2:] - b[:, :2], 0.0, None), axis=1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float,
        classes: np.ndarray | None = None) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression, best score first.

    Vectorised as Cluster-NMS (Zheng et al. 2021): the suppression matrix is iterated to its
    fixed point, which is exactly the greedy result; boxes of different ``classes`` never
    suppress each other.
    """
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    order = np.argsort(-scores, kind="stable")
    b = boxes[order].astype(np.float64)
    iou = np.triu(box_iou(b, b), k=1)          # iou[j, i], j scored higher than i
    if classes is not None:
        c = classes[order]
        iou *= c[:, None] == c[None, :]
    over = iou > iou_threshold
    keep = np.ones(len(b), bool)
    for _ in range(len(b)):
        new = ~np.any(over & keep[:, None], axis=0)
        if np.array_equal(new, keep):
            break
        keep = new
    return order[keep]


def _parse_meta(meta: dict[str, str]) -> dict[str, object]:
    out: dict[str, object] = {}
    for k, v in meta.items():
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def inspect_model(session, path: Path | str = "model") -> ModelLayout:
    """The ModelLayout of an onnxruntime session; InputError if it is not an ultralytics-layout
    detect or segment export."""
    meta = _parse_meta(dict(session.get_modelmeta().custom_metadata_map))
    inputs = session.get_inputs()
    if len(inputs) != 1 or len(inputs[0].shape) != 4:
        raise InputError(f"{path}: expected one 1 x 3 x H x W image input, the model has "
                         f"{[(i.name, i.shape) for i in inputs]}")
    inp = inputs[0]
    imgsz = meta.get("imgsz")
    if isinstance(imgsz, int):
        hw = (imgsz, imgsz)
    elif isinstance(imgsz, list | tuple) and len(imgsz) in (1, 2):
        hw = (int(imgsz[0]), int(imgsz[-1]))
    elif all(isinstance(d, int) for d in inp.shape[2:]):
        hw = (int(inp.shape[2]), int(inp.shape[3]))
    else:
        raise InputError(f"{path}: the input size is dynamic and the metadata gives no imgsz; "
                         "export with a fixed imgsz")
    dtype = np.float16 if "float16" in inp.type else np.float32
    names_raw = meta.get("names")
    names = ({int(k): str(v) for k, v in names_raw.items()} if isinstance(names_raw, dict)
             else {})
    outs = session.get_outputs()
    det = [i for i, o in enumerate(outs) if len(o.shape) == 3]
    proto = [i for i, o in enumerate(outs) if len(o.shape) == 4]
    if len(det) != 1 or len(proto) > 1:
        raise InputError(f"{path}: not an ultralytics detect/segment export: outputs "
                         f"{[(o.name, o.shape) for o in outs]}; expected 1 x (4+nc) x N "
                         "(and 1 x 32 x H x W prototypes for segmentation)")
    nm = 0
    if proto:
        nm_dim = outs[proto[0]].shape[1]
        if not isinstance(nm_dim, int):
            raise InputError(f"{path}: the prototype output has a dynamic channel count")
        nm = int(nm_dim)
    end2end = bool(meta.get("end2end", False))
    stride = meta.get("stride", 32)
    dynamic = not all(isinstance(d, int) for d in inp.shape[2:])
    return ModelLayout(inp.name, hw, dtype, names, "segment" if proto else "detect", end2end,
                       dynamic, det[0], proto[0] if proto else None, nm,
                       int(stride) if isinstance(stride, int) else 32)


class OnnxDetector:
    """A ``Detector`` over one ONNX model in the ultralytics layout (see the module doc)."""

    def __init__(self, model_path: str | Path | None = None,
                 config: DetectorConfig | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(model_path) if model_path is not None else default_model_path()
        self.config = config or DetectorConfig()
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such model file; give an ONNX model with --model")
        so = ort.SessionOptions()
        so.intra_op_num_threads = max(1, int(self.config.intra_threads))
        so.inter_op_num_threads = max(1, int(self.config.inter_threads))
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.add_session_config_entry("session.inter_op.allow_spinning", "0")
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=so,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
            raise InputError(f"{self.path}: not a loadable ONNX model ({exc})") from exc
        self.layout = inspect_model(self.session, self.path)
        self._buffer = threading.local()  # each thread's input tensor, reused frame to frame

    def __reduce__(self) -> tuple[type[OnnxDetector], tuple[str, DetectorConfig]]:
        """Pickled as its model file and config: unpickled (in a window worker) it opens its
        own session on the file."""
        return OnnxDetector, (str(self.path), self.config)

    @property
    def names(self) -> dict[int, str]:
        return self.layout.names

    def infer(self, image_bgr: np.ndarray) -> tuple[list[np.ndarray], Letterbox]:
        """Raw model outputs for one BGR image, and the letterbox used."""
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise InputError(f"detector input must be H x W x 3 uint8 BGR, got "
                             f"{image_bgr.dtype} {image_bgr.shape}")
        buffer = getattr(self._buffer, "x", None)
        x, lb = self.letterbox(image_bgr, out=buffer)
        self._buffer.x = x
        outs = self.session.run(
            None, {self.layout.input_name: x.astype(self.layout.input_dtype, copy=False)})
        return [np.asarray(o, np.float32) for o in outs], lb

    def letterbox(self, image_bgr: np.ndarray, out: np.ndarray | None = None
                  ) -> tuple[np.ndarray, Letterbox]:
        """The model's input tensor for one BGR image (square, or rect for a dynamic input);
        ``out`` as for ``letterbox``."""
        lay = self.layout
        return letterbox(image_bgr, lay.input_hw, lay.stride if lay.dynamic_hw else None, out)

    def detect(self, image: np.ndarray) -> list[Detection]:
        """Stem detections in pixels of ``image`` (H x W x 3 uint8 BGR), best score first."""
        outs, lb = self.infer(image)
        return self.decode(outs, lb, image.shape[:2])

    def decode(self, outs: list[np.ndarray], lb: Letterbox,
               image_hw: tuple[int, int]) -> list[Detection]:
        """Detections from raw outputs (see the module doc for the layouts)."""
        cfg, lay = self.config, self.layout
        pred = outs[lay.det_output][0]
        nm = lay.n_masks
        if lay.end2end:
            rows = pred if pred.shape[-1] == 6 + nm else pred.T
            boxes, scores, cls = rows[:, :4], rows[:, 4], rows[:, 5].astype(np.int64)
            coefs = rows[:, 6:6 + nm]
            sel = np.flatnonzero(scores >= cfg.score_threshold)
        else:
            nc = len(lay.names) if lay.names else None
            if nc is None or pred.shape[0] != 4 + nc + nm:
                if pred.shape[0] > pred.shape[1]:      # (N, C) exports
                    pred = pred.T
                nc = pred.shape[0] - 4 - nm
            if nc < 1:
                raise InputError(f"{self.path}: detection output {outs[lay.det_output].shape} "
                                 f"has no class rows (with {nm} mask coefficients)")
            cls_scores = pred[4:4 + nc]
            cls = np.argmax(cls_scores, axis=0)
            scores = cls_scores[cls, np.arange(pred.shape[1])]
            cand = np.flatnonzero(scores >= cfg.score_threshold)
            if len(cand) > cfg.max_candidates:
                cand = cand[np.argsort(-scores[cand], kind="stable")[:cfg.max_candidates]]
            xywh = pred[:4, cand].T
            boxes = np.concatenate([xywh[:, :2] - xywh[:, 2:] / 2, xywh[:, :2] + xywh[:, 2:] / 2],
                                   axis=1)
            scores, cls = scores[cand], cls[cand]
            coefs = pred[4 + nc:4 + nc + nm, cand].T
            sel = nms(boxes, scores, cfg.iou_threshold, cls)
        sel = sel[np.argsort(-scores[sel], kind="stable")][:cfg.max_detections]
        h0, w0 = image_hw
        b = boxes[sel].astype(np.float64)
        b[:, [0, 2]] = np.clip((b[:, [0, 2]] - lb.pad_x) / lb.scale, 0.0, w0)
        b[:, [1, 3]] = np.clip((b[:, [1, 3]] - lb.pad_y) / lb.scale, 0.0, h0)
        masks: list[np.ndarray | None] = [None] * len(sel)
        if lay.proto_output is not None and len(sel):
            masks = self._masks(outs[lay.proto_output][0], coefs[sel], b, lb, image_hw)
        dets = []
        for k in range(len(sel)):
            label = lay.names.get(int(cls[sel[k]]), str(int(cls[sel[k]])))
            if b[k, 2] - b[k, 0] <= 0 or b[k, 3] - b[k, 1] <= 0:
                continue
            dets.append(Detection(tuple(float(v) for v in b[k]), float(scores[sel[k]]), label,
                                  masks[k]))
        return dets

    def _masks(self, protos: np.ndarray, coefs: np.ndarray, boxes: np.ndarray, lb: Letterbox,
               image_hw: tuple[int, int]) -> list[np.ndarray]:
        """Boolean H x W masks: sigmoid(coefs . protos) > 0.5 sampled bilinearly at each original
        pixel centre inside the detection's box (prototypes cover the letterboxed input)."""
        from scipy.ndimage import map_coordinates

        nm, mh, mw = protos.shape
        logits = (coefs.astype(np.float32) @ protos.reshape(nm, -1)).reshape(-1, mh, mw)
        ih, iw = lb.input_hw
        sy, sx = mh / ih, mw / iw
        h0, w0 = image_hw
        out = []
        for k, (x1, y1, x2, y2) in enumerate(boxes):
            m = np.zeros((h0, w0), bool)
            u0, v0 = int(np.floor(x1)), int(np.floor(y1))
            u1, v1 = int(np.ceil(x2)), int(np.ceil(y2))
            if u1 > u0 and v1 > v0:
                vv, uu = np.mgrid[v0:v1, u0:u1]
                px = ((uu + 0.5) * lb.scale + lb.pad_x) * sx - 0.5
                py = ((vv + 0.5) * lb.scale + lb.pad_y) * sy - 0.5
                val = map_coordinates(logits[k], [py.ravel(), px.ravel()], order=1, mode="nearest")
                m[v0:v1, u0:u1] = (val > 0.0).reshape(vv.shape)   # sigmoid > 0.5
            out.append(m)
        return out
