"""Quantise an exported pedlog model to int8 (static, per-channel QDQ) for onnxruntime's VNNI kernels.

    python -m pedlog.training.quantize pedlog/models/pedlog-mtnet.onnx --out pedlog-mtnet-int8.onnx

Activation ranges are calibrated on TRAINING-split frames only (CamVid train sequences and the street negatives at
several scales, plus INRIA train positives), never on the frames the evaluation commands score. The first convolution
(three input channels: int8 gains nothing there) and the two output heads stay in float.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from pedlog.datasets import loaders


class _Frames(CalibrationDataReader):
    """Training-split images at the pyramid scales the detector uses."""

    def __init__(self, root: Path, limit: int = 40) -> None:
        frames = loaders.load_negatives(root, "train")
        rng = np.random.default_rng(0)
        picks = [frames[i].image for i in rng.choice(len(frames), size=min(limit, len(frames)), replace=False)]
        items = []
        for img in picks:
            for s in (1.0, 0.6, 0.35):
                im = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
                if im.shape[0] >= 72 and im.shape[1] >= 40:
                    items.append({"image": im.transpose(2, 0, 1)[None].astype(np.float32)})
        positives = loaders.load_inria(root, "train")[:256]
        tiles = np.stack([cv2.resize(p, (40, 72), interpolation=cv2.INTER_AREA) for p in positives])
        items.append({"image": tiles.transpose(0, 3, 1, 2).astype(np.float32)})
        self._it = iter(items)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


def quantize(src: Path, out: Path, root: Path) -> None:
    """Write an int8 copy of `src` to `out`, keeping its pedlog metadata; `out` may be `src` itself."""
    meta = [(p.key, p.value) for p in onnx.load(str(src)).metadata_props]  # read first: out may overwrite src
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        graph = onnx.load(str(pre)).graph
        convs = [n.name for n in graph.node if n.op_type == "Conv"]
        keep_float = [convs[0], convs[-1], convs[-2]] + [n.name for n in graph.node if n.op_type in ("Softmax", "Slice", "Div")]
        quantize_static(
            str(pre), str(out), _Frames(root), quant_format=QuantFormat.QDQ, per_channel=True,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8, nodes_to_exclude=keep_float,
            extra_options={"ActivationSymmetric": False},
        )
    q = onnx.load(str(out))
    del q.metadata_props[:]
    for key, value in meta:
        q.metadata_props.add(key=key, value=value + ("-int8" if key == "pedlog.name" else ""))
    onnx.save(q, str(out))


def main(argv: list[str] | None = None) -> None:
    """Quantise one model."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=loaders.default_data_root())
    a = ap.parse_args(argv)
    quantize(a.model, a.out, a.data)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
