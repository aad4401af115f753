"""The training code: network geometry, the exact normalisation fold, temperature fitting, export parity, augmentation."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch  # the train extra, which CI installs with the test extra
from test_detector import build_test_model, scene

from pedlog.datasets import loaders, windowsets
from pedlog.datasets.window import STRIDE, WIN_H, WIN_W
from pedlog.perception.detector import Detector
from pedlog.training import train
from pedlog.training.export import export_onnx
from pedlog.training.model import ARCHS, ExportNet, PedNet
from pedlog.training.validation import fit_temperature, mine_proposals

# The receptive field of each trunk: the classic one's three valid 3x3 / 2 layers see 71x39 of the 72x40 window.
FIELD = {"classic": (71, 39), "patchify": (WIN_H, WIN_W)}


def _net(seed: int = 0, arch: str = "classic") -> PedNet:
    torch.manual_seed(seed)
    net = PedNet(arch=arch)
    # Non-trivial batch-norm statistics, so that folding and export are tested on more than the identity.
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    return net.eval()


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_one_window_gives_one_output_and_images_slide_at_the_stride(arch: str) -> None:
    net = _net(arch=arch)
    logits, parts = net(torch.zeros(1, 3, WIN_H, WIN_W))
    assert logits.shape == (1, 2, 1, 1) and parts.shape == (1, 6, 1, 1)
    fh, fw = FIELD[arch]
    for h, w in ((200, 333), (WIN_H + 7, WIN_W + 15), (WIN_H + 8, WIN_W + 16)):
        logits, _ = net(torch.zeros(1, 3, h, w))
        assert logits.shape[2:] == ((h - fh) // STRIDE + 1, (w - fw) // STRIDE + 1)


def test_the_patchify_trunk_is_the_cheaper_one_per_window() -> None:
    # Why it exists (issue 19): fewer multiply-adds per pixel than the classic trunk, most of them in the stem.
    def macs(net: PedNet) -> int:
        total = 0
        x = torch.zeros(1, 3, WIN_H, WIN_W)
        for block in net.trunk:
            y = block(x)
            conv = block[0]
            total += y.numel() * conv.in_channels * conv.kernel_size[0] * conv.kernel_size[1]
            x = y
        return total

    assert macs(_net(arch="patchify")) < 0.5 * macs(_net(arch="classic"))


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_window_at_a_grid_cell_scores_as_the_crop_does(arch: str) -> None:
    """Valid convolutions: the full-image output at cell (i, j) equals the output on the crop at (8i, 8j)."""
    net = _net(1, arch)
    img = torch.rand(1, 3, 120, 96) * 255
    full = torch.softmax(net(img)[0], 1)[0, 1]
    crop = torch.softmax(net(img[:, :, 16 : 16 + WIN_H, 24 : 24 + WIN_W])[0], 1)[0, 1, 0, 0]
    assert float(full[2, 3].detach()) == pytest.approx(float(crop.detach()), abs=1e-5)


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_folding_the_input_normalisation_is_exact(arch: str) -> None:
    net = _net(2, arch)
    x = torch.rand(2, 3, 90, 70) * 255
    before = [t.detach().clone() for t in net(x)]
    net.fold_input_normalisation()
    after = net(x)
    for a, b in zip(before, after, strict=True):
        assert torch.allclose(a, b, atol=1e-4)


def test_fit_temperature_recovers_a_known_overconfidence() -> None:
    rng = np.random.default_rng(0)
    y = rng.integers(0, 2, 20000)
    x = rng.normal(np.where(y == 1, 1.5, -1.5), 1.0)
    calibrated = 3.0 * x  # two unit Gaussians at +-1.5: the true log-odds are 2 * 1.5 * x
    logits = np.stack([np.zeros_like(x), calibrated], 1) * 4.0  # the same, four times too confident
    assert fit_temperature(logits, y) == pytest.approx(4.0, rel=0.15)


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_export_matches_torch_and_loads_in_the_detector(tmp_path: Path, arch: str) -> None:
    net = _net(3, arch)
    out = tmp_path / "m.onnx"
    export_onnx(net, out, parts=True, history=[{"epoch": 0}], args={"seed": 1}, temperature=1.7, name="test-net")
    det = Detector(out, threshold=0.0)
    assert det.name == "test-net" and det.contract.parts
    windows = (np.random.default_rng(1).random((4, WIN_H, WIN_W, 3)) * 255).astype(np.uint8)
    score, _ = det.score_windows(windows)
    with torch.no_grad():
        ref = ExportNet(net, 1.7)(torch.from_numpy(windows).permute(0, 3, 1, 2).float())[0][:, 0, 0, 0].numpy()
    assert np.allclose(score, ref, atol=2e-4)


def test_flip_mirrors_pixels_and_swaps_the_feet() -> None:
    x = np.zeros((1, WIN_H, WIN_W, 3), np.uint8)
    x[0, :, 0] = 255
    parts = np.array([[20.0, 13.0, 10.0, 59.0, 30.0, 59.0]], np.float32)
    ws = windowsets.WindowSet(x, np.ones(1, np.int64), parts, np.ones(1, bool))
    windowsets.flip(ws, np.array([True]))
    assert ws.x[0, :, WIN_W - 1].min() == 255 and ws.x[0, :, 0].max() == 0
    head, left, right = ws.parts[0].reshape(3, 2)
    assert head[0] == pytest.approx(WIN_W - 1 - 20.0)
    assert left[0] == pytest.approx(WIN_W - 1 - 30.0) and right[0] == pytest.approx(WIN_W - 1 - 10.0)


def test_misplacements_stay_clear_of_the_positive_jitter() -> None:
    """Misaligned negatives never overlap the positives' range (4.5 px shift, 12% scale): labels cannot contradict."""
    rng = np.random.default_rng(0)
    jit = windowsets.Jitter()
    for _ in range(2000):
        log_s, shift = windowsets.misplacement(rng)
        off_scale = abs(log_s) >= 0.45
        off_x = abs(shift[0]) >= 12
        off_y = abs(shift[1]) >= 16
        assert off_scale or off_x or off_y
        assert abs(log_s) > jit.log_scale or max(abs(shift)) > jit.shift


def test_hue_rotation_keeps_grey_pixels_and_brightness_of_unclipped_colours() -> None:
    from pedlog.training.train import rotate_hue

    g = torch.Generator().manual_seed(0)
    x = torch.full((6, 3, 4, 4), 100.0)
    x[:, 0, 0, 0], x[:, 1, 0, 0] = 140.0, 80.0  # one coloured pixel, far from 0 and 255
    y = rotate_hue(x, g, 40.0, frac=1.0)
    assert y.dtype == torch.float32
    assert torch.allclose(y[:, :, 1:, :], x[:, :, 1:, :], atol=1e-3)  # grey stays grey
    assert torch.allclose(y.mean(dim=1), x.mean(dim=1), atol=1e-3)  # rotation about the grey axis keeps the mean
    assert not torch.allclose(y[:, :, 0, 0], x[:, :, 0, 0], atol=1.0)  # the colour moved
    assert torch.equal(rotate_hue(x, g, 40.0, frac=0.0), x)


def test_verifier_export_carries_its_role_and_the_detector_uses_it(tmp_path: Path) -> None:
    first, second = tmp_path / "first.onnx", tmp_path / "verifier.onnx"
    export_onnx(_net(4), first, parts=True, history=[], args={}, name="first")
    export_onnx(
        _net(5), second, parts=True, history=[], args={}, name="second", feet_order="image", verifier_threshold=0.3
    )
    det = Detector(first, threshold=0.0, verifier=second)
    assert det.verifier is not None and det.verifier.contract.proposal_threshold == pytest.approx(0.3)
    assert det.verifier.contract.feet_order == "image" and det.name == "first+second"
    img = (np.random.default_rng(2).random((150, 120, 3)) * 255).astype(np.uint8)
    cand = det.candidates(img, with_windows=True, threshold=0.3)
    got = det.verified(img)
    assert cand.windows is not None
    want, _ = det.verifier.score_windows(cand.windows)
    np.testing.assert_allclose(np.sort(got.score), np.sort(want), atol=1e-6)


def test_image_feet_order_puts_the_left_foot_on_the_left() -> None:
    root = loaders.default_data_root()
    if not (root / "market1501" / "keypoints-train.csv").exists():
        pytest.skip("needs the shared Market-1501 data")
    crops = loaders.load_market(root, "val", feet_order="image")[:200]
    assert crops and all(c.left_foot[0] <= c.right_foot[0] for c in crops)


def test_regression_only_windows_carry_parts_but_no_class() -> None:
    rng = np.random.default_rng(0)
    img = np.zeros((128, 64, 3), np.uint8)
    img[20:120, 20:44] = 200
    crop = loaders.PartCrop(img, np.array([32.0, 22.0]), np.array([28.0, 115.0]), np.array([36.0, 115.0]))
    bg = loaders.NegativeFrame(np.full((200, 200, 3), 60, np.uint8), None)
    ws = windowsets.regression_windows([crop], [bg], 200, rng)
    assert ws.x.shape == (200, WIN_H, WIN_W, 3) and np.all(ws.y == windowsets.IGNORE) and ws.has_parts.all()
    span = ws.parts[:, 3] - ws.parts[:, 1]  # left ankle y - head y, window px
    assert span.min() < 46 * 0.8 and span.max() > 46 * 1.25  # well beyond the positives' +-12%
    logits = torch.zeros(4, 2)
    y = torch.tensor([1, windowsets.IGNORE, 0, windowsets.IGNORE])
    full = torch.nn.functional.cross_entropy(logits, y)
    assert torch.isfinite(full)  # torch skips the ignored labels


def test_part_calibration_fit_recovers_a_known_distortion_and_is_written_to_the_model(tmp_path: Path) -> None:
    import shutil

    from pedlog.perception.boxes import calibrate_parts
    from pedlog.perception.contract import default_model_path
    from pedlog.training import calibrate_parts as cp

    rng = np.random.default_rng(0)
    n = 200
    height = np.full(n, 96.0)
    target_head, target_feet = np.full(n, 77.5), np.full(n, 162.5)
    # Detections whose span is 0.9 of the target's and whose middle sits 8 px high, with noise.
    mid, span = 120.0 - 8.0 + rng.normal(0, 1, n), 85.0 * 0.9 + rng.normal(0, 1, n)
    rows = cp.PartRows(mid - span / 2, mid + span / 2, target_head, target_feet, height, n)
    gain, shift = cp.fit(rows)
    assert gain == pytest.approx(1 / 0.9, rel=0.02) and shift == pytest.approx(8.0 / 76.5, abs=0.01)
    before, after = cp.errors(rows), cp.errors(rows, gain, shift)
    assert abs(after["feet_median"]) < 0.005 < abs(before["feet_median"])
    assert abs(after["head_median"]) < 0.005 < abs(before["head_median"])
    parts = np.stack([np.stack([np.zeros(n), rows.head], 1), np.stack([np.zeros(n), rows.feet], 1)], 1)
    np.testing.assert_allclose(
        calibrate_parts(parts[:, [0, 1, 1]].astype(np.float32), gain, shift)[:, 1, 1], target_feet, atol=4
    )
    model = tmp_path / "m.onnx"
    shutil.copy(default_model_path(), model)
    cp.write_calibration(model, 1.0625, 0.0375)
    c = Detector(model, threads=1, verifier=None).contract
    assert (c.part_gain, c.part_shift) == (1.0625, 0.0375) and c.operating_threshold is not None  # the rest is kept


def test_camvid_people_keeps_whole_upright_people_and_fits_only_the_named_sequences(tmp_path: Path) -> None:
    import cv2

    from pedlog.training import calibrate_parts as cp

    label = np.zeros((360, 480), np.uint8)
    label[100:180, 50:80] = cp.CAMVID_PEDESTRIAN  # kept: 80 x 30 px
    label[100:180, 200:300] = cp.CAMVID_PEDESTRIAN  # a group: too wide
    label[0:90, 400:430] = cp.CAMVID_PEDESTRIAN  # head cut by the top edge
    label[300:330, 120:132] = cp.CAMVID_PEDESTRIAN  # 30 px: too small
    label[200:300, 350:385] = 10  # a cyclist
    np.testing.assert_array_equal(cp._camvid_people(label), [[50, 100, 80, 180]])
    for sub in ("images", "labels"):
        (tmp_path / "camvid" / sub).mkdir(parents=True)
    for seq in ("0016E5", "Seq05VD"):
        cv2.imwrite(str(tmp_path / "camvid" / "labels" / f"{seq}_000001.png"), label)
        cv2.imwrite(str(tmp_path / "camvid" / "images" / f"{seq}_000001.jpg"), np.full((360, 480, 3), 128, np.uint8))
    rows = cp.camvid_part_rows(Detector(threads=1), tmp_path, ("0016E5",))
    assert rows.people == len(cp.CAMVID_SCALES)  # one person, at each scale; one sequence only
    assert len(rows.head) == 0  # a grey frame holds nobody to detect


@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_quantize_in_place_keeps_the_metadata_and_the_scores(tmp_path: Path, arch: str) -> None:
    import cv2

    from pedlog.training.quantize import quantize

    rng = np.random.default_rng(3)
    root = tmp_path / "data"
    for sub in ("negatives/street_gray", "inria_pos"):
        (root / sub).mkdir(parents=True)
    for i in range(10):  # index 2.. of 10 are the training split of the street frames
        cv2.imwrite(str(root / "negatives/street_gray" / f"{i:03d}.jpg"), (rng.random((120, 160)) * 255).astype(np.uint8))
    for i in range(40):
        cv2.imwrite(str(root / "inria_pos" / f"p{i:03d}.jpg"), (rng.random((160, 96, 3)) * 255).astype(np.uint8))
    model = tmp_path / "m.onnx"
    export_onnx(_net(6, arch), model, parts=True, history=[], args={}, temperature=1.3, name="q-net")
    windows = (rng.random((8, WIN_H, WIN_W, 3)) * 255).astype(np.uint8)
    before, _ = Detector(model, threshold=0.0, verifier=None).score_windows(windows)
    quantize(model, model, root)  # in place
    det = Detector(model, threshold=0.0, verifier=None)
    assert det.name == "q-net-int8" and det.contract.parts
    after, _ = det.score_windows(windows)
    assert np.abs(after - before).max() < 0.1  # int8, not a different network


def test_proposal_scale_sets_mine_each_frame_at_its_own_share_of_the_scales(tmp_path: Path) -> None:
    # --proposal-scale-sets K: frame i is mined at the sorted scales [i mod K :: K] only, sets in turn; K = 1 is all.
    model = build_test_model(tmp_path / "toy.onnx")
    frames = [loaders.NegativeFrame(scene([(60 + 30 * i, 40, 90)], h=200, w=240), None) for i in range(4)]
    scales = (1.3, 0.8, 1.0, 1.6)  # unsorted on purpose
    args = argparse.Namespace(
        proposals=model, proposal_threshold=0.3, hard_max=10**6, threads=1, proposal_scale_sets=2, context=0
    )
    got = train._mine_training_proposals(args, frames, scales)
    want = np.concatenate([
        mine_proposals(model, frames[0::2], 0.3, (0.8, 1.3), 10**6, 1),
        mine_proposals(model, frames[1::2], 0.3, (1.0, 1.6), 10**6, 1),
    ])
    assert len(want) > 0 and np.array_equal(got, want)
    args.proposal_scale_sets = 1
    every = train._mine_training_proposals(args, frames, scales)
    assert np.array_equal(every, mine_proposals(model, frames, 0.3, scales, 10**6, 1)) and len(every) > len(got)


def test_calibrating_parts_reads_the_test_sets_only_when_asked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # The protocol: test sets are read once per shipped model. Fitting a candidate's calibration (train's last step,
    # or calibrate_parts without --test) must not run the detector over INRIA test or CamVid Seq05VD.
    from pedlog.training import calibrate_parts as cp

    read: list[str] = []
    rows = cp.PartRows(*(np.full(30, v) for v in (10.0, 90.0, 12.0, 88.0, 100.0)), 30)

    def camvid(_det: object, _root: Path, sequences: tuple[str, ...], scales: tuple[float, ...] = (1.0,)) -> cp.PartRows:
        read.extend(sequences)
        return rows

    def inria(_det: object, _images: object) -> cp.PartRows:
        return rows

    def load_inria(_root: Path, split: str) -> list[np.ndarray]:
        read.append(f"inria-{split}")
        return []

    monkeypatch.setattr(cp, "camvid_part_rows", camvid)
    monkeypatch.setattr(cp, "inria_part_rows", inria)
    monkeypatch.setattr(cp.loaders, "load_inria", load_inria)
    lines = cp.calibrate(tmp_path, None, None)
    assert read == ["0001TP", "0016E5", "0006R0"] and not any("test" in line for line in lines)
    read.clear()
    lines = cp.calibrate(tmp_path, None, None, test=True)
    assert read == ["0001TP", "0016E5", "0006R0", "inria-test", "Seq05VD"]
    assert any("Seq05VD (test)" in line for line in lines) and any("INRIA test" in line for line in lines)
