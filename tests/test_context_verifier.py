"""A verifier whose window reaches beyond the first stage's (context): the detector cuts it from the frame's pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from test_detector import META, build_test_model, iou, scene, write_toy_model

from pedlog.errors import ModelError
from pedlog.perception.contract import NO_MARGINS, Margins, read_contract
from pedlog.perception.detector import Detector

M = 8  # px of context on every side of the first stage's 72x40 window
CTX_H, CTX_W = 72 + 2 * M, 40 + 2 * M
CTX_META = dict(
    META,
    **{
        "pedlog.window_h": str(CTX_H),
        "pedlog.window_w": str(CTX_W),
        "pedlog.person_top": str(10.0 + M),
        "pedlog.person_bottom": str(62.0 + M),
        "pedlog.center_x": str(20.0 + M),
        "pedlog.role": "verifier",
        "pedlog.proposal_threshold": "0.3",
        "pedlog.name": "toy-context",
    },
)


def build_context_verifier(path: Path, marker_weight: float) -> Path:
    """A verifier over the larger window: the toy bar score, plus `marker_weight` for a bright strip on the person's
    left (negative: a "post" beside a "post" is a fence, say, not a person).

    The strip's columns (0..M of the context window) lie outside the first stage's window, so only a verifier that
    is given the frame's real context can see it. The parts are the nominal ones of its own window.
    """
    k = 20.0
    w = np.zeros((1, 3, CTX_H, CTX_W), np.float32)
    inner = np.zeros((CTX_H, CTX_W), bool)
    inner[M : M + 72, M : M + 40] = True
    bar = np.zeros((CTX_H, CTX_W), bool)
    bar[10 + M : 62 + M, 10 + M : 31 + M] = True
    marker = np.zeros((CTX_H, CTX_W), bool)
    marker[10 + M : 62 + M, :M] = True
    w[:, :, bar] = k / (3 * bar.sum() * 255.0)
    w[:, :, inner & ~bar] = -k / (3 * (inner & ~bar).sum() * 255.0)
    w[:, :, marker] = marker_weight * k / (3 * marker.sum() * 255.0)
    parts = np.array([20 + M, 13 + M, 20 + M, 59 + M, 20 + M, 59 + M], np.float32) / np.array([CTX_W, CTX_H] * 3)
    return write_toy_model(path, w, -k / 2, parts, CTX_META)


@pytest.fixture(scope="module")
def first(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_test_model(tmp_path_factory.mktemp("m") / "toy.onnx")


def marked_scene() -> np.ndarray:
    """Two 130 px bars; only the left one has a bright strip 50-70 px left of its axis (outside the first stage's view)."""
    img = scene([(90, 60, 130), (230, 60, 130)])
    img[60:190, 90 - 70 : 90 - 50] = 255
    return img


def test_the_margins_are_whole_pixels_of_context_around_the_same_person() -> None:
    plain = read_contract(Path("first"), META)
    ctx = read_contract(Path("ctx"), CTX_META)
    assert plain.context_margins(ctx) == Margins(M, M, M, M) and plain.context_margins(ctx).any
    assert plain.context_margins(plain) == NO_MARGINS and not NO_MARGINS.any
    assert ctx.context_margins(plain) is None  # a smaller window
    bigger_person = read_contract(Path("p"), dict(CTX_META, **{"pedlog.person_bottom": str(64.0 + M)}))
    assert plain.context_margins(bigger_person) is None  # another person size: not the first stage's windows
    half_px = read_contract(Path("h"), dict(CTX_META, **{"pedlog.center_x": str(20.5 + M)}))
    assert plain.context_margins(half_px) is None


def test_the_verifier_windows_are_the_first_stage_windows_with_the_frames_pixels_around(
    tmp_path: Path, first: Path
) -> None:
    det = Detector(first, threshold=0.5, threads=1, verifier=build_context_verifier(tmp_path / "v.onnx", -2.0))
    img = marked_scene()
    for coarse in (det.coarse_threshold, None):
        det.coarse_threshold = coarse
        ctx = det.candidates(img, with_windows=True, threshold=0.3)
        plain = det.candidates(img, with_windows=True, threshold=0.3, margins=NO_MARGINS)
        assert ctx.windows is not None and plain.windows is not None and len(ctx.score) > 0
        assert ctx.windows.shape[1:] == (CTX_H, CTX_W, 3) and plain.windows.shape[1:] == (72, 40, 3)
        np.testing.assert_array_equal(ctx.score, plain.score)
        np.testing.assert_array_equal(ctx.windows[:, M:-M, M:-M], plain.windows)
        # The strip beside the left bar is in the context of windows whose own first columns are dark.
        left = ctx.xyxy[:, 0] < 160
        seen = ctx.windows[left, :, :M].max(axis=(1, 2, 3)) == 255
        clean = plain.windows[left, :, :2].max(axis=(1, 2, 3)) == 0
        assert (seen & clean).any()
    # Window crops of the verifier's size go through both stages: the first stage scores their middle.
    score, _ = det.score_cascade(ctx.windows)
    vs, _ = det.verifier.score_windows(ctx.windows)
    np.testing.assert_allclose(score, vs, atol=1e-6)  # all proposed at >= 0.3, so all the verifier's
    assert det.context_margins == Margins(M, M, M, M)


def test_a_context_verifier_drops_the_person_its_context_contradicts(tmp_path: Path, first: Path) -> None:
    img = marked_scene()
    # Without the marker's weight it is the plain bar verifier over a larger window: the detections of a verifier of
    # the first stage's own geometry (its parts are mapped back from the larger window).
    blind = Detector(first, threshold=0.5, threads=1, verifier=build_context_verifier(tmp_path / "b.onnx", 0.0))
    plain_meta = dict(META, **{"pedlog.role": "verifier", "pedlog.proposal_threshold": "0.3"})
    plain = Detector(first, threshold=0.5, threads=1, verifier=build_test_model(tmp_path / "p.onnx", meta=plain_meta))
    both, ref = blind.detect(img), plain.detect(img)
    assert len(both) == len(ref) and (both.xyxy[:, 2] < 160).any() and (both.xyxy[:, 0] > 160).any()
    order, ref_order = np.argsort(both.xyxy[:, 0]), np.argsort(ref.xyxy[:, 0])
    for a, b in zip(both.xyxy[order], ref.xyxy[ref_order], strict=True):
        assert iou(a, b) > 0.9, (a, b)
    # The strip beside the left bar, outside every window the first stage scored it by, makes the verifier drop it.
    ctx = Detector(first, threshold=0.5, threads=1, verifier=build_context_verifier(tmp_path / "v.onnx", -2.0))
    found = ctx.detect(img)
    left, right = np.array([90 - 26, 60, 90 + 26, 190], float), np.array([230 - 26, 60, 230 + 26, 190], float)
    assert max(iou(b, left) for b in both.xyxy) > 0.5 and max(iou(b, right) for b in both.xyxy) > 0.5
    assert max(iou(b, right) for b in found.xyxy) > 0.5, found.xyxy
    assert max((iou(b, left) for b in found.xyxy), default=0.0) < 0.3, found.xyxy


def test_a_verifier_with_another_person_size_is_refused_in_one_line(tmp_path: Path, first: Path) -> None:
    path = build_context_verifier(tmp_path / "v.onnx", -2.0)
    m = onnx.load(str(path))
    for p in m.metadata_props:
        if p.key == "pedlog.person_bottom":
            p.value = str(60.0 + M)
    onnx.save(m, str(path))
    with pytest.raises(ModelError, match=r"does not contain the model's .*whole pixels of context") as err:
        Detector(first, verifier=path)
    assert "\n" not in str(err.value)
