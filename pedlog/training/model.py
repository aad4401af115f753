"""The multi-task network (Yamashita et al. 2015, with a lean trunk) in fully convolutional form.

Valid (unpadded) convolutions throughout, and the paper's fully connected layer as a convolution whose kernel covers the
whole remaining map, so a 72x40 window gives one output and a larger image gives the same network slid at stride 8:
the windows the detector scores at run time are exactly the windows it was trained on, with no padding artefacts.
"""

from __future__ import annotations

import torch
from torch import nn

from pedlog.training.window import WIN_H, WIN_W


def _block(cin: int, cout: int, k: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class PedNet(nn.Module):
    """Image (N,3,H,W) float RGB 0..255 -> pedestrian probability (N,1,h,w) and parts (N,6,h,w) in window units."""

    def __init__(self, width: float = 1.0, dropout: float = 0.3) -> None:
        super().__init__()
        c = [max(8, int(round(v * width))) for v in (12, 24, 32, 48, 64)]
        self.trunk = nn.Sequential(
            _block(3, c[0], 3, 2),  # 72x40 -> 35x19
            _block(c[0], c[1], 3, 2),  # -> 17x9
            _block(c[1], c[2], 3, 2),  # -> 8x4
            _block(c[2], c[3], 3, 1),  # -> 6x2
        )
        with torch.no_grad():
            fh, fw = self.trunk(torch.zeros(1, 3, WIN_H, WIN_W)).shape[2:]
        # The paper's fully connected layer, as a conv over the whole 6x2 map.
        self.fc = nn.Sequential(nn.Conv2d(c[3], c[4], (fh, fw)), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.cls = nn.Conv2d(c[4], 2, 1)  # pedestrian / background logits (softmax)
        self.reg = nn.Conv2d(c[4], 6, 1)  # head, left foot, right foot (x, y) as fractions of the window

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Return the shared fully connected features."""
        return self.fc(self.trunk(x * (1.0 / 128.0) - 1.0))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (logits (N,2,h,w), parts (N,6,h,w))."""
        f = self.features(x)
        return self.cls(f), self.reg(f)


class ExportNet(nn.Module):
    """The shipped ONNX graph: probability of pedestrian instead of logits."""

    def __init__(self, net: PedNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits, parts = self.net(image)
        return torch.softmax(logits, dim=1)[:, 1:2], parts
