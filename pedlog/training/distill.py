"""Knowledge distillation: train one network to reproduce an exported model's outputs (a verifier's, an ensemble's).

    python -m pedlog.training.train ... the verifier's recipe ... --distill pedlog/models/pedlog-verifier.onnx
    python -m pedlog.training.train --arch patchify --distill pedlog/models/pedlog-mtnet.onnx   # a first stage's

Why: pedlog-verifier-v12 averages three networks, which removes part of each training run's luck (MODEL_CARD,
"pedlog-verifier-v12") but costs 2.1 times one network per window. A student trained on the ensemble's soft scores
and its head and feet (Hinton et al. 2015, "Distilling the knowledge in a neural network") can keep much of that at
one network's cost. The teacher runs through onnxruntime on exactly the augmented windows the student sees, so any
exported model of the window contract (a verifier, a merged ensemble, a first stage) can teach, and the recipe
reproduces from the shipped file. Session 17 taught a patchify first stage by the shipped one this way (MODEL_CARD,
"A patchify first stage taught by the shipped one").
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F

# The teacher's probability is float32 softmax output: 0 or 1 exactly would give an infinite logit.
_EPS = 1e-7


@dataclass(frozen=True)
class TeacherOutput:
    """The teacher on a batch: score logit (N,) (its own temperature applied) and parts (N, 6) in window fractions."""

    logit: torch.Tensor
    parts: torch.Tensor


class Teacher:
    """An exported pedlog model scored with onnxruntime on (N, 3, 72, 40) float 0..255 windows, as the detector does."""

    def __init__(self, path: Path, threads: int) -> None:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        self._session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        self._input = self._session.get_inputs()[0].name
        self.name = self._session.get_modelmeta().custom_metadata_map.get("pedlog.name", path.name)

    def __call__(self, x: torch.Tensor, context: int = 0) -> TeacherOutput:
        """Score windows; a student that sees `context` px more on every side gives the teacher its own window of them.

        The parts come back in fractions of the student's window.
        """
        student = np.array([x.shape[3], x.shape[2]] * 3, np.float32)
        if context:
            x = x[:, :, context:-context, context:-context]
        score, parts = self._session.run(None, {self._input: np.ascontiguousarray(x.numpy(), np.float32)})
        p = np.clip(score[:, 0, 0, 0].astype(np.float64), _EPS, 1.0 - _EPS)
        logit = np.log(p) - np.log1p(-p)
        frac = parts[:, :, 0, 0]
        if context:  # teacher px, moved by the context, over the student's size
            frac = (frac * np.array([x.shape[3], x.shape[2]] * 3, np.float32) + context) / student
        return TeacherOutput(torch.from_numpy(logit.astype(np.float32)), torch.from_numpy(np.ascontiguousarray(frac)))


def soft_score_loss(student_logits: torch.Tensor, teacher_logit: torch.Tensor, temperature: float) -> torch.Tensor:
    """Binary cross-entropy of the student's score against the teacher's, both softened by `temperature`.

    `student_logits` is the student's (N, 2) class logits; its score logit is their difference. The loss is scaled
    by temperature squared, so that its gradients keep their size as the temperature changes (Hinton et al.). Every
    window counts, the regression-only ones too: the teacher has a score for windows that carry no class label.
    """
    d = (student_logits[:, 1] - student_logits[:, 0]) / temperature
    target = torch.sigmoid(teacher_logit / temperature)
    return F.binary_cross_entropy_with_logits(d, target) * temperature**2


def soft_parts_loss(student_parts: torch.Tensor, teacher: TeacherOutput, labelled: torch.Tensor) -> torch.Tensor:
    """Squared error to the teacher's head and feet on windows without part labels, weighted by its probability.

    Refinement averages the head and feet of windows around each detection by their odds, so a verifier's parts on
    misaligned and unlabelled windows matter where a person is. The teacher's probability says where that is, and
    its parts are only followed there; windows with labels keep their labels (the caller's loss).
    """
    free = ~labelled
    if not bool(free.any()):
        return torch.zeros(())
    w = torch.sigmoid(teacher.logit[free])
    se = ((student_parts[free] - teacher.parts[free]) ** 2).mean(dim=1)
    return (w * se).sum() / w.sum().clamp_min(1e-6)
