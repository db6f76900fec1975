"""Detection metrics of the stem detector: which stems count, matching, AP (COCO style), recall.

Counted stems (the "ground truth" of every figure in the model card): a stem whose visible box is
at least 16 x 64 px in a 1280 x 800 frame (1280 px wide; 1/80 and 1/20 of the frame width). Boxes
here are in reference pixels, ``REF_PX`` = 320 across the letterboxed frame (a 1280-wide frame
scaled by 1/4), whatever the model's input size, so the rule is ``MIN_W_PX`` = 4 px wide and
``MIN_H_PX`` = 16 px tall; callers scale their boxes (IoU does not change with scale): a
640 x 640 input's boxes by 0.5. Smaller stems are "ignored": a detection that matches one
(IoU >= the threshold) is neither a true nor a false positive, as COCO treats crowd regions.

AP: per IoU threshold, detections of all frames sorted by score, greedy matching per frame
(best IoU among unmatched counted stems, else ignored stems), precision made monotone and sampled
at 101 recall points (COCO). mAP50 = AP at IoU 0.5; mAP50-95 = mean AP over IoU 0.50:0.05:0.95.
"""

from __future__ import annotations

import itertools

import numpy as np

from edge.perception.detector import box_iou

REF_PX = 320.0
MIN_W_PX = 4.0
MIN_H_PX = 16.0


def counted(boxes: np.ndarray, min_w: float = MIN_W_PX) -> np.ndarray:
    """Mask of counted stems among (M, 4) xyxy input-pixel boxes."""
    w = boxes[:, 2] - boxes[:, 0]
    h = boxes[:, 3] - boxes[:, 1]
    return (w >= min_w) & (h >= MIN_H_PX)


def match_frame(det: np.ndarray, scores: np.ndarray, gt: np.ndarray, gt_counted: np.ndarray,
                thr: float) -> tuple[np.ndarray, np.ndarray]:
    """Per detection (sorted by score inside): 1 true positive, 0 false positive, -1 ignored;
    and per counted-stem flag whether it was found. Returns (status (D,), found (G_counted,))."""
    order = np.argsort(-scores, kind="stable")
    status = np.zeros(len(det), np.int8)
    found = np.zeros(len(gt), bool)
    if len(det) == 0 or len(gt) == 0:
        return status, found[gt_counted]
    iou = box_iou(det[order], gt)
    for k, i in enumerate(order):                  # greedy over this frame's detections
        row = iou[k]
        cand = np.where(gt_counted & ~found & (row >= thr), row, -1.0)
        j = int(np.argmax(cand))
        if cand[j] >= thr:
            found[j] = True
            status[i] = 1
        elif np.any((~gt_counted) & (row >= thr)):
            status[i] = -1
    return status, found[gt_counted]


def average_precision(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                      thr: float, min_w: float = MIN_W_PX) -> tuple[float, int, int]:
    """(AP, n_counted, n_found at any score) at IoU ``thr`` over frames of
    (det boxes (D, 4), scores (D,), gt boxes (G, 4))."""
    all_scores, all_status = [], []
    n_gt = 0
    for det, sc, gt in frames:
        c = counted(gt, min_w) if len(gt) else np.zeros(0, bool)
        st, _ = match_frame(det, sc, gt, c, thr)
        all_scores.append(sc)
        all_status.append(st)
        n_gt += int(c.sum())
    sc = np.concatenate(all_scores) if all_scores else np.zeros(0)
    st = np.concatenate(all_status) if all_status else np.zeros(0, np.int8)
    keep = st >= 0
    sc, st = sc[keep], st[keep]
    order = np.argsort(-sc, kind="stable")
    tp = np.cumsum(st[order] == 1)
    fp = np.cumsum(st[order] == 0)
    if n_gt == 0:
        return float("nan"), 0, 0
    recall = tp / n_gt
    precision = tp / np.maximum(tp + fp, 1)
    mpre = np.concatenate([[1.0], precision, [0.0]])
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.flip(np.maximum.accumulate(np.flip(mpre)))
    x = np.linspace(0, 1, 101)
    ap = float(np.mean(mpre[np.searchsorted(mrec, x, side="left").clip(0, len(mpre) - 1)]))
    return ap, n_gt, int(tp[-1]) if len(tp) else 0


def summary(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
            score_threshold: float = 0.25, min_w: float = MIN_W_PX) -> dict[str, float]:
    """mAP50, mAP50-95, and recall / precision at IoU 0.5 for detections >= score_threshold
    (also at 0.1 and at any score), over stems at least ``min_w`` input px wide."""
    ap50, n_gt, n_found_any = average_precision(frames, 0.5, min_w)
    aps = [average_precision(frames, t, min_w)[0] for t in np.arange(0.5, 0.96, 0.05)]
    out = {"mAP50": ap50, "mAP50_95": float(np.mean(aps))}
    for name, thr in (("", score_threshold), ("_at_0.1", 0.1)):
        out[f"recall{name}"], out[f"precision{name}"] = recall_precision(frames, thr, min_w)
    out["recall_any_score"] = n_found_any / max(n_gt, 1)
    out.update({"n_stems": n_gt, "n_frames": len(frames)})
    return out


def recall_precision(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                     score_threshold: float, min_w: float = MIN_W_PX) -> tuple[float, float]:
    """(recall, precision) at IoU 0.5 of the detections scored >= ``score_threshold``."""
    tp = fp = n_gt = 0
    for det, sc, gt in frames:
        k = sc >= score_threshold
        c = counted(gt, min_w) if len(gt) else np.zeros(0, bool)
        st, _ = match_frame(det[k], sc[k], gt, c, 0.5)
        tp += int((st == 1).sum())
        fp += int((st == 0).sum())
        n_gt += int(c.sum())
    return tp / max(n_gt, 1), tp / max(tp + fp, 1)


#: visible-height bins (reference px) of ``by_height``: 16-48 px tall is 64-192 px of a 1280 frame
HEIGHT_BINS = (16.0, 48.0, 96.0, 192.0, float("inf"))


def by_height(frames: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
              bins: tuple[float, ...] = HEIGHT_BINS) -> list[dict[str, float]]:
    """Per visible-height bin of counted stems (reference px): the fraction whose best-IoU
    detection (any score) reaches IoU 0.5 and 0.3, and the median height ratio (detection /
    label) of those best matches with IoU >= 0.3 (> 1: boxes too tall)."""
    best_iou, ratio, heights = [], [], []
    for det, _sc, gt in frames:
        if len(gt) == 0:
            continue
        c = counted(gt)
        g = gt[c]
        if len(g) == 0:
            continue
        h = g[:, 3] - g[:, 1]
        heights.append(h)
        if len(det) == 0:
            best_iou.append(np.zeros(len(g)))
            ratio.append(np.full(len(g), np.nan))
            continue
        iou = box_iou(g, det)
        j = np.argmax(iou, axis=1)
        best_iou.append(iou[np.arange(len(g)), j])
        ratio.append((det[j, 3] - det[j, 1]) / h)
    if not heights:
        return []
    hh, bi, ra = np.concatenate(heights), np.concatenate(best_iou), np.concatenate(ratio)
    out = []
    for lo, hi in itertools.pairwise(bins):
        m = (hh >= lo) & (hh < hi)
        ok = m & (bi >= 0.3)
        out.append({"h_min": lo, "h_max": hi, "n": int(m.sum()),
                    "found_iou50": float((bi[m] >= 0.5).mean()) if m.any() else float("nan"),
                    "found_iou30": float((bi[m] >= 0.3).mean()) if m.any() else float("nan"),
                    "median_h_ratio": float(np.median(ra[ok])) if ok.any() else float("nan")})
    return out
