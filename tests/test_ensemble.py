"""pedlog.training.ensemble: verifiers merged into one model that averages their logits and parts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import numpy_helper

from pedlog.perception.contract import DEFAULT_VERIFIER_NAME, default_model_path
from pedlog.perception.detector import Detector
from pedlog.training.ensemble import DROPPED_KEYS, EnsembleError, merge

DEFAULT_MODEL = default_model_path()
DEFAULT_VERIFIER = default_model_path(DEFAULT_VERIFIER_NAME)


def _run(path: Path | onnx.ModelProto, x: np.ndarray) -> list[np.ndarray]:
    src = path.SerializeToString() if isinstance(path, onnx.ModelProto) else str(path)
    return ort.InferenceSession(src, providers=["CPUExecutionProvider"]).run(None, {"image": x})


def _windows(n: int = 16) -> np.ndarray:
    return np.random.default_rng(3).uniform(0, 255, (n, 3, 72, 40)).astype(np.float32)


def _logit(p: np.ndarray) -> np.ndarray:
    return np.log(p / (1 - p))


def _perturbed(tmp_path: Path) -> Path:
    """The shipped verifier with its last convolutions' biases moved: a second member whose outputs differ."""
    m = onnx.load(str(DEFAULT_VERIFIER))
    convs = [n for n in m.graph.node if n.op_type == "Conv"]
    biases = {n.input[2] for n in convs[-2:]}
    for init in m.graph.initializer:
        if init.name in biases:
            b = numpy_helper.to_array(init).copy()
            b += np.linspace(-0.6, 0.6, b.size, dtype=np.float32)
            init.CopyFrom(numpy_helper.from_array(b, init.name))
    out = tmp_path / "perturbed.onnx"
    onnx.save(m, str(out))
    return out


def test_the_ensemble_of_two_is_their_mean_logit_and_mean_parts(tmp_path: Path) -> None:
    other = _perturbed(tmp_path)
    x = _windows()
    a, b = _run(DEFAULT_VERIFIER, x), _run(other, x)
    assert np.abs(a[0] - b[0]).max() > 0.01  # the members differ, or the test would show nothing
    e = _run(merge([DEFAULT_VERIFIER, other], "e"), x)
    expected = 1 / (1 + np.exp(-(_logit(a[0].astype(np.float64)) + _logit(b[0].astype(np.float64))) / 2))
    np.testing.assert_allclose(e[0], expected, atol=2e-6)
    np.testing.assert_allclose(e[1], (a[1] + b[1]) / 2, atol=1e-5)


def test_a_model_merged_with_itself_slides_over_an_image_as_it_does(tmp_path: Path) -> None:
    x = np.random.default_rng(4).uniform(0, 255, (1, 3, 150, 97)).astype(np.float32)
    one, two = _run(DEFAULT_VERIFIER, x), _run(merge([DEFAULT_VERIFIER, DEFAULT_VERIFIER], "e"), x)
    assert two[0].shape == one[0].shape == (1, 1, 10, 8)
    np.testing.assert_allclose(two[0], one[0], atol=1e-6)
    np.testing.assert_allclose(two[1], one[1], atol=1e-6)


def test_the_members_calibrations_are_dropped_and_their_geometry_kept(tmp_path: Path) -> None:
    merged = merge([DEFAULT_VERIFIER, _perturbed(tmp_path)], "pedlog-verifier-e")
    meta = {p.key: p.value for p in merged.metadata_props}
    src = {p.key: p.value for p in onnx.load(str(DEFAULT_VERIFIER)).metadata_props}
    assert meta["pedlog.name"] == "pedlog-verifier-e"
    members = json.loads(meta["pedlog.training"])["ensemble"]
    # Both files are ensembles of three: six networks, each with its own recipe kept.
    files = (DEFAULT_VERIFIER.name, "perturbed.onnx")
    assert [m["file"] for m in members] == [f"{f} (member {k})" for f in files for k in range(3)]
    assert members[:3] == [
        {**r, "file": f"{DEFAULT_VERIFIER.name} (member {k})"}
        for k, r in enumerate(json.loads(src["pedlog.training"])["ensemble"])
    ]
    for key in ("pedlog.window_h", "pedlog.window_w", "pedlog.feet_order", "pedlog.role", "pedlog.proposal_threshold"):
        assert meta[key] == src[key]
    assert not {k for k in meta if k in DROPPED_KEYS} - {"pedlog.name", "pedlog.training"}
    # The detector loads it as a verifier (the contract is one final-stage model); its threshold falls back to 0.5.
    out = tmp_path / "e.onnx"
    onnx.save(merged, str(out))
    det = Detector(verifier=out, score_calibration=False)
    assert det.threshold == 0.5
    assert "pedlog-verifier-e" in det.name


def test_detection_only_members_merge_and_keep_their_unused_parts_output(tmp_path: Path) -> None:
    # The --no-parts ablation has a parts output but pedlog.parts 0: its ensemble is the ablation of the shipped one.
    m = onnx.load(str(DEFAULT_VERIFIER))
    for p in m.metadata_props:
        if p.key == "pedlog.parts":
            p.value = "0"
    detonly = tmp_path / "detonly.onnx"
    onnx.save(m, str(detonly))
    merged = merge([detonly, detonly], "d")
    assert [o.name for o in merged.graph.output] == ["score", "parts"]
    assert {p.key: p.value for p in merged.metadata_props}["pedlog.parts"] == "0"
    with pytest.raises(EnsembleError, match=r"metadata pedlog\.parts"):
        merge([detonly, DEFAULT_VERIFIER], "d")


def test_members_that_disagree_on_the_window_are_refused_with_the_key(tmp_path: Path) -> None:
    with pytest.raises(EnsembleError, match=r"metadata pedlog\.feet_order is None"):
        merge([DEFAULT_VERIFIER, DEFAULT_MODEL], "e")
    with pytest.raises(EnsembleError, match="at least two"):
        merge([DEFAULT_VERIFIER], "e")
    argv = [str(DEFAULT_VERIFIER), str(DEFAULT_MODEL), "--out", str(tmp_path / "x.onnx")]
    r = subprocess.run([sys.executable, "-m", "pedlog.training.ensemble", *argv], capture_output=True, text=True, check=False)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "pedlog.feet_order" in r.stderr
    assert not (tmp_path / "x.onnx").exists()
    # A file that is not an ONNX model: one line naming it, not a traceback.
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    r = subprocess.run(
        [sys.executable, "-m", "pedlog.training.ensemble", str(junk), str(DEFAULT_VERIFIER), "--out", str(tmp_path / "y.onnx")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert r.returncode != 0 and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "junk.onnx" in r.stderr


def _networks_of(path: Path, tmp_path: Path) -> list[Path]:
    """The single networks an ensemble file holds, each saved on its own (pedlog.training.ensemble takes them apart)."""
    from pedlog.training.ensemble import _meta, _networks

    model = onnx.load(str(path))
    out = []
    for k, (net, _) in enumerate(_networks(path, model, _meta(model))):
        f = tmp_path / f"net{k}.onnx"
        onnx.save(net, str(f))
        out.append(f)
    return out


def test_an_ensemble_taken_apart_and_merged_again_is_the_same_model_to_the_bit(tmp_path: Path) -> None:
    nets = _networks_of(DEFAULT_VERIFIER, tmp_path)
    assert len(nets) == 3  # the shipped verifier is v12: three networks
    x = _windows()
    outs = [_run(n, x) for n in nets]
    assert min(np.abs(outs[0][0] - o[0]).max() for o in outs[1:]) > 1e-3  # three different networks, not one thrice
    again = merge(nets, "again")
    shipped, merged = _run(DEFAULT_VERIFIER, x), _run(again, x)
    assert np.array_equal(shipped[0], merged[0]) and np.array_equal(shipped[1], merged[1])
    names = [r["name"] for r in json.loads({p.key: p.value for p in again.metadata_props}["pedlog.training"])["ensemble"]]
    assert names == ["pedlog-verifier-v10", "pedlog-verifier-s2", "pedlog-verifier-p2"]


def test_a_network_added_to_an_ensemble_weighs_as_much_as_each_of_its_members(tmp_path: Path) -> None:
    other = _perturbed(tmp_path)  # the shipped ensemble with its last member's heads moved
    (tmp_path / "other").mkdir()
    extra = _networks_of(other, tmp_path / "other")[2]
    x = _windows()
    singles = [_run(n, x) for n in [*_networks_of(DEFAULT_VERIFIER, tmp_path), extra]]
    e = _run(merge([DEFAULT_VERIFIER, extra], "four"), x)
    z = np.mean([_logit(np.clip(s[0].astype(np.float64), 1e-7, 1 - 1e-7)) for s in singles], axis=0)
    np.testing.assert_allclose(e[0], 1 / (1 + np.exp(-z)), atol=2e-6)  # a quarter each, not half for the new one
    np.testing.assert_allclose(e[1], np.mean([s[1] for s in singles], axis=0), atol=1e-5)
    record = json.loads({p.key: p.value for p in merge([DEFAULT_VERIFIER, extra], "four").metadata_props}["pedlog.training"])
    assert [r["file"] for r in record["ensemble"]][:3] == [f"{DEFAULT_VERIFIER.name} (member {k})" for k in range(3)]
