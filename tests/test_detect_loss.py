"""IoU loss variants against hand-worked values, and YOLOv5 target assignment rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from twin.detect.boxes import bbox_iou, non_max_suppression
from twin.detect.config import ModelConfig
from twin.detect.loss import YoloLoss
from twin.detect.model import YOLOv5
from twin.errors import ConfigError


def _val(b1: list[float], b2: list[float], kind: str) -> float:
    return float(bbox_iou(torch.tensor(b1, dtype=torch.float64), torch.tensor(b2, dtype=torch.float64), kind))


@pytest.mark.parametrize("kind", ["iou", "giou", "diou", "ciou", "eiou"])
def test_identical_boxes_have_zero_loss(kind: str) -> None:
    assert _val([3, 4, 2, 5], [3, 4, 2, 5], kind) == pytest.approx(1.0, abs=1e-6)


def test_disjoint_boxes() -> None:
    # [-1, 1]^2 and [3, 5] x [-1, 1]: IoU 0, enclosing box 6 x 2 (diagonal^2 40), centre distance^2 16
    b1, b2 = [0, 0, 2, 2], [4, 0, 2, 2]
    assert _val(b1, b2, "iou") == pytest.approx(0.0, abs=1e-9)
    assert _val(b1, b2, "giou") == pytest.approx(-(12 - 8) / 12, abs=1e-6)
    assert _val(b1, b2, "diou") == pytest.approx(-16 / 40, abs=1e-6)
    assert _val(b1, b2, "ciou") == pytest.approx(-16 / 40, abs=1e-6)  # same aspect ratio: v = 0
    # EIoU: 0 - 16/40 - (2-2)^2/36 - (2-2)^2/4
    assert _val(b1, b2, "eiou") == pytest.approx(-0.4, abs=1e-6)


def test_containment_square() -> None:
    # 2x2 inside 4x4, same centre: IoU 4/16; enclosing box = outer box (4 x 4), centre distance 0
    b1, b2 = [0, 0, 4, 4], [0, 0, 2, 2]
    assert _val(b1, b2, "ciou") == pytest.approx(0.25, abs=1e-6)
    # EIoU = 0.25 - 0 - (4-2)^2/4^2 - (4-2)^2/4^2 = -0.25
    assert _val(b1, b2, "eiou") == pytest.approx(-0.25, abs=1e-6)


def test_containment_with_aspect_difference() -> None:
    # 2x2 inside 4x2, same centre: IoU 0.5; enclosing 4 x 2; centre distance 0
    b1, b2 = [0, 0, 4, 2], [0, 0, 2, 2]
    v = 4 / math.pi**2 * (math.atan(2 / 2) - math.atan(4 / 2)) ** 2  # 0.0419573
    alpha = v / (v - 0.5 + 1)  # 0.0774177
    assert v == pytest.approx(0.0419573, abs=1e-6)
    assert _val(b1, b2, "ciou") == pytest.approx(0.5 - alpha * v, abs=1e-6)  # 0.4967518
    assert _val(b1, b2, "ciou") == pytest.approx(0.4967518, abs=1e-6)
    # EIoU = 0.5 - 0 - (4-2)^2/4^2 - (2-2)^2/2^2 = 0.25: penalises the width gap directly
    assert _val(b1, b2, "eiou") == pytest.approx(0.25, abs=1e-6)


def test_eiou_gradient_shrinks_width_gap() -> None:
    pred = torch.tensor([0.0, 0.0, 4.0, 2.0], requires_grad=True)
    loss = 1 - bbox_iou(pred, torch.tensor([0.0, 0.0, 2.0, 2.0]), "eiou")
    loss.backward()
    assert pred.grad[2] > 0  # descending the loss makes the predicted width smaller


def test_unknown_box_loss_lists_choices() -> None:
    with pytest.raises(ConfigError, match="ciou"):
        bbox_iou(torch.zeros(4), torch.zeros(4), "siou")


def test_target_goes_to_its_cell_and_two_neighbours() -> None:
    model = YOLOv5(ModelConfig(names=("a", "b"), scale="n", width_override=0.125))
    loss = YoloLoss(model, "eiou", imgsz=256)
    preds = [torch.zeros(1, 3, 256 // s, 256 // s, 7) for s in (8, 16, 32)]
    # centre at (100.2, 60.7) px, 30 x 24 px: on P3 cell (12.5, 7.6) -> x offset 0.525 (right half),
    # y offset 0.59 (lower half): neighbours right (+x) and below (+y)
    t = torch.tensor([[0, 1, 100.2 / 256, 60.7 / 256, 30 / 256, 24 / 256]])
    tcls, tbox, indices, anchors = loss.build_targets(preds, t)
    b, a, gj, gi = indices[0]
    # P3 anchors 10x13, 16x30, 33x23 px: ratio max(r, 1/r) < 4 keeps all three
    assert sorted(set(a.tolist())) == [0, 1, 2]
    cells = {(int(y), int(x)) for y, x in zip(gj, gi, strict=True)}
    assert cells == {(7, 12), (7, 13), (8, 12)}
    assert len(b) == 9  # 3 anchors x 3 cells
    # P5: 116x90 is 3.87x / 3.75x the 30 x 24 box (< 4: match); 156x198 and 373x326 are > 4x: no match
    assert set(indices[2][1].tolist()) == {0}
    np.testing.assert_allclose(tbox[0][:, 2:].numpy(), np.tile([30 / 8, 24 / 8], (9, 1)), rtol=1e-5)


def test_loss_is_finite_and_backpropagates() -> None:
    torch.manual_seed(0)
    model = YOLOv5(ModelConfig(names=("a", "b"), scale="n", width_override=0.125)).train()
    for kind in ("ciou", "eiou"):
        loss_fn = YoloLoss(model, kind, imgsz=128)
        out = model(torch.rand(2, 3, 128, 128))
        t = torch.tensor([[0, 0, 0.5, 0.5, 0.3, 0.2], [1, 1, 0.3, 0.6, 0.1, 0.15]])
        total, parts = loss_fn(out, t)
        assert torch.isfinite(total) and parts.shape == (3,) and (parts > 0).all()
        total.backward()
        assert model.detect.m[0].weight.grad is not None


def test_nms_removes_overlap_and_keeps_other_class() -> None:
    # three boxes: two overlapping of class 0, one overlapping of class 1 (class-aware: kept)
    pred = torch.zeros(1, 3, 7)
    pred[0, :, :4] = torch.tensor([[50, 50, 20, 20], [52, 51, 20, 20], [51, 50, 20, 20]])
    pred[0, :, 4] = torch.tensor([0.9, 0.8, 0.7])
    pred[0, :, 5:] = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    (det,) = non_max_suppression(pred, 0.25, 0.45)
    assert det.shape == (2, 6)
    np.testing.assert_allclose(det[:, 4].numpy(), [0.9, 0.7], rtol=1e-6)
    np.testing.assert_allclose(det[:, 5].numpy(), [0, 1])
    np.testing.assert_allclose(det[0, :4].numpy(), [40, 40, 60, 60])
