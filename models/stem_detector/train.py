"""Train the stem detector from scratch on the cached simulator frames (CPU, torch).

Loss: task-aligned assignment (TOOD / ultralytics TaskAlignedAssigner: top-10 cells per stem by
score^0.5 * IoU^6 among cells whose centre lies in the stem's box, widened to at least one
stride so thin stems get cells on every level), BCE on the IoU-aware soft targets, GIoU on the
boxes. Augmentation (per sample, numpy/OpenCV): random scale 0.5-1.6 and shift on the letterbox
canvas, horizontal flip, HSV jitter, grey-world/colour casts, grayscale, blur, noise, random
occluding patches (partial occlusion) and random JPEG re-compression. Weights: EMA.

The input size follows the cached data (``dataset.py --imgsz``): at 640 the crop (384), the
smallest trained box, the occluder size and the blur scale with it, so a 640 run sees the same
content per crop as a 320 run with its 192 crop, at twice the resolution.

Usage (from the repository root; ``nice`` because the cores are shared)::

    nice -n 10 python -m models.stem_detector.train --data /tmp/detector_data \
        --out /tmp/detector_run --epochs 30
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from models.stem_detector import metrics
from models.stem_detector.model import StemNet, anchors, decode_xyxy, flatten

IMGSZ = 320         # reference letterbox size; the cached data may be larger (640: cycle 4)
CROP = 192          # training crop of the 320 canvas (the network is fully convolutional);
                    # scaled with the data's size (384 of a 640 canvas) unless --crop is given
MIN_TRAIN_W, MIN_TRAIN_H = 1.5, 6.0     # smallest trained box at 320, scaled with the data


def load_split(data: Path, name: str) -> tuple[np.ndarray, list[np.ndarray]]:
    images = np.load(data / f"{name}_images.npy", mmap_mode="r")
    rows = np.load(data / f"{name}_boxes.npy")
    per = [np.zeros((0, 4), np.float32) for _ in range(len(images))]
    if len(rows):
        idx = rows[:, 0].astype(int)
        order = np.argsort(idx, kind="stable")
        idx, rows = idx[order], rows[order]
        cuts = np.searchsorted(idx, np.arange(len(images) + 1))
        per = [rows[cuts[i]:cuts[i + 1], 1:5].copy() for i in range(len(images))]
    return images, per


def augment(img: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, crop: int = CROP
            ) -> tuple[np.ndarray, np.ndarray]:
    """One augmented (crop, crop, 3) uint8 RGB sample (a random window of the rescaled,
    shifted, flipped square canvas) and its kept boxes (K, 4) in that window's pixels."""
    size = img.shape[0]
    k = size / IMGSZ                     # canvas px per reference px
    s = float(np.exp(rng.uniform(np.log(0.5), np.log(1.6))))
    c = size / 2
    tx = rng.uniform(-0.25, 0.25) * size * max(s, 1.0)
    ty = rng.uniform(-0.2, 0.2) * size * max(s, 1.0)
    flip = rng.random() < 0.5
    a = np.array([[s * (-1 if flip else 1), 0.0, 0.0], [0.0, s, 0.0]])
    x0, y0 = rng.integers(0, size - crop + 1, 2)
    a[0, 2] = c - a[0, 0] * c + tx - x0
    a[1, 2] = c - s * c + ty - y0
    out = cv2.warpAffine(img, a, (crop, crop), flags=cv2.INTER_AREA if s < 1 else
                         cv2.INTER_LINEAR, borderValue=(114, 114, 114))
    b = boxes.copy()
    if len(b):
        xs = b[:, [0, 2]] * a[0, 0] + a[0, 2]
        ys = b[:, [1, 3]] * s + a[1, 2]
        b = np.column_stack([xs.min(1), ys[:, 0], xs.max(1), ys[:, 1]])
        area0 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        b = b.clip(0, crop)
        area1 = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
        keep = ((b[:, 2] - b[:, 0] >= MIN_TRAIN_W * k) & (b[:, 3] - b[:, 1] >= MIN_TRAIN_H * k)
                & (area1 >= 0.3 * np.maximum(area0, 1e-6)))
        b = b[keep]
    # photometric
    hsv = cv2.cvtColor(out, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + rng.uniform(-8, 8)) % 180
    hsv[..., 1] *= rng.uniform(0.5, 1.5)
    hsv[..., 2] *= rng.uniform(0.55, 1.45)
    out = cv2.cvtColor(hsv.clip(0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
    if rng.random() < 0.3:
        out = (out.astype(np.float32) * rng.uniform(0.8, 1.2, 3)).clip(0, 255).astype(np.uint8)
    if rng.random() < 0.08:
        g = cv2.cvtColor(out, cv2.COLOR_RGB2GRAY)
        out = np.repeat(g[..., None], 3, axis=2)
    if rng.random() < 0.25:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.4, 1.3) * k)
    if rng.random() < 0.3:
        n = rng.normal(0, rng.uniform(2, 8), out.shape)
        out = (out + n).clip(0, 255).astype(np.uint8)
    for _ in range(int(rng.integers(0, 4))):     # occluders: flat or noisy patches
        w, h = (rng.integers(8, 70, 2) * k).astype(int)
        px, py = rng.integers(0, crop - 8, 2)
        col = rng.integers(0, 255, 3)
        out[py:py + h, px:px + w] = (col + rng.normal(0, 12, (min(h, crop - py),
                                     min(w, crop - px), 3))).clip(0, 255).astype(np.uint8)
    if rng.random() < 0.3:
        _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(30, 90))])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return out, b.astype(np.float32)


def batch_tensors(imgs: list[np.ndarray], boxes: list[np.ndarray]
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float().div_(255.0)
    m = max(1, max(len(b) for b in boxes))
    gt = torch.zeros(len(boxes), m, 4)
    mask = torch.zeros(len(boxes), m, dtype=torch.bool)
    for i, b in enumerate(boxes):
        if len(b):
            gt[i, :len(b)] = torch.from_numpy(b)
            mask[i, :len(b)] = True
    return x, gt, mask


def pair_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of broadcast xyxy boxes (..., 4)."""
    lt = torch.maximum(a[..., :2], b[..., :2])
    rb = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    aa = (a[..., 2:] - a[..., :2]).clamp(min=0).prod(-1)
    ab = (b[..., 2:] - b[..., :2]).clamp(min=0).prod(-1)
    return inter / (aa + ab - inter + 1e-9)


def giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    iou = pair_iou(a, b)
    lt = torch.minimum(a[..., :2], b[..., :2])
    rb = torch.maximum(a[..., 2:], b[..., 2:])
    hull = (rb - lt).clamp(min=0).prod(-1)
    lt2 = torch.maximum(a[..., :2], b[..., :2])
    rb2 = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (rb2 - lt2).clamp(min=0).prod(-1)
    union = ((a[..., 2:] - a[..., :2]).prod(-1) + (b[..., 2:] - b[..., :2]).prod(-1) - inter)
    return iou - (hull - union) / (hull + 1e-9)


def ciou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Complete IoU (Zheng et al. 2020, as ultralytics' box loss): IoU minus the normalised
    centre distance and an aspect-ratio term, so a box of the right width but wrong height
    (a stem cut short or run into the crown) is penalised beyond its IoU."""
    iou = pair_iou(a, b)
    lt = torch.minimum(a[..., :2], b[..., :2])
    rb = torch.maximum(a[..., 2:], b[..., 2:])
    c2 = ((rb - lt) ** 2).sum(-1) + 1e-9
    rho2 = (((a[..., :2] + a[..., 2:]) - (b[..., :2] + b[..., 2:])) ** 2).sum(-1) / 4
    wa, ha = (a[..., 2] - a[..., 0]), (a[..., 3] - a[..., 1]).clamp(min=1e-6)
    wb, hb = (b[..., 2] - b[..., 0]), (b[..., 3] - b[..., 1]).clamp(min=1e-6)
    v = (4 / math.pi ** 2) * (torch.atan(wb / hb) - torch.atan(wa / ha)) ** 2
    with torch.no_grad():
        alpha = v / ((v - iou + 1.0) + 1e-7)
    return iou - rho2 / c2 - alpha * v


@torch.no_grad()
def assign(scores: torch.Tensor, pboxes: torch.Tensor, pts: torch.Tensor, strides: torch.Tensor,
           gt: torch.Tensor, gmask: torch.Tensor, topk: int = 10
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Task-aligned assignment: (fg (B, N) bool, target boxes (B, N, 4), target scores (B, N))."""
    m = gt.shape[1]
    cx = (gt[..., 0] + gt[..., 2]) / 2
    cy = (gt[..., 1] + gt[..., 3]) / 2
    hw = torch.maximum((gt[..., 2] - gt[..., 0])[..., None] / 2, strides[None, None] * 0.5)
    hh = torch.maximum((gt[..., 3] - gt[..., 1])[..., None] / 2, strides[None, None] * 0.5)
    inside = ((pts[None, None, :, 0] - cx[..., None]).abs() < hw) & \
             ((pts[None, None, :, 1] - cy[..., None]).abs() < hh) & gmask[..., None]
    iou = pair_iou(pboxes[:, None], gt[:, :, None]).clamp(min=0)          # (B, M, N)
    align = scores[:, None].pow(0.5) * iou.pow(6.0) * inside
    k = min(topk, align.shape[-1])
    top = align.topk(k, dim=-1).indices
    cand = torch.zeros_like(inside)
    cand.scatter_(-1, top, True)
    pos = cand & inside                                               # (B, M, N)
    multi = pos.sum(1) > 1
    if multi.any():
        best = iou.argmax(1)                                          # (B, N)
        one = F.one_hot(best, m).permute(0, 2, 1).bool()
        pos = torch.where(multi[:, None], one & inside, pos)
    fg = pos.any(1)
    gidx = pos.float().argmax(1)                                      # (B, N)
    tboxes = torch.gather(gt, 1, gidx[..., None].expand(-1, -1, 4))
    align = align * pos
    amax = align.amax(-1, keepdim=True)
    imax = (iou * pos).amax(-1, keepdim=True)
    norm = (align * imax / (amax + 1e-9)).amax(1)                     # (B, N)
    return fg, tboxes, norm * fg


def loss_fn(levels, gt, gmask, pts, strides, box_weight: float = 5.0, box_loss: str = "giou"):
    raw, logits = flatten(levels)
    pboxes = decode_xyxy(raw, pts, strides)
    scores = logits[..., 0].sigmoid()
    fg, tboxes, tscore = assign(scores.detach(), pboxes.detach(), pts, strides, gt, gmask)
    denom = tscore.sum().clamp(min=1.0)
    l_cls = F.binary_cross_entropy_with_logits(logits[..., 0], tscore, reduction="sum") / denom
    if fg.any():
        w = tscore[fg]
        fn = ciou if box_loss == "ciou" else giou
        l_box = ((1.0 - fn(pboxes[fg], tboxes[fg])) * w).sum() / denom
    else:
        l_box = pboxes.sum() * 0.0
    return l_cls + box_weight * l_box, float(l_cls.detach()), float(l_box.detach())


@torch.no_grad()
def predict(net: StemNet, images: np.ndarray, batch: int = 32, conf: float = 0.001,
            iou: float = 0.5) -> list[tuple[np.ndarray, np.ndarray]]:
    """(boxes xyxy, scores) per image with the torch model (NMS from the runtime)."""
    from edge.perception.detector import nms

    net.eval()
    pts, strides = anchors(images.shape[1])
    out = []
    for i in range(0, len(images), batch):
        x = torch.from_numpy(np.array(images[i:i + batch])).permute(0, 3, 1, 2).float() / 255
        raw, logits = flatten(net(x))
        boxes = decode_xyxy(raw, pts, strides).numpy()
        sc = logits[..., 0].sigmoid().numpy()
        for b, s in zip(boxes, sc, strict=True):
            k = np.flatnonzero(s >= conf)
            k = k[np.argsort(-s[k])[:1000]]
            keep = nms(b[k], s[k], iou)[:100]
            out.append((b[k][keep], s[k][keep]))
    return out


def evaluate(net: StemNet, images: np.ndarray, gts: list[np.ndarray]) -> dict[str, float]:
    """metrics.summary in reference px (``metrics.REF_PX`` across the letterbox)."""
    preds = predict(net, images)
    r = metrics.REF_PX / images.shape[1]
    return metrics.summary([(b * r, s, g * r) for (b, s), g in zip(preds, gts, strict=True)])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="train the stem detector")
    ap.add_argument("--data", type=Path, default=Path("/tmp/detector_data"))
    ap.add_argument("--out", type=Path, default=Path("/tmp/detector_run"))
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: on a shared 2-core box 2 threads ran 10x slower)")
    ap.add_argument("--minutes", type=float, default=0.0,
                    help="wall-clock budget: the LR schedule runs on max(step fraction, time "
                         "fraction) and training stops when either reaches 1 (0: no budget)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-every", type=int, default=5)
    ap.add_argument("--box-loss", choices=("giou", "ciou"), default="giou",
                    help="box term: GIoU (cycles 1-2) or CIoU (adds centre and aspect terms)")
    ap.add_argument("--box-weight", type=float, default=5.0,
                    help="weight of the box term against the classification BCE")
    ap.add_argument("--crop", type=int, default=0,
                    help="square training crop, px (0: 192 scaled with the data's size)")
    ap.add_argument("--init", type=Path, default=None,
                    help="start from these weights (a second, shorter cosine cycle)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    images, gts = load_split(args.data, "train")
    val_images, val_gts = load_split(args.data, "val")
    images = np.ascontiguousarray(images)
    k = images.shape[1] / IMGSZ
    crop = args.crop or int(round(CROP * k / 32) * 32)
    gts = [g[((g[:, 2] - g[:, 0]) >= MIN_TRAIN_W * k) & ((g[:, 3] - g[:, 1]) >= MIN_TRAIN_H * k)]
           for g in gts]
    net = StemNet()
    if args.init is not None:
        net.load_state_dict(torch.load(args.init, map_location="cpu"))
    ema = copy.deepcopy(net).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    decay_params = [p for n, p in net.named_parameters() if p.ndim > 1]
    other = [p for n, p in net.named_parameters() if p.ndim <= 1]
    opt = torch.optim.AdamW([{"params": decay_params, "weight_decay": 5e-4},
                             {"params": other, "weight_decay": 0.0}], lr=args.lr)
    steps_per_epoch = len(images) // args.batch
    total = steps_per_epoch * args.epochs
    warm = min(300, total // 10) if args.init is None else min(50, total // 20)
    pts, strides = anchors(crop)
    log = []
    step = 0
    t0 = time.time()
    best = -1.0
    budget_s = args.minutes * 60.0
    done = False
    for epoch in range(args.epochs):
        if done:
            break
        net.train()
        perm = rng.permutation(len(images))
        agg = np.zeros(3)
        for it in range(steps_per_epoch):
            frac = step / total
            if budget_s > 0:
                frac = max(frac, (time.time() - t0) / budget_s)
            if frac >= 1.0:
                done = True
                break
            idx = perm[it * args.batch:(it + 1) * args.batch]
            samples = [augment(images[i], gts[i], rng, crop) for i in idx]
            x, gt, gm = batch_tensors([s[0] for s in samples], [s[1] for s in samples])
            lr = args.lr * (step / warm if step < warm else
                            0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))
            for g in opt.param_groups:
                g["lr"] = lr
            loss, lc, lb = loss_fn(net(x), gt, gm, pts, strides, args.box_weight,
                                   args.box_loss)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            step += 1
            d = 0.9998 * (1 - math.exp(-step / 500))
            with torch.no_grad():
                for pe, pn in zip(ema.state_dict().values(), net.state_dict().values(),
                                  strict=True):
                    if pe.dtype.is_floating_point:
                        pe.mul_(d).add_(pn.detach(), alpha=1 - d)
                    else:
                        pe.copy_(pn)
            agg += (loss.item(), lc, lb)
        n_it = max(it + (0 if done else 1), 1)
        rec = {"epoch": epoch + 1, "steps": step, "loss": agg[0] / n_it,
               "cls": agg[1] / n_it, "box": agg[2] / n_it,
               "lr": lr, "minutes": (time.time() - t0) / 60}
        if (epoch + 1) % args.eval_every == 0 or epoch + 1 == args.epochs or done:
            rec.update({f"val_{k}": v for k, v in evaluate(ema, val_images, val_gts).items()})
            if rec["val_mAP50"] > best:
                best = rec["val_mAP50"]
                torch.save(ema.state_dict(), args.out / "best.pt")
        torch.save(ema.state_dict(), args.out / "last.pt")
        log.append(rec)
        print(json.dumps(rec), flush=True)
        (args.out / "log.json").write_text(json.dumps(log, indent=1))


if __name__ == "__main__":
    main()
