"""Export the trained network to ONNX with the metadata the runtime detector reads, and check it against torch."""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path, PosixPath
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch

from pedlog.datasets import loaders
from pedlog.datasets.window import CANONICAL, STRIDE, Geometry
from pedlog.training.model import ExportNet, PedNet, predict_logits
from pedlog.training.validation import (
    OPERATING_FPPW,
    calibrated_scores,
    fit_temperature,
    operating_threshold,
    validation_windows,
)


def export_onnx(
    net: PedNet,
    out: Path,
    parts: bool,
    history: list[dict[str, Any]],
    args: dict[str, Any],
    temperature: float = 1.0,
    name: str | None = None,
    feet_order: str = "anatomical",
    verifier_threshold: float | None = None,
    operating: float | None = None,
    geo: Geometry = CANONICAL,
) -> None:
    """Write `out` (ONNX, opset 17, dynamic N/H/W) and fail if onnxruntime disagrees with torch.

    `verifier_threshold`: the model is a second stage trained on first-stage proposals at or above this score.
    `operating`: the score threshold pedlog uses when none is given (pedlog.operating_threshold).
    `geo`: the window the network was trained on (a context verifier's is larger; the detector reads it back).
    """
    net.eval()
    reference = ExportNet(net, temperature).eval()
    folded = copy.deepcopy(net)
    folded.fold_input_normalisation()
    model = ExportNet(folded, temperature).eval()
    dummy = torch.zeros(1, 3, max(96, geo.win_h + 8), 200)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(
        model,
        (dummy,),
        str(out),
        input_names=["image"],
        output_names=["score", "parts"],
        dynamic_axes={
            "image": {0: "n", 2: "h", 3: "w"}, "score": {0: "n", 2: "oh", 3: "ow"}, "parts": {0: "n", 2: "oh", 3: "ow"}
        },
        opset_version=17,
        dynamo=False,
    )
    m = onnx.load(str(out))
    meta = {
        "pedlog.contract": "1",
        "pedlog.window_h": str(geo.win_h),
        "pedlog.window_w": str(geo.win_w),
        "pedlog.stride": str(STRIDE),
        "pedlog.person_top": str(geo.person_top),
        "pedlog.person_bottom": str(geo.person_bottom),
        "pedlog.center_x": str(geo.center_x),
        "pedlog.parts": "1" if parts else "0",
        "pedlog.temperature": f"{temperature:.4f}",
        "pedlog.feet_order": feet_order,
        "pedlog.name": name or out.stem,
        "pedlog.training": json.dumps({"args": {k: str(v) for k, v in args.items()}, "last": history[-1] if history else {}}),
    }
    if operating is not None:
        meta["pedlog.operating_threshold"] = f"{operating:.6f}"
    if verifier_threshold is not None:
        meta["pedlog.role"] = "verifier"
        meta["pedlog.proposal_threshold"] = f"{verifier_threshold:g}"
    del m.metadata_props[:]
    for k, v in meta.items():
        m.metadata_props.add(key=k, value=v)
    m.producer_name = "pedlog.training"
    onnx.checker.check_model(m)
    onnx.save(m, str(out))
    check_parity(reference, out, window=(geo.win_h, geo.win_w))  # the shipped (folded) graph against the trained net


def check_parity(model: ExportNet, path: Path, tol: float = 2e-4, window: tuple[int, int] = (72, 40)) -> float:
    """Run torch and onnxruntime on one window and a larger image; raise if they differ by more than `tol`."""
    model.eval()  # torch.onnx.export restores the mode it found, recursively: be explicit
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    worst = 0.0
    for shape in [(1, 3, *window), (2, 3, window[0] + 48, 333)]:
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


def main(argv: list[str] | None = None) -> None:
    """Export a training checkpoint (.pt), fitting the score temperature on the validation windows."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--data", type=Path, default=loaders.default_data_root())
    ap.add_argument("--name", help="model name recorded in the metadata (default: the output's stem)")
    a = ap.parse_args(argv)
    # weights_only: a checkpoint is data; the only non-tensor objects allowed in are the paths among the arguments.
    with torch.serialization.safe_globals([PosixPath]):
        ck = torch.load(a.checkpoint, weights_only=True)
    geo = Geometry(int(ck["args"].get("context", "0")))
    net = PedNet(width=ck["width"], fused=bool(ck.get("fused", False)), arch=ck.get("arch", "classic"),
                 window=(geo.win_h, geo.win_w))
    net.load_state_dict(ck["state"])
    net.eval()
    order = ck["args"].get("feet_order", "anatomical")
    proposals = ck["args"].get("proposals", "None")
    verifier_threshold = None if proposals == "None" else float(ck["args"]["proposal_threshold"])
    val = validation_windows(
        loaders.load_market(a.data, "val", feet_order=order), loaders.load_inria(a.data, "val"),
        loaders.load_negatives(a.data, "val"), None if verifier_threshold is None else Path(proposals),
        verifier_threshold or 0.0, geo=geo,
    )
    logits = predict_logits(net, val.x)
    t = fit_temperature(logits, val.y)
    print(f"temperature fitted on {len(val.y)} validation windows: {t:.3f}", flush=True)
    # Operating points chosen on validation windows, not on the frames the evaluation commands score.
    score = calibrated_scores(logits, t)
    for fppw in (1e-3, OPERATING_FPPW, 1e-4):
        thr = operating_threshold(logits, val.y, t, fppw)
        print(f"validation: score {thr:.4f} lets {fppw:g} of negative windows through, "
              f"missing {np.mean(score[val.y == 1] <= thr):.3f} of positives", flush=True)
    no_parts = str(ck["args"].get("no_parts", False)) == "True"
    export_onnx(
        net, a.out, parts=not no_parts, history=ck["history"], args=ck["args"], temperature=t, name=a.name,
        feet_order=order, verifier_threshold=verifier_threshold,
        operating=operating_threshold(logits, val.y, t), geo=geo,
    )


if __name__ == "__main__":
    main()
