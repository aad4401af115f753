"""Window-level evaluation on the held-out test split: miss rate at 1e-4 false positives per window, and part errors.

    python -m pedlog.evaluation.windows [--model PATH] [--data DIR] [--json]

(a) Positives are Market-1501 test-folder crops (pasted over test-split street background) and INRIA test-split
positives, as many windows as there are crops, drawn with replacement; negatives are >= 100,000 windows cut from the
test-split negative frames (a quarter of them pasted feathered patches, as in training). The windows are drawn by
pedlog.datasets.windowsets with a fixed seed, as training draws its own, so every model is scored on the same windows.
(b) Head, left-foot and right-foot errors on the Market test positives, in px of the 72x40 window and as a fraction of
each pedestrian's height (its true head-to-ankle span / (46/52)), once without any geometric jitter and once with
training's default jitter. The left foot is the one on the image's left, in the truth and in the prediction (pedlog
reports feet in that order). With a verifier (the default for the shipped model) the windows are scored as the
detector scores them: a window the first stage does not propose scores 0, the others get the verifier's score and
parts; --no-verifier scores the first stage alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from pedlog.cmdline import add_verifier_options, verifier_choice
from pedlog.datasets import loaders
from pedlog.datasets.window import geometry_for
from pedlog.datasets.windowsets import Jitter, make_windows
from pedlog.errors import InputError, PedlogError
from pedlog.perception.boxes import image_order_feet
from pedlog.perception.detector import Detector

FPPW_REFS = (1e-4, 1e-3, 1e-2)
PART_NAMES = ("head", "left_foot", "right_foot", "feet_mid")


def miss_rate_at_fppw(score: np.ndarray, y: np.ndarray, fppw: float) -> tuple[float, float]:
    """Return (miss rate, threshold) at the threshold that lets `fppw` of the negative windows through."""
    neg = np.sort(score[y == 0])[::-1]
    k = int(np.floor(fppw * len(neg)))
    thr = float(neg[k]) if k < len(neg) else -np.inf
    return float(np.mean(score[y == 1] <= thr)), thr


def part_errors(
    pred: np.ndarray, true: np.ndarray, head_to_ankle_frac: float = 46.0 / 52.0
) -> dict[str, dict[str, float]]:
    """Mean Euclidean error per part, in px and as a fraction of pedestrian height: (n, 3, 2), (n, 3, 2) -> dict."""
    # The three parts, then the feet's mid-point: the ground contact that range estimation uses.
    pred = np.concatenate([pred, pred[:, 1:].mean(axis=1, keepdims=True)], axis=1)
    true = np.concatenate([true, true[:, 1:].mean(axis=1, keepdims=True)], axis=1)
    err = np.hypot(*(pred - true).transpose(2, 0, 1))  # (n, 4)
    span = true[:, 3, 1] - true[:, 0, 1]
    height = span / head_to_ankle_frac
    out: dict[str, dict[str, float]] = {}
    for k, name in enumerate(PART_NAMES):
        out[name] = {
            "px": float(err[:, k].mean()),
            "frac_height": float(np.mean(err[:, k] / height)),
            "median_px": float(np.median(err[:, k])),
        }
    return out


def run(
    model: Path | None,
    root: Path,
    n_neg: int,
    seed: int,
    threads: int | None,
    verifier: Path | str | None = "auto",
) -> dict[str, object]:
    """Build the test windows, score them and return the report."""
    det = Detector(model, threads=threads, verifier=verifier)
    need = [root / "market1501" / "keypoints-test.csv", root / "inria_pos", root / "negatives"]
    missing = [str(p) for p in need if not p.exists()]
    if missing:
        msg = f"{root}: not pedlog's data folder (missing {', '.join(missing)}); pass --data or set PEDLOG_DATA"
        raise InputError(msg)
    t0 = time.perf_counter()
    market = loaders.load_market(root, "test")
    inria = loaders.load_inria(root, "test")
    negs = loaders.load_negatives(root, "test")
    if not market or not inria or not negs:
        msg = f"{root}: the test split is empty ({len(market)} Market crops, {len(inria)} INRIA, {len(negs)} negative frames)"
        raise InputError(msg)
    rng = np.random.default_rng(seed)
    geo = geometry_for(det.context_margins)  # a verifier that sees context scores windows with it
    ws = make_windows(market, inria, negs, len(market), len(inria), n_neg, rng, geo=geo)
    t_build = time.perf_counter() - t0
    t1 = time.perf_counter()
    score, _ = det.score_cascade(ws.x)
    t_score = time.perf_counter() - t1
    cls = {}
    for r in FPPW_REFS:
        mr, thr = miss_rate_at_fppw(score, ws.y, r)
        cls[f"{r:g}"] = {"miss_rate": mr, "threshold": thr}
    is_market = ws.has_parts
    is_inria = (ws.y == 1) & ~ws.has_parts
    mr_m, _ = miss_rate_at_fppw(
        np.r_[score[is_market], score[ws.y == 0]], np.r_[ws.y[is_market], ws.y[ws.y == 0]], 1e-4
    )
    mr_i, _ = miss_rate_at_fppw(np.r_[score[is_inria], score[ws.y == 0]], np.r_[ws.y[is_inria], ws.y[ws.y == 0]], 1e-4)

    parts: dict[str, object] = {}
    jitters = {"no_jitter": Jitter(shift=0, log_scale=0, angle=0), "default_jitter": Jitter()}
    for key, jit in jitters.items():
        pw = make_windows(market, inria[:1], negs, len(market), 0, 0, np.random.default_rng(seed + 1), jit=jit, geo=geo)
        _, pred = det.score_cascade(pw.x)
        true = image_order_feet(pw.parts.reshape(-1, 3, 2))
        nominal = np.broadcast_to(det.contract.nominal_parts, true.shape)
        # (A detection-only model's parts output is untrained: score_cascade gives the nominal positions instead.)
        parts[key] = part_errors(pred, true)
        parts[key + " (nominal)"] = part_errors(nominal, true)
    return {
        "model": det.name,
        "sha256": det.sha256,
        "verifier_sha256": det.verifier.sha256 if det.verifier is not None else None,
        "model_parts_trained": det.contract.parts,
        "positives": {"market": int(is_market.sum()), "inria": int(is_inria.sum())},
        "negatives": int((ws.y == 0).sum()),
        "seed": seed,
        "miss_rate_at_fppw": cls,
        "miss_rate_at_1e-4_by_source": {"market": mr_m, "inria": mr_i},
        "parts": parts,
        "seconds": {"build_windows": t_build, "score_windows": t_score},
    }


def format_table(rep: dict[str, object]) -> str:
    """Format the report as text tables."""
    lines = [
        f"model {rep['model']} (sha256 {str(rep['sha256'])[:12]}"
        + (f", verifier {str(rep['verifier_sha256'])[:12]}" if rep.get("verifier_sha256") else "")
        + f"), parts trained: {rep['model_parts_trained']}",
        (
            f"test windows: {rep['positives']['market']} Market + {rep['positives']['inria']} INRIA positives, "  # type: ignore[index]
            f"{rep['negatives']} negatives (seed {rep['seed']})"
        ),
        "",
        f"{'FPPW':>8} {'miss rate':>10} {'threshold':>10}",
    ]
    for k, v in rep["miss_rate_at_fppw"].items():  # type: ignore[attr-defined]
        lines.append(f"{k:>8} {v['miss_rate']:>10.4f} {v['threshold']:>10.4f}")
    src = rep["miss_rate_at_1e-4_by_source"]
    lines.append(f"miss rate at 1e-4 by source: Market {src['market']:.4f}, INRIA {src['inria']:.4f}")  # type: ignore[index]
    lines += ["", f"{'parts (Market test)':<26} {'part':<11} {'mean px':>8} {'median px':>9} {'/height':>8}"]
    if not rep["model_parts_trained"]:
        lines.append("(detection-only model: the detector uses the nominal positions, so both rows are those)")
    else:
        lines.append("(nominal: the fixed head and feet positions of the window, what a detection-only model gives)")
    for key, per in rep["parts"].items():  # type: ignore[attr-defined]
        for name, e in per.items():
            lines.append(f"{key:<26} {name:<11} {e['px']:>8.2f} {e['median_px']:>9.2f} {e['frac_height']:>8.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Evaluate a model on the held-out test windows and print a table (or JSON)."""
    ap = argparse.ArgumentParser(
        prog="python -m pedlog.evaluation.windows",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--model", type=Path, default=None, help="ONNX model (default: the shipped pedlog model)")
    ap.add_argument("--data", type=Path, default=loaders.default_data_root(), help="the shared data folder")
    ap.add_argument("--negatives", type=int, default=100_000, help="negative windows (>= 1e4 per 1e-4 point)")
    ap.add_argument("--seed", type=int, default=2015)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    add_verifier_options(ap, evaluation=True)
    args = ap.parse_args(argv)
    try:
        rep = run(args.model, args.data, args.negatives, args.seed, args.threads, verifier_choice(args))
    except PedlogError as err:
        print(f"pedlog.evaluation.windows: {err}", file=sys.stderr)
        return err.exit_code
    print(json.dumps(rep, indent=2) if args.json else format_table(rep))
    return 0


if __name__ == "__main__":
    sys.exit(main())
