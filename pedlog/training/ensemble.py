"""Merge verifiers into one ONNX model that averages them: the score in logit, the parts as they are.

    python -m pedlog.training.ensemble A.onnx B.onnx --out pedlog-verifier-e.onnx --name pedlog-verifier-e
    python -m pedlog.training.calibrate_parts --verifier pedlog-verifier-e.onnx --write
    python -m pedlog.training.calibrate_scores --verifier pedlog-verifier-e.onnx --write

Why one file: the detector's contract is one final-stage model, and onnxruntime runs the members' branches in one
call on the same windows, so neither the detector nor its tests need to know that the verifier is an ensemble. The
members must agree on everything the detector reads from the window (its size, stride, where the person sits in it,
the feet order). Each member's score keeps its own softmax temperature inside its branch; the mean of the members'
logits is the ensemble's raw score. The members' head and feet calibrations and score calibrations do not carry
over: the merged model has none until `calibrate_parts` and `calibrate_scores` fit them on the ensemble itself
(until then the detector reports its raw score, with threshold 0.5, and uncalibrated head and feet).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import onnx
from google.protobuf.message import DecodeError
from onnx import TensorProto, helper

from pedlog.errors import ModelError
from pedlog.perception.contract import read_contract

# Metadata every member must share: the window geometry and outputs the detector interprets (compared as it reads them).
SHARED_KEYS = (
    "pedlog.contract",
    "pedlog.window_h",
    "pedlog.window_w",
    "pedlog.stride",
    "pedlog.person_top",
    "pedlog.person_bottom",
    "pedlog.center_x",
    "pedlog.parts",
    "pedlog.feet_order",
    "pedlog.role",
    "pedlog.proposal_threshold",
)
# Fitted on one model's outputs; refitted on the ensemble (calibrate_parts, calibrate_scores).
DROPPED_KEYS = (
    "pedlog.part_gain",
    "pedlog.part_shift",
    "pedlog.score_table",
    "pedlog.score_slope",
    "pedlog.score_offset",
    "pedlog.operating_threshold",
    "pedlog.score_source",
    "pedlog.temperature",
    "pedlog.training",
    "pedlog.name",
)
# A score of exactly 0 or 1 (float32 softmax saturates) would give an infinite logit.
_EPS = 1e-7


class EnsembleError(ValueError):
    """The members cannot be merged (named model, key and values)."""


def _meta(model: onnx.ModelProto) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}


def _has_parts_output(model: onnx.ModelProto) -> bool:
    return [o.name for o in model.graph.output][1:2] == ["parts"]


def _shared_values(path: Path, meta: dict[str, str]) -> dict[str, object]:
    """SHARED_KEYS' values as the detector reads them (pedlog.perception.contract), so that 72 and 72.0 agree.

    read_contract also refuses a member whose metadata is missing or malformed, in the detector's own words.
    """
    c = read_contract(path, meta)
    values: dict[str, object] = {
        "pedlog.contract": meta.get("pedlog.contract"),
        "pedlog.parts": c.parts,
        "pedlog.feet_order": c.feet_order,
        "pedlog.role": meta.get("pedlog.role", "").strip(),
        "pedlog.proposal_threshold": c.proposal_threshold,
    }
    geometry = ("window_h", "window_w", "stride", "person_top", "person_bottom", "center_x")
    values.update({f"pedlog.{k}": v for k, v in zip(geometry, c.geometry, strict=True)})
    return values


def _check_members(paths: list[Path], models: list[onnx.ModelProto], metas: list[dict[str, str]]) -> None:
    for path, meta in zip(paths, metas, strict=True):
        if "pedlog.contract" not in meta:
            raise EnsembleError(f"{path}: not a pedlog model (no pedlog.contract metadata); give exported verifiers")
    shared = [_shared_values(p, m) for p, m in zip(paths, metas, strict=True)]
    for path, meta, values in zip(paths[1:], metas[1:], shared[1:], strict=True):
        for key in SHARED_KEYS:
            if values[key] != shared[0][key]:
                raise EnsembleError(
                    f"{path}: metadata {key} is {meta.get(key)!r}, {paths[0]} has {metas[0].get(key)!r}; "
                    "ensemble members must share the window geometry and outputs"
                )
    for path, model in zip(paths, models, strict=True):
        inputs = [i.name for i in model.graph.input]
        outputs = [o.name for o in model.graph.output]
        # A detection-only model (pedlog.parts 0) may still have a parts output, which the detector ignores.
        if inputs != ["image"] or outputs[:1] != ["score"] or (shared[0]["pedlog.parts"] and not _has_parts_output(model)):
            raise EnsembleError(f"{path}: inputs {inputs} / outputs {outputs}, expected image -> score, parts")


def _member_record(path: Path, meta: dict[str, str]) -> dict[str, object]:
    """What the merged model keeps of a member: its file, name and training record (its recipe, to reproduce it)."""
    try:
        training = json.loads(meta["pedlog.training"]) if "pedlog.training" in meta else None
    except json.JSONDecodeError:
        training = meta["pedlog.training"]
    return {"file": path.name, "name": meta.get("pedlog.name", path.stem), "training": training}


def _load(path: Path) -> onnx.ModelProto:
    try:
        return onnx.load(str(path))
    except DecodeError as e:
        raise EnsembleError(f"{path}: not an ONNX model ({e})") from None


def merge(paths: list[Path], name: str) -> onnx.ModelProto:
    """The ensemble of the verifiers at `paths` (two or more), as one model with their shared input and outputs."""
    if len(paths) < 2:
        raise EnsembleError("an ensemble needs at least two member models")
    models = [_load(p) for p in paths]
    metas = [_meta(m) for m in models]
    _check_members(paths, models, metas)
    # Parts are averaged when every member has them (always, when pedlog.parts is 1: _check_members).
    has_parts = all(_has_parts_output(m) for m in models)
    opset = max(o.version for m in models for o in m.opset_import if o.domain in ("", "ai.onnx"))

    nodes: list[onnx.NodeProto] = []
    inits: list[onnx.TensorProto] = []
    logits: list[str] = []
    parts: list[str] = []
    for k, model in enumerate(models):
        prefix = f"m{k}_"
        # add_prefix renames every value, the graph input included; feed the shared input back in with an Identity
        g = onnx.compose.add_prefix_graph(model.graph, prefix)
        nodes.append(helper.make_node("Identity", ["image"], [prefix + "image"], name=prefix + "input"))
        nodes.extend(g.node)
        inits.extend(g.initializer)
        s = prefix + "score"
        nodes += [
            helper.make_node("Clip", [s, "eps", "one_minus_eps"], [s + "_c"], name=s + "_clip"),
            helper.make_node("Sub", ["one", s + "_c"], [s + "_q"], name=s + "_q"),
            helper.make_node("Div", [s + "_c", s + "_q"], [s + "_odds"], name=s + "_odds"),
            helper.make_node("Log", [s + "_odds"], [s + "_logit"], name=s + "_logit"),
        ]
        logits.append(s + "_logit")
        parts.append(prefix + "parts")
    n = float(len(models))
    inits += [
        helper.make_tensor("eps", TensorProto.FLOAT, [], [_EPS]),
        helper.make_tensor("one_minus_eps", TensorProto.FLOAT, [], [1.0 - _EPS]),
        helper.make_tensor("one", TensorProto.FLOAT, [], [1.0]),
        helper.make_tensor("inv_n", TensorProto.FLOAT, [], [1.0 / n]),
    ]
    nodes += [
        helper.make_node("Sum", logits, ["logit_sum"], name="logit_sum"),
        helper.make_node("Mul", ["logit_sum", "inv_n"], ["logit_mean"], name="logit_mean"),
        helper.make_node("Sigmoid", ["logit_mean"], ["score"], name="score"),
    ]
    outputs = [models[0].graph.output[0]]
    if has_parts:
        nodes += [
            helper.make_node("Sum", parts, ["parts_sum"], name="parts_sum"),
            helper.make_node("Mul", ["parts_sum", "inv_n"], ["parts"], name="parts"),
        ]
        outputs.append(models[0].graph.output[1])
    graph = helper.make_graph(nodes, name, [models[0].graph.input[0]], outputs, initializer=inits)
    merged = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="pedlog.training.ensemble")
    merged.ir_version = models[0].ir_version
    meta = {k: v for k, v in metas[0].items() if k not in DROPPED_KEYS}
    meta["pedlog.name"] = name
    meta["pedlog.training"] = json.dumps({"ensemble": [_member_record(p, m) for p, m in zip(paths, metas, strict=True)]})
    for key, value in meta.items():
        merged.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(merged)
    return merged


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("members", nargs="+", type=Path, help="verifier ONNX models (two or more)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--name", help="model name recorded in the metadata (default: the output's stem)")
    args = ap.parse_args(argv)
    try:
        merged = merge(args.members, args.name or args.out.stem)
        onnx.save(merged, str(args.out))
    except (EnsembleError, ModelError, OSError, onnx.checker.ValidationError) as e:
        raise SystemExit(f"pedlog.training.ensemble: {e}") from None
    print(f"wrote {args.out}: {len(args.members)} members, {len(merged.graph.node)} nodes")


if __name__ == "__main__":
    main()
