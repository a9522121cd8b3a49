"""The shipped probe-segmentation network (torch, imported only when a function runs).

A compact LinkNet-style encoder-decoder (thesis 3.3.4 weighs LinkNet and FarSeeNet): four
stride-2 stages of 3x3 convolutions with batch norm and ReLU (widths `WIDTHS`), a dilated
context block at 1/16 scale, and a decoder that upsamples, adds the projected skip of each
stage and convolves; a thin full-resolution stem keeps the mask edges sharp. With
`global_context`, a second dilated block and an image-level branch (global average pool, 1x1
convolution, added everywhere) tell each pixel about the whole probe: head and shaft share one
material, so which end is the free tip is a global question. Output: (N, 3, H, W) logits for
background, head, shaft at the input size (H, W divisible by 16).
"""

from __future__ import annotations

from typing import Any

WIDTHS = (8, 16, 24, 40, 64)


def build_model(widths: tuple[int, ...] = WIDTHS, global_context: bool = True) -> Any:
    """A new, randomly initialised network (a `torch.nn.Module`)."""
    import torch
    from torch import nn

    def cbr(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    class ProbeSegNet(nn.Module):
        def __init__(self, w: tuple[int, ...], glob: bool) -> None:
            super().__init__()
            self.glob = glob
            if glob:
                self.context2 = cbr(w[-1], w[-1], dilation=4)
                self.image_level = nn.Sequential(nn.AdaptiveAvgPool2d(1),
                                                 nn.Conv2d(w[-1], w[-1], 1), nn.ReLU())
            self.stem = cbr(3, w[0])
            self.down = nn.ModuleList(
                nn.Sequential(cbr(w[i], w[i + 1], stride=2), cbr(w[i + 1], w[i + 1]))
                for i in range(len(w) - 1))
            self.context = cbr(w[-1], w[-1], dilation=2)
            self.proj = nn.ModuleList(
                nn.Sequential(nn.Conv2d(w[i + 1], w[i], 1, bias=False), nn.BatchNorm2d(w[i]))
                for i in range(len(w) - 1))
            self.up = nn.ModuleList(cbr(w[i], w[i]) for i in range(len(w) - 1))
            self.head = nn.Conv2d(w[0], 3, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            skips = [self.stem(x)]
            for d in self.down:
                skips.append(d(skips[-1]))
            y = self.context(skips[-1]) + skips[-1]
            if self.glob:
                y = self.context2(y) + y + self.image_level(y)
            for i in range(len(self.down) - 1, -1, -1):
                y = nn.functional.interpolate(self.proj[i](y), scale_factor=2.0,
                                              mode="bilinear", align_corners=False)
                y = self.up[i](y + skips[i])
            return self.head(y)

    return ProbeSegNet(tuple(widths), global_context)
