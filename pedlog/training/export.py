"""Export the trained network to ONNX with the metadata the runtime detector reads, and check it against torch."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch

from pedlog.training.model import ExportNet, PedNet
from pedlog.training.window import CENTER_X, PERSON_BOTTOM, PERSON_TOP, STRIDE, WIN_H, WIN_W


def export_onnx(net: PedNet, out: Path, parts: bool, history: list[dict[str, Any]], args: dict[str, Any]) -> None:
    """Write `out` (ONNX, opset 17, dynamic N/H/W) and fail if onnxruntime disagrees with torch."""
    net.eval()
    model = ExportNet(net).eval()
    dummy = torch.zeros(1, 3, 96, 200)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        model,
        (dummy,),
        str(out),
        input_names=["image"],
        output_names=["score", "parts"],
        dynamic_axes={"image": {0: "n", 2: "h", 3: "w"}, "score": {0: "n", 2: "oh", 3: "ow"}, "parts": {0: "n", 2: "oh", 3: "ow"}},
        opset_version=17,
        dynamo=False,
    )
    m = onnx.load(str(out))
    meta = {
        "pedlog.contract": "1",
        "pedlog.window_h": str(WIN_H),
        "pedlog.window_w": str(WIN_W),
        "pedlog.stride": str(STRIDE),
        "pedlog.person_top": str(PERSON_TOP),
        "pedlog.person_bottom": str(PERSON_BOTTOM),
        "pedlog.center_x": str(CENTER_X),
        "pedlog.parts": "1" if parts else "0",
        "pedlog.name": out.stem,
        "pedlog.training": json.dumps({"args": {k: str(v) for k, v in args.items()}, "last": history[-1] if history else {}}),
    }
    del m.metadata_props[:]
    for k, v in meta.items():
        m.metadata_props.add(key=k, value=v)
    m.producer_name = "pedlog.training"
    onnx.checker.check_model(m)
    onnx.save(m, str(out))
    check_parity(model, out)


def check_parity(model: ExportNet, path: Path, tol: float = 1e-4) -> float:
    """Run torch and onnxruntime on the same random images; raise if they differ by more than `tol`."""
    model.eval()  # torch.onnx.export restores the mode it found, recursively: be explicit
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    worst = 0.0
    for shape in [(1, 3, 72, 40), (2, 3, 120, 333)]:
        x = rng.uniform(0, 255, shape).astype(np.float32)
        with torch.no_grad():
            ts, tp = (t.numpy() for t in model(torch.from_numpy(x)))
        os_, op = sess.run(None, {"image": x})
        worst = max(worst, float(np.abs(ts - os_).max()), float(np.abs(tp - op).max()))
    if worst > tol:
        msg = f"onnxruntime and torch disagree by {worst:.2e} (> {tol:.0e}) on {path}"
        raise RuntimeError(msg)
    print(f"onnxruntime matches torch: max abs difference {worst:.2e}", flush=True)
    return worst
