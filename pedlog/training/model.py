"""The multi-task network (Yamashita et al. 2015, with a lean trunk) in fully convolutional form.

Valid (unpadded) convolutions throughout, and the paper's fully connected layer as a convolution whose kernel covers the
whole remaining map, so a 72x40 window gives one output and a larger image gives the same network slid at stride 8:
the windows the detector scores at run time are exactly the windows it was trained on, with no padding artefacts.
`predict` and `predict_logits` score windows with it in torch (validation, export's calibration).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from pedlog.datasets.window import WIN_H, WIN_W


def _block(cin: int, cout: int, k: int, stride: int, fused: bool = False) -> nn.Sequential:
    # fused: batch norm already folded into the convolution's bias (a network read back from an exported ONNX model).
    if fused:
        return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, bias=True), nn.Identity(), nn.ReLU(inplace=True))
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride=stride, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


# The trunks, as (kernel, stride, channels at width 1) per block. Both slide at stride 8 over an image and see exactly
# one 72x40 window per output (the classic one 71x39 of it).
# "classic": three 3x3 / 2 convolutions, the first over every full-resolution pixel (session 1's network).
# "patchify": a 4x4 / 4 stem that cuts the image into non-overlapping patches (issue 19: the full-resolution layer and
# its int8 glue were most of the first stage's time per pixel), then 2x2 / 2 and two 3x3 / 1.
ARCHS: dict[str, tuple[tuple[int, int, int], ...]] = {
    "classic": ((3, 2, 12), (3, 2, 24), (3, 2, 32), (3, 1, 48)),  # 72x40 -> 35x19 -> 17x9 -> 8x4 -> 6x2
    "patchify": ((4, 4, 16), (2, 2, 24), (3, 1, 32), (3, 1, 48)),  # 72x40 -> 18x10 -> 9x5 -> 7x3 -> 5x1
}
FC_CHANNELS = 64


class PedNet(nn.Module):
    """Image (N,3,H,W) float RGB 0..255 -> pedestrian probability (N,1,h,w) and parts (N,6,h,w) in window units."""

    def __init__(
        self, width: float = 1.0, dropout: float = 0.3, fused: bool = False, arch: str = "classic",
        window: tuple[int, int] = (WIN_H, WIN_W),
    ) -> None:
        super().__init__()
        spec = ARCHS[arch]
        c = [max(8, round(v * width)) for v in [ch for _, _, ch in spec] + [FC_CHANNELS]]
        self.fused = fused
        self.arch = arch
        cin = [3, *c[:3]]
        self.trunk = nn.Sequential(*(_block(cin[i], c[i], k, s, fused) for i, (k, s, _) in enumerate(spec)))
        with torch.no_grad():
            fh, fw = self.trunk(torch.zeros(1, 3, *window)).shape[2:]  # a context verifier's window is larger
        # The paper's fully connected layer, as a conv over the whole remaining map (6x2 classic, 5x1 patchify).
        self.fc = nn.Sequential(nn.Conv2d(c[3], c[4], (fh, fw)), nn.ReLU(inplace=True), nn.Dropout(dropout))
        self.cls = nn.Conv2d(c[4], 2, 1)  # pedestrian / background logits (softmax)
        # x/128 - 1 inside the graph until fold_input_normalisation(); a fused network has it folded already.
        self.normalise_input = not fused
        self.reg = nn.Conv2d(c[4], 6, 1)  # head, left foot, right foot (x, y) as fractions of the window

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Return the shared fully connected features."""
        if self.normalise_input:
            x = x * (1.0 / 128.0) - 1.0
        return self.fc(self.trunk(x))

    def fold_input_normalisation(self) -> None:
        """Fold x/128 - 1 into the first convolution (exact: it is unpadded), saving a pass over every pixel.

        W * (x/128 - 1) = (W/128) * x - sum(W): scale the weights, and add a bias of minus their sum per output channel.
        A network that has it folded (a fused one) is left as it is.
        """
        if not self.normalise_input:
            return
        conv = self.trunk[0][0]
        folded = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, stride=conv.stride, bias=True)
        with torch.no_grad():
            folded.weight.copy_(conv.weight / 128.0)
            folded.bias.copy_(-conv.weight.sum(dim=(1, 2, 3)))
        self.trunk[0][0] = folded
        self.normalise_input = False

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (logits (N,2,h,w), parts (N,6,h,w))."""
        f = self.features(x)
        return self.cls(f), self.reg(f)

    @staticmethod
    def from_onnx(path: Path) -> tuple[PedNet, float]:
        """Read an exported model back as a fused network (to fine-tune it): return it and its score temperature.

        The export folds batch norm and the input normalisation into the convolutions, so the network comes back
        without batch norm layers; its initializers are, in graph order, the four trunk convolutions' weights and
        biases, then the fully connected layer, the class and the part heads.
        """
        import onnx  # training extra
        from onnx import numpy_helper

        m = onnx.load(str(path))
        inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
        convs = [n for n in m.graph.node if n.op_type == "Conv"]
        weights = [(inits[n.input[1]], inits[n.input[2]]) for n in convs]
        arch = next((a for a, spec in ARCHS.items() if spec[0][0] == weights[0][0].shape[-1]), "classic")
        width = weights[0][0].shape[0] / ARCHS[arch][0][2]
        meta = {p.key: p.value for p in m.metadata_props}
        window = (int(meta.get("pedlog.window_h", WIN_H)), int(meta.get("pedlog.window_w", WIN_W)))
        net = PedNet(width=width, fused=True, arch=arch, window=window)
        targets = [net.trunk[i][0] for i in range(4)] + [net.fc[0], net.cls, net.reg]
        if len(targets) != len(weights):
            msg = f"{path}: expected {len(targets)} convolutions, found {len(weights)}"
            raise ValueError(msg)
        with torch.no_grad():
            for conv, (w, b) in zip(targets, weights, strict=True):
                conv.weight.copy_(torch.from_numpy(w.copy()))
                conv.bias.copy_(torch.from_numpy(b.copy()))
        return net, float(meta.get("pedlog.temperature", "1"))


class ExportNet(nn.Module):
    """The shipped ONNX graph: probability of pedestrian instead of logits, temperature-scaled.

    Trained with hard negatives, the raw softmax is so confident that float32 rounds most detections to exactly 1.0,
    which leaves nothing to rank them by. Dividing the logits by a temperature fitted on validation windows (Guo et al.
    2017) keeps the ranking, makes the probabilities honest and gives the score its resolution back.
    """

    def __init__(self, net: PedNet, temperature: float = 1.0) -> None:
        super().__init__()
        self.net = net
        self.temperature = float(temperature)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits, parts = self.net(image)
        return torch.softmax(logits / self.temperature, dim=1)[:, 1:2], parts


def to_tensor(x: np.ndarray) -> torch.Tensor:
    """(n, H, W, 3) uint8 -> (n, 3, H, W) float32."""
    return torch.from_numpy(np.ascontiguousarray(x)).permute(0, 3, 1, 2).float()


def predict(net: PedNet, x: np.ndarray, batch: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Score windows: (n,) pedestrian probability and (n, 6) parts in px."""
    net.eval()
    probs, parts = [], []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            logits, reg = net(to_tensor(x[i : i + batch]))
            probs.append(torch.softmax(logits, 1)[:, 1, 0, 0].numpy())
            parts.append(reg[:, :, 0, 0].numpy())
    scale = np.array([x.shape[2], x.shape[1]] * 3, np.float32)  # the windows' own size
    return np.concatenate(probs), np.concatenate(parts) * scale


def predict_logits(net: PedNet, x: np.ndarray, batch: int = 2048) -> np.ndarray:
    """Return the raw (n, 2) logits of windows."""
    net.eval()
    with torch.no_grad():
        out = [net(to_tensor(x[i : i + batch]))[0][:, :, 0, 0].numpy() for i in range(0, len(x), batch)]
    return np.concatenate(out)
