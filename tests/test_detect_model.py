"""YOLOv5 / YOLOv5s-I architecture: parameter counts (shared/REFERENCE.md section 2-3), shapes, fusing, CBAM."""

from __future__ import annotations

import pytest
import torch

from twin.detect.cbam import CBAM
from twin.detect.config import ModelConfig
from twin.detect.model import YOLOv5, count_parameters, gflops
from twin.errors import ConfigError

SIX = ("screwdriver", "valve", "tee_valve", "elbow", "six_port_valve", "flange_coupling")


@pytest.mark.parametrize(
    ("scale", "cbam", "nc", "expected"),
    [
        ("s", False, 6, 7_035_811),  # REFERENCE.md: plain YOLOv5s, 6 classes
        ("s", True, 6, 7_087_403),  # REFERENCE.md: YOLOv5s-I (CBAM after layers 13, 17, 20, 23)
        ("s", False, 80, 7_235_389),  # REFERENCE.md: the 80-class v7.0 model, unfused
    ],
)
def test_parameter_counts_match_v7(scale: str, cbam: bool, nc: int, expected: int) -> None:
    names = SIX if nc == 6 else tuple(f"c{i}" for i in range(nc))
    assert count_parameters(YOLOv5(ModelConfig(names=names, scale=scale, cbam=cbam))) == expected


def test_cbam_adds_exactly_four_blocks_at_scale_n() -> None:
    plain = count_parameters(YOLOv5(ModelConfig(names=SIX, scale="n", cbam=False)))
    with_cbam = count_parameters(YOLOv5(ModelConfig(names=SIX, scale="n", cbam=True)))
    # neck C3 outputs at width 0.25: 128, 64, 128, 256 channels; MLP c -> c/16 -> c plus a 2 x 7 x 7 conv each
    expected = sum(2 * c * (c // 16) + 2 * 49 for c in (128, 64, 128, 256))
    assert with_cbam - plain == expected


def test_output_shapes_train_and_eval() -> None:
    torch.manual_seed(0)
    model = YOLOv5(ModelConfig(names=SIX, scale="n", cbam=True, width_override=0.125))
    x = torch.rand(2, 3, 128, 96)
    model.train()
    raw = model(x)
    assert [tuple(r.shape) for r in raw] == [(2, 3, 16, 12, 11), (2, 3, 8, 6, 11), (2, 3, 4, 3, 11)]
    model.eval()
    with torch.no_grad():
        dec = model(x)
    assert dec.shape == (2, 3 * (16 * 12 + 8 * 6 + 4 * 3), 11)
    assert (dec[..., 4:] >= 0).all() and (dec[..., 4:] <= 1).all()
    # box centres lie around the image: decode (2 sigmoid - 0.5 + cell) * stride
    assert dec[..., 0].min() >= -0.5 * 32 and dec[..., 0].max() <= 96 + 0.5 * 32


def test_fused_model_matches_unfused() -> None:
    torch.manual_seed(0)
    model = YOLOv5(ModelConfig(names=SIX, scale="n", cbam=True, width_override=0.125))
    model.train()
    with torch.no_grad():  # give BatchNorm non-trivial running statistics
        for _ in range(3):
            model(torch.rand(2, 3, 64, 64))
    model.eval()
    x = torch.rand(1, 3, 96, 128)
    with torch.no_grad():
        a = model(x)
        b = model.fuse()(x)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())


def test_cbam_keeps_shape_and_attends() -> None:
    torch.manual_seed(0)
    block = CBAM(32)
    x = torch.rand(2, 32, 9, 7)
    y = block(x)
    assert y.shape == x.shape
    # both attentions are sigmoids in (0, 1): output magnitude never exceeds the input's
    assert (y.abs() <= x.abs() + 1e-6).all()
    # channel MLP 32 -> 2 -> 32 (reduction 16) without bias, 7x7 spatial conv on 2 maps without bias
    assert count_parameters(block) == 32 * 2 * 2 + 2 * 7 * 7


def test_gflops_of_yolov5s_near_published() -> None:
    # ultralytics reports 16.5 GFLOPs for the 80-class model at 640; the 6-class head is a little cheaper
    g = gflops(YOLOv5(ModelConfig(names=SIX, scale="s", cbam=False)), 640)
    assert 15.0 < g < 16.5


def test_bad_config_names_valid_choices() -> None:
    with pytest.raises(ConfigError, match="choose one of"):
        ModelConfig(names=SIX, scale="x")
    with pytest.raises(ConfigError, match="multiple of 32"):
        ModelConfig(names=SIX, imgsz=100)
