"""Distillation (pedlog.training.distill): the teacher read as the detector reads it, and losses that pull to it."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch  # the train extra, which CI installs with the test extra
from test_detector import build_test_model

from pedlog.datasets.window import WIN_H, WIN_W
from pedlog.datasets.windowsets import IGNORE, WindowSet
from pedlog.perception.detector import Detector
from pedlog.training import train
from pedlog.training.distill import Teacher, TeacherOutput, soft_parts_loss, soft_score_loss
from pedlog.training.model import PedNet, predict_logits, to_tensor


def _windows(n: int, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((n, WIN_H, WIN_W, 3)) * 255).astype(np.uint8)


def test_the_teacher_gives_the_logit_of_the_score_the_detector_reads(tmp_path: Path) -> None:
    model = build_test_model(tmp_path / "toy.onnx")
    x = _windows(6) // 4  # dark
    x[:3, 10:62, 10:31] = 255  # bright upright bars: the toy model's pedestrians
    score, parts = Detector(model, threshold=0.0).score_windows(x)
    got = Teacher(model, threads=1)(to_tensor(x))
    assert np.allclose(torch.sigmoid(got.logit).numpy(), score, atol=1e-5)
    assert got.logit[:3].min() > 0 > got.logit[3:].max()
    assert got.parts.shape == (6, 6)
    # The detector reports parts in window px; the teacher keeps the network's window fractions (the student's units).
    assert np.allclose(got.parts.numpy() * np.array([WIN_W, WIN_H] * 3), parts.reshape(6, 6), atol=1e-3)


def test_the_soft_score_loss_is_least_where_the_student_agrees_with_the_teacher() -> None:
    teacher = torch.tensor([3.0, -2.0, 0.5])
    for temperature in (1.0, 2.0):
        agree = torch.stack([torch.zeros(3), teacher], dim=1).requires_grad_(True)
        soft_score_loss(agree, teacher, temperature).backward()
        assert agree.grad is not None and float(agree.grad.abs().max()) < 1e-6
        off = torch.stack([torch.zeros(3), teacher + torch.tensor([1.0, -1.0, 0.3])], dim=1)
        assert soft_score_loss(off, teacher, temperature) > soft_score_loss(agree.detach(), teacher, temperature)


def test_the_soft_parts_loss_skips_labelled_windows_and_follows_the_teacher_where_it_sees_a_person() -> None:
    tparts = torch.zeros(3, 6)
    t = TeacherOutput(torch.tensor([8.0, -8.0, 8.0]), tparts)
    student = torch.zeros(3, 6)
    student[1] = 1.0  # the teacher says "no person" here: its parts hardly count
    student[2] = 5.0  # labelled: the caller's loss owns it
    loss = soft_parts_loss(student, t, labelled=torch.tensor([False, False, True]))
    assert 0 < float(loss) < 1e-3
    student[0] = 0.5
    assert float(soft_parts_loss(student, t, torch.tensor([False, False, True]))) > 0.2
    assert float(soft_parts_loss(student, t, torch.tensor([True, True, True]))) == 0.0


def test_a_student_trained_only_on_the_teacher_comes_to_rank_windows_as_it_does(tmp_path: Path) -> None:
    # The whole loop of `train_epoch` with a teacher and no usable labels (all IGNORE): what it learns is the teacher.
    teacher_file = build_test_model(tmp_path / "toy.onnx")  # bright upright bar on dark: pedestrian
    rng = np.random.default_rng(1)
    x = _windows(512, seed=1) // 4
    x[:, 10:62, 10:31] = (rng.random(len(x)) * 255).astype(np.uint8)[:, None, None, None]  # bars of every brightness
    ws = WindowSet(x, np.full(len(x), IGNORE, np.int64), np.zeros((len(x), 6), np.float32), np.zeros(len(x), bool))
    want = Teacher(teacher_file, threads=1)(to_tensor(x)).logit.numpy()

    def agreement(net: PedNet) -> float:
        got = predict_logits(net, x)
        return float(np.corrcoef(got[:, 1] - got[:, 0], want)[0, 1])

    args = argparse.Namespace(
        width=1.0, arch="classic", init=None, lr=3e-3, market=0, inria=0, neg=len(x), reg_only=0, camvid_pos=0,
        paste_pos=0, object_neg=0, batch=64, epochs=8, no_parts=False, reg_weight=10.0, distill=teacher_file,
        threads=1, hue=0.0, distill_weight=1.0, distill_temperature=1.0, context=0,
    )
    torch.manual_seed(1)
    o = train.start_optimisation(args, pool=0)
    before = agreement(o.net)
    g = torch.Generator().manual_seed(0)
    for _ in range(args.epochs):
        train.train_epoch(o, ws, args, rng, g)
    after = agreement(o.net)
    assert after > 0.8 and after > before + 0.3, (before, after)
