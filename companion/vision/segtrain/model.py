"""The compact encoder-decoder CNN of the `cnn` segmenter (torch; training and ONNX export only).

Input (1, 3, H, W) float32 RGB in [0, 1] at the model's input size; output (1, 3, H, W) logits of
water, sky, land (the label values of segment.base). A MobileNet-like encoder of depthwise-separable
blocks down to 1/16, a dilated context block there, and a U-Net decoder with skips at 1/8, 1/4 and
1/2; logits are predicted at 1/2 and upsampled bilinearly. About 0.1 M parameters.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

NUM_CLASSES = 3  # water, sky, land


def _conv_bn(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class SeparableBlock(nn.Sequential):
    """3x3 depthwise (stride, dilation) + 1x1 pointwise, each with batch norm and ReLU."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, dilation: int = 1):
        super().__init__(
            nn.Conv2d(c_in, c_in, 3, stride, dilation, dilation=dilation, groups=c_in, bias=False),
            nn.BatchNorm2d(c_in),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_in, c_out, 1, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU(inplace=True),
        )


class SegNet(nn.Module):
    """Encoder widths `widths` at strides 2, 4, 8, 16; decoder back to stride 2."""

    def __init__(self, widths: tuple[int, int, int, int] = (16, 32, 64, 128)):
        super().__init__()
        w1, w2, w3, w4 = widths
        self.stem = _conv_bn(3, w1, stride=2)  # 1/2
        self.down2 = nn.Sequential(SeparableBlock(w1, w2, 2), SeparableBlock(w2, w2))  # 1/4
        self.down3 = nn.Sequential(SeparableBlock(w2, w3, 2), SeparableBlock(w3, w3))  # 1/8
        self.down4 = nn.Sequential(SeparableBlock(w3, w4, 2), SeparableBlock(w4, w4))  # 1/16
        self.context = nn.Sequential(SeparableBlock(w4, w4, dilation=2), SeparableBlock(w4, w4, dilation=4))
        self.up3 = SeparableBlock(w4 + w3, w3)
        self.up2 = SeparableBlock(w3 + w2, w2)
        self.up1 = SeparableBlock(w2 + w1, w1)
        self.head = nn.Conv2d(w1, NUM_CLASSES, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s1 = self.stem(x)
        s2 = self.down2(s1)
        s3 = self.down3(s2)
        y = self.context(self.down4(s3))
        for skip, block in ((s3, self.up3), (s2, self.up2), (s1, self.up1)):
            y = block(torch.cat([F.interpolate(y, size=skip.shape[2:], mode="bilinear", align_corners=False), skip], 1))
        return F.interpolate(self.head(y), size=x.shape[2:], mode="bilinear", align_corners=False)


def export_onnx(model: SegNet, path: Path, input_hw: tuple[int, int]) -> None:
    """Write the model (eval mode, batch norm folded by the exporter) as ONNX with a fixed input size."""
    model.eval()
    dummy = torch.zeros(1, 3, *input_hw)
    torch.onnx.export(
        model, (dummy,), str(path), input_names=["image"], output_names=["logits"], opset_version=17, dynamo=False
    )
