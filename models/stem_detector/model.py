"""The stem detector network: a small anchor-free, single-class detector with ReLU everywhere
(quantizes well to INT8), strides 8/16/32, in the ultralytics output layout on export.

Backbone: plain 3x3 conv-BN-ReLU stages with residual blocks (320 -> 160 -> 80 -> 40 -> 20 ->
10 px); neck: a top-down FPN over the stride 8/16/32 maps; head per level: one shared 3x3 conv,
then a 1x1 conv to 4 box distances (left, top, right, bottom from the cell centre, in strides,
through exp) and a 1x1 conv to the class logit.

``StemNet.forward`` returns per-level raw maps for training; ``ExportModel`` wraps it and outputs
``1 x (4 + nc) x N``: (cx, cy, w, h) in input (letterboxed) pixels and sigmoid class scores,
anchors in the order P3 row-major, P4, P5 (as ultralytics detect heads).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

STRIDES = (8, 16, 32)


def cbr(c_in: int, c_out: int, k: int = 3, s: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, s, (k - 1) // 2, bias=False),
                         nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class Res(nn.Module):
    """x + conv3x3(conv1x1(x)), ReLU after the sum."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.a = cbr(c, c // 2, 1)
        self.b = nn.Sequential(nn.Conv2d(c // 2, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(x + self.b(self.a(x)))


class StemNet(nn.Module):
    """``fpn=True``: top-down FPN neck (nearest upsampling); ``fpn=False``: bottom-up only
    (strided convs, no Resize: every op of the body quantizes to an INT8 kernel)."""

    def __init__(self, nc: int = 1, width: tuple[int, ...] = (16, 32, 48, 64, 96),
                 neck: int = 64, fpn: bool = False) -> None:
        super().__init__()
        c1, c2, c3, c4, c5 = width
        self.nc = nc
        self.fpn = fpn
        # patchify stem: a 4x4 stride-4 conv straight to 80 x 80 (no 160 x 160 layer, whose
        # 3-channel input runs slowly as INT8)
        self.s1 = cbr(3, c1, 4, 4)                          # 80
        self.s2 = nn.Sequential(cbr(c1, c2, 3, 1), Res(c2))  # 80
        self.s3 = nn.Sequential(cbr(c2, c3, 3, 2), Res(c3))  # 40, P3
        self.s4 = nn.Sequential(cbr(c3, c4, 3, 2), Res(c4))  # 20, P4
        self.s5 = nn.Sequential(cbr(c4, c5, 3, 2), Res(c5))  # 10, P5
        self.l3, self.l4, self.l5 = cbr(c3, neck, 1), cbr(c4, neck, 1), cbr(c5, neck, 1)
        self.f3, self.f4, self.f5 = cbr(neck, neck), cbr(neck, neck), cbr(neck, neck)
        if not fpn:
            self.d3, self.d4 = cbr(neck, neck, 3, 2), cbr(neck, neck, 3, 2)
        self.head = nn.ModuleList(cbr(neck, neck) for _ in STRIDES)
        self.pred = nn.ModuleList(nn.Conv2d(neck, 4 + nc, 1) for _ in STRIDES)
        for m in self.pred:
            nn.init.constant_(m.bias[:4], 0.5)
            nn.init.constant_(m.bias[4:], -4.6)    # class prior p = 0.01

    def forward(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per level (stride 8, 16, 32): (box raw (B, 4, H, W), class logits (B, nc, H, W))."""
        return [(o[:, :4], o[:, 4:]) for o in self.levels(x)]

    def levels(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Per level (stride 8, 16, 32): (B, 4 + nc, H, W), box raw then class logits."""
        p3 = self.s3(self.s2(self.s1(x)))
        p4 = self.s4(p3)
        p5 = self.s5(p4)
        if self.fpn:
            n5 = self.l5(p5)
            n4 = self.f4(self.l4(p4) + F.interpolate(n5, scale_factor=2.0, mode="nearest"))
            n3 = self.f3(self.l3(p3) + F.interpolate(n4, scale_factor=2.0, mode="nearest"))
            n5 = self.f5(n5)
        else:
            n3 = self.f3(self.l3(p3))
            n4 = self.f4(self.l4(p4) + self.d3(n3))
            n5 = self.f5(self.l5(p5) + self.d4(n4))
        return [self.pred[i](self.head[i](f)) for i, f in enumerate((n3, n4, n5))]


def anchors(imgsz: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell centres (N, 2) in input pixels and their strides (N,), P3 row-major first."""
    pts, strides = [], []
    for s in STRIDES:
        n = imgsz // s
        ys, xs = torch.meshgrid(torch.arange(n, device=device), torch.arange(n, device=device),
                                indexing="ij")
        pts.append(torch.stack([xs, ys], -1).reshape(-1, 2).float() * s + s / 2)
        strides.append(torch.full((n * n,), float(s), device=device))
    return torch.cat(pts), torch.cat(strides)


def flatten(levels: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
    """(box raw (B, N, 4), logits (B, N, nc)) over all levels."""
    boxes = torch.cat([b.flatten(2) for b, _ in levels], 2).transpose(1, 2)
    logits = torch.cat([c.flatten(2) for _, c in levels], 2).transpose(1, 2)
    return boxes, logits


def decode_xyxy(raw: torch.Tensor, pts: torch.Tensor, strides: torch.Tensor) -> torch.Tensor:
    """Box raw (B, N, 4) -> (B, N, 4) x1 y1 x2 y2 in input pixels."""
    d = torch.exp(raw.clamp(max=8.0)) * strides[None, :, None]
    return torch.cat([pts[None] - d[..., :2], pts[None] + d[..., 2:]], -1)


class ExportModel(nn.Module):
    """StemNet with the ultralytics detect output: (1, 4 + nc, N), cx cy w h px, sigmoid scores.

    ``imgsz`` None: the cell centres are computed in the graph from each level's size, so the
    exported model takes any input H x W (multiples of 32; ``export --dynamic``); else they are
    constants for a square ``imgsz`` input."""

    def __init__(self, net: StemNet, imgsz: int | None) -> None:
        super().__init__()
        self.net = net
        self.fixed = imgsz is not None
        if imgsz is not None:
            pts, strides = anchors(imgsz)
            self.register_buffer("pts", pts.T.unsqueeze(0))          # (1, 2, N)
            self.register_buffer("strides", strides.view(1, 1, -1))  # (1, 1, N)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        levels = self.net.levels(x)
        o = torch.cat([v.flatten(2) for v in levels], 2)   # (B, 4 + nc, N)
        if self.fixed:
            pts, strides = self.pts, self.strides
        else:
            cells, steps = [], []
            for v, s in zip(levels, STRIDES, strict=True):
                ys = torch.arange(v.shape[2], dtype=torch.float32)
                xs = torch.arange(v.shape[3], dtype=torch.float32)
                gy, gx = torch.meshgrid(ys, xs, indexing="ij")
                c = torch.stack([gx, gy], 0).reshape(2, -1) * s + s / 2
                cells.append(c)
                steps.append(torch.full_like(c[:1], float(s)))
            pts, strides = torch.cat(cells, 1).unsqueeze(0), torch.cat(steps, 1).unsqueeze(0)
        raw, logits = o[:, :4], o[:, 4:]
        d = torch.exp(raw) * strides
        lt, rb = d[:, :2], d[:, 2:]
        xy = pts + (rb - lt) / 2
        wh = lt + rb
        return torch.cat([xy, wh, torch.sigmoid(logits)], 1)
