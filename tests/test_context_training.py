"""Training windows with context (pedlog.datasets.window.Geometry): the canonical window plus the scene around it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch  # the train extra, which CI installs with the test extra
from test_detector import build_test_model, scene

from pedlog.datasets import driving, windowsets
from pedlog.datasets.loaders import NegativeFrame, PartCrop
from pedlog.datasets.window import CANONICAL, WIN_H, WIN_W, Geometry
from pedlog.perception.contract import Margins
from pedlog.perception.detector import Detector
from pedlog.training import train
from pedlog.training.export import export_onnx
from pedlog.training.model import PedNet
from pedlog.training.validation import mine_proposals

C = 8
GEO = Geometry(C)


def _frame(seed: int = 0) -> driving.DrivingFrame:
    rng = np.random.default_rng(seed)
    image = (rng.random((360, 480, 3)) * 255).astype(np.uint8)
    label = np.full((360, 480), driving.ROAD, np.uint8)
    return driving.DrivingFrame("f", image, label, np.zeros((361, 481), np.int32))


def test_the_geometry_moves_the_nominal_person_by_the_context_and_keeps_its_size() -> None:
    assert (CANONICAL.win_h, CANONICAL.win_w, CANONICAL.person_top, CANONICAL.center_x) == (WIN_H, WIN_W, 10.0, 20.0)
    assert (GEO.win_h, GEO.win_w) == (WIN_H + 2 * C, WIN_W + 2 * C)
    assert GEO.person_bottom - GEO.person_top == CANONICAL.person_bottom - CANONICAL.person_top
    assert (GEO.head_y - CANONICAL.head_y, GEO.ankle_y - CANONICAL.ankle_y, GEO.center_x - CANONICAL.center_x) == (C,) * 3


def test_driving_person_windows_with_context_hold_the_canonical_window_and_the_frame_around_it() -> None:
    frames = [_frame()]
    people = [driving.DrivingPerson(0, np.array([200.0, 100.0, 240.0, 200.0]), np.array(
        [[220, 106], [212, 194], [228, 194]], np.float32))]
    x0, p0 = driving.person_windows(frames, people, 12, np.random.default_rng(5), windowsets.Jitter())
    x1, p1 = driving.person_windows(frames, people, 12, np.random.default_rng(5), windowsets.Jitter(), GEO)
    assert x0.shape[1:] == (WIN_H, WIN_W, 3) and x1.shape[1:] == (GEO.win_h, GEO.win_w, 3)
    # A whole-pixel translation of the same warp: the inner window is the canonical one (but for OpenCV's fixed-point
    # rounding of the sample positions, which depends on where the window starts: under 2% of values, by a few levels).
    diff = np.abs(x1[:, C:-C, C:-C].astype(int) - x0)
    assert np.mean(diff > 0) < 0.02 and diff.max() <= 12
    np.testing.assert_allclose(p1, p0 + C, atol=1e-4)
    # The margins are the frame's pixels (random noise there), not a replicated edge.
    assert x1[:, :C].std() > 40


def test_every_generator_draws_windows_of_the_geometry_it_is_given() -> None:
    rng = np.random.default_rng(0)
    img = (rng.random((128, 64, 3)) * 255).astype(np.uint8)
    crop = PartCrop(img, np.array([32.0, 12.0]), np.array([28.0, 118.0]), np.array([36.0, 118.0]))
    negs = [NegativeFrame((rng.random((240, 320, 3)) * 255).astype(np.uint8), None)]
    inria = [(rng.random((160, 96, 3)) * 255).astype(np.uint8)]
    ws = windowsets.make_windows([crop], inria, negs, 5, 5, 20, rng, n_misaligned=6, geo=GEO)
    assert ws.x.shape == (30, GEO.win_h, GEO.win_w, 3)
    reg = windowsets.regression_windows([crop], negs, 4, rng, geo=GEO)
    assert reg.x.shape == (4, GEO.win_h, GEO.win_w, 3)
    frames = [_frame(1)]
    xs, parts = driving.pasted_windows(frames, [crop], 4, rng, windowsets.Jitter(), (0.5, 100.0), GEO)
    assert xs.shape[1:] == (GEO.win_h, GEO.win_w, 3) and len(xs) == 4
    # The pasted person's head and feet sit where the geometry puts the nominal ones, within the jitter.
    assert np.all(np.abs(parts[:, 1] - GEO.head_y) < 12) and np.all(np.abs(parts[:, 0] - GEO.center_x) < 8)


def test_proposals_mined_with_context_are_the_first_stages_windows_with_their_surroundings(tmp_path: Path) -> None:
    model = build_test_model(tmp_path / "toy.onnx")
    frames = [NegativeFrame(scene([(80, 40, 90), (200, 60, 110)], h=200, w=260), None)]
    plain = mine_proposals(model, frames, 0.3, (1.0, 0.8), 10**6, 1)
    ctx = mine_proposals(model, frames, 0.3, (1.0, 0.8), 10**6, 1, GEO)
    assert len(plain) > 0 and ctx.shape == (len(plain), GEO.win_h, GEO.win_w, 3)
    np.testing.assert_array_equal(ctx[:, C:-C, C:-C], plain)


def test_a_context_verifier_trains_exports_and_rescores_the_first_stages_proposals(tmp_path: Path) -> None:
    assert train.parse_args(["--context", "8", "--proposals", "m.onnx", "--hard-every", "0"]).context == 8
    torch.manual_seed(0)
    net = PedNet(window=(GEO.win_h, GEO.win_w)).eval()
    logits, _ = net(torch.zeros(1, 3, GEO.win_h, GEO.win_w))
    assert logits.shape == (1, 2, 1, 1)  # one window, one output
    out = tmp_path / "ctx.onnx"
    export_onnx(net, out, parts=True, history=[{"epoch": 0}], args={"seed": 0}, verifier_threshold=0.3, geo=GEO)
    back, _ = PedNet.from_onnx(out)  # read back with the window from its metadata
    back.eval()
    first = build_test_model(tmp_path / "toy.onnx")
    det = Detector(first, threshold=0.0, threads=1, verifier=out)
    assert det.contract.context_margins(det.verifier.contract) == Margins(C, C, C, C)
    img = scene([(150, 60, 130)])
    cand = det.candidates(img, with_windows=True, threshold=0.3)
    assert cand.windows is not None and cand.windows.shape[1:] == (GEO.win_h, GEO.win_w, 3)
    score, _ = det.verifier.score_windows(cand.windows)
    with torch.no_grad():
        ref = torch.softmax(back(torch.from_numpy(cand.windows).permute(0, 3, 1, 2).float())[0], 1)[:, 1, 0, 0]
    np.testing.assert_allclose(score, ref.numpy(), atol=1e-4)
    assert len(det.detect(img).score) >= 0  # the whole cascade runs with the larger window


def test_the_geometry_for_a_verifiers_margins_is_its_context_on_every_side() -> None:
    import pytest

    from pedlog.datasets.window import geometry_for

    assert geometry_for(Margins(C, C, C, C)) == GEO and geometry_for(Margins()) == CANONICAL
    with pytest.raises(ValueError, match="differ between sides"):
        geometry_for(Margins(8, 8, 4, 4))
