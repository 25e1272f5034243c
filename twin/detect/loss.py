"""YOLOv5 v7.0 loss: target assignment, box (CIoU | EIoU | GIoU | DIoU) + objectness + class BCE.

Rules from shared/REFERENCE.md section 2: anchor match when max(r, 1/r) < anchor_t (4.0); each target also
goes to the two nearest neighbour cells (offset 0.5); box loss (1 - IoU-variant).mean() per level;
objectness target = detached plain IoU clamped at 0 (the EIoU value can be negative, section 3); level
balance [4.0, 1.0, 0.4]; gains box 0.05, cls 0.5, obj 1.0 scaled by 3/levels, cls by nc/80, obj by
(imgsz/640)^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from twin.detect.boxes import bbox_iou
from twin.detect.config import BOX_LOSSES
from twin.detect.model import YOLOv5
from twin.errors import ConfigError


@dataclass(frozen=True)
class LossGains:
    """Loss weights before the level/class/size scaling (v7.0 hyp.scratch-low.yaml)."""

    box: float = 0.05
    cls: float = 0.5
    obj: float = 1.0
    anchor_t: float = 4.0


class YoloLoss:
    """Callable loss for a :class:`YOLOv5` in training mode.

    Args:
        model: The detector (its Detect head provides anchors, levels and class count).
        box_loss: One of ``BOX_LOSSES`` ("ciou" for YOLOv5s, "eiou" for YOLOv5s-I).
        imgsz: Training image size [px].
        gains: Base loss gains.
    """

    balance = (4.0, 1.0, 0.4)

    def __init__(self, model: YOLOv5, box_loss: str = "ciou", imgsz: int = 640, gains: LossGains | None = None):
        if box_loss not in BOX_LOSSES:
            raise ConfigError(f"unknown box loss {box_loss!r}; choose one of {list(BOX_LOSSES)}")
        gains = gains or LossGains()
        det = model.detect
        self.box_loss = box_loss
        self.na, self.nc, self.nl = det.na, det.nc, det.nl
        self.anchors = det.anchors  # grid units, (nl, na, 2)
        self.anchor_t = gains.anchor_t
        self.box_gain = gains.box * 3 / self.nl
        self.cls_gain = gains.cls * self.nc / 80 * 3 / self.nl
        self.obj_gain = gains.obj * (imgsz / 640) ** 2 * 3 / self.nl
        self.bce = nn.BCEWithLogitsLoss()

    def __call__(self, preds: list[torch.Tensor], targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Loss of a batch.

        Args:
            preds: Raw head outputs, each ``(B, na, H, W, 5 + nc)``.
            targets: ``(n, 6)`` rows (image index, class, cx, cy, w, h) normalised to [0, 1].

        Returns:
            (total loss times batch size, detached ``(3,)`` box, obj, cls components).
        """
        device = preds[0].device
        lbox = torch.zeros(1, device=device)
        lobj = torch.zeros(1, device=device)
        lcls = torch.zeros(1, device=device)
        tcls, tbox, indices, anchors = self.build_targets(preds, targets)
        for i, pi in enumerate(preds):
            pi = pi.float()
            b, a, gj, gi = indices[i]
            tobj = torch.zeros(pi.shape[:4], dtype=pi.dtype, device=device)
            n = b.shape[0]
            if n:
                pxy, pwh, _, pcls = pi[b, a, gj, gi].split((2, 2, 1, self.nc), 1)
                pxy = pxy.sigmoid() * 2 - 0.5
                pwh = (pwh.sigmoid() * 2) ** 2 * anchors[i]
                pbox = torch.cat((pxy, pwh), 1)
                lbox = lbox + (1.0 - bbox_iou(pbox, tbox[i], self.box_loss)).mean()
                with torch.no_grad():
                    iou = bbox_iou(pbox, tbox[i], "iou")
                tobj[b, a, gj, gi] = iou.detach().clamp(0).to(tobj.dtype)
                if self.nc > 1:
                    t = torch.zeros_like(pcls)
                    t[torch.arange(n, device=device), tcls[i]] = 1.0
                    lcls = lcls + self.bce(pcls, t)
            lobj = lobj + self.bce(pi[..., 4], tobj) * self.balance[i]
        lbox = lbox * self.box_gain
        lobj = lobj * self.obj_gain
        lcls = lcls * self.cls_gain
        bs = preds[0].shape[0]
        return (lbox + lobj + lcls) * bs, torch.cat((lbox, lobj, lcls)).detach()

    def build_targets(self, preds: list[torch.Tensor], targets: torch.Tensor):
        """Assign targets to anchors and cells of every level (v7.0 ``ComputeLoss.build_targets``).

        Returns:
            Per level: class ids, boxes (cx, cy offset from the cell, w, h in grid units), indices
            (image, anchor, grid y, grid x) and the matched anchors (grid units).
        """
        device = targets.device
        na, nt = self.na, targets.shape[0]
        tcls, tbox, indices, anch = [], [], [], []
        gain = torch.ones(7, device=device)
        ai = torch.arange(na, device=device).float().view(na, 1).repeat(1, nt)
        targets = torch.cat((targets.repeat(na, 1, 1), ai[..., None]), 2)  # (na, nt, 7)
        g = 0.5
        off = torch.tensor([[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1]], device=device).float() * g
        for i in range(self.nl):
            anchors = self.anchors[i].to(device)
            shape = preds[i].shape
            gain[2:6] = torch.tensor(shape, device=device)[[3, 2, 3, 2]].float()
            t = targets * gain
            if nt:
                r = t[..., 4:6] / anchors[:, None]
                keep = torch.max(r, 1 / r).max(2)[0] < self.anchor_t
                t = t[keep]
                gxy = t[:, 2:4]
                gxi = gain[[2, 3]] - gxy
                j, k = ((gxy % 1 < g) & (gxy > 1)).T
                l_, m = ((gxi % 1 < g) & (gxi > 1)).T
                sel = torch.stack((torch.ones_like(j), j, k, l_, m))
                t = t.repeat((5, 1, 1))[sel]
                offsets = (torch.zeros_like(gxy)[None] + off[:, None])[sel]
            else:
                t = targets[0]
                offsets = torch.zeros((0, 2), device=device)
            bc, gxy, gwh, a = t.split((2, 2, 2, 1), 1)
            a = a.long().view(-1)
            b, c = bc.long().T
            gij = (gxy - offsets).long()
            gi = gij[:, 0].clamp(0, shape[3] - 1)
            gj = gij[:, 1].clamp(0, shape[2] - 1)
            indices.append((b, a, gj, gi))
            tbox.append(torch.cat((gxy - torch.stack((gi, gj), 1), gwh), 1))
            anch.append(anchors[a])
            tcls.append(c)
        return tcls, tbox, indices, anch
