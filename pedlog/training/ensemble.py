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

A member that is itself an ensemble (the shipped verifier, say) is taken apart into its networks first, so that
every network weighs the same: `ensemble pedlog/models/pedlog-verifier.onnx new.onnx` averages four networks, not
the shipped three's mean with the new one. Each network's branch is cut back out of the merged graph, from the
ensemble's input to that member's score and parts, exactly as it was merged.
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


def _ensemble_records(meta: dict[str, str]) -> list[dict[str, object]] | None:
    """The member records of a model merged by this module (its pedlog.training), None for a single network."""
    try:
        training = json.loads(meta.get("pedlog.training", "null"))
    except json.JSONDecodeError:
        return None
    records = training.get("ensemble") if isinstance(training, dict) else None
    return records if isinstance(records, list) and records else None


def _branch(model: onnx.ModelProto, k: int) -> onnx.GraphProto:
    """Member k's own graph, cut out of an ensemble: the nodes from its input to its score and parts, unprefixed."""
    prefix = f"m{k}_"
    producer = {out: node for node in model.graph.node for out in node.output}
    outputs = [o for o in model.graph.output if prefix + o.name in producer]  # score, and parts where merged
    if [o.name for o in outputs][:1] != ["score"]:
        raise EnsembleError(f"member {k} of the ensemble has no score of its own: not a graph this module merged")
    want = {prefix + o.name for o in outputs}
    needed: list[onnx.NodeProto] = []
    seen: set[int] = set()
    stack = sorted(want)
    while stack:
        node = producer.get(stack.pop())
        if node is None or id(node) in seen or node.name == prefix + "input":
            continue  # a graph input or initializer, a node already taken, or the shared input's Identity
        seen.add(id(node))
        needed.append(node)
        stack.extend(node.input)
    order = {id(n): i for i, n in enumerate(model.graph.node)}
    needed.sort(key=lambda n: order[id(n)])  # the ensemble's order is a topological one

    def strip(name: str) -> str:
        return name[len(prefix) :] if name.startswith(prefix) else name

    nodes = []
    for node in needed:
        copy = onnx.NodeProto()
        copy.CopyFrom(node)
        for i, v in enumerate(copy.input):
            copy.input[i] = strip(v)
        for i, v in enumerate(copy.output):
            copy.output[i] = strip(v)
        copy.name = strip(copy.name)
        nodes.append(copy)
    used = {v for n in needed for v in n.input}
    inits = []
    for init in model.graph.initializer:
        if init.name in used:
            copy = onnx.TensorProto()
            copy.CopyFrom(init)
            copy.name = strip(init.name)
            inits.append(copy)
    return helper.make_graph(nodes, f"member{k}", list(model.graph.input), outputs, initializer=inits)


def _networks(path: Path, model: onnx.ModelProto, meta: dict[str, str]) -> list[tuple[onnx.ModelProto, dict[str, object]]]:
    """The single networks a member holds, each with its record: itself, or an ensemble's members taken apart."""
    records = _ensemble_records(meta)
    if records is None:
        return [(model, _member_record(path, meta))]
    out = []
    shared = {k: v for k, v in meta.items() if k not in DROPPED_KEYS}
    for k, record in enumerate(records):
        single = helper.make_model(_branch(model, k), opset_imports=list(model.opset_import),
                                   producer_name="pedlog.training.ensemble")
        single.ir_version = model.ir_version
        for key, value in {**shared, "pedlog.name": str(record.get("name", f"{path.stem}-m{k}"))}.items():
            single.metadata_props.add(key=key, value=value)
        out.append((single, {**record, "file": f"{path.name} (member {k})"}))
    return out


def merge(paths: list[Path], name: str) -> onnx.ModelProto:
    """The ensemble of the verifiers at `paths` (two or more networks), as one model with their shared input and
    outputs; a path that holds an ensemble contributes each of its networks."""
    if len(paths) < 2:
        raise EnsembleError("an ensemble needs at least two member models")
    loaded = [_load(p) for p in paths]
    metas = [_meta(m) for m in loaded]
    _check_members(paths, loaded, metas)
    networks = [net for p, m, meta in zip(paths, loaded, metas, strict=True) for net in _networks(p, m, meta)]
    models = [m for m, _ in networks]
    records = [r for _, r in networks]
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
    meta["pedlog.training"] = json.dumps({"ensemble": records})
    for key, value in meta.items():
        merged.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(merged)
    return merged


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("members", nargs="+", type=Path, help="verifier ONNX models, two or more (an ensemble: its networks)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--name", help="model name recorded in the metadata (default: the output's stem)")
    args = ap.parse_args(argv)
    try:
        merged = merge(args.members, args.name or args.out.stem)
        onnx.save(merged, str(args.out))
    except (EnsembleError, ModelError, OSError, onnx.checker.ValidationError) as e:
        raise SystemExit(f"pedlog.training.ensemble: {e}") from None
    members = len(json.loads(_meta(merged)["pedlog.training"])["ensemble"])
    print(f"wrote {args.out}: {members} networks from {len(args.members)} files, {len(merged.graph.node)} nodes")


if __name__ == "__main__":
    main()
