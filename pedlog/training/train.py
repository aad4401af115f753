"""Train the multi-task pedestrian network and export it as ONNX.

    pip install -e '.[train]'          # torch==2.13.0, CPU build
    python -m pedlog.training.train --out pedlog/models/pedlog-mtnet.onnx     # the defaults are the shipped recipe

Positives: Market-1501 crops with OpenPose head and ankle targets pasted over real street background, and INRIA
positives (classification only). Negatives: grey in-car street frames, INRIA negatives and person-free CamVid windows,
plus hard negatives mined with the network itself on those frames. The regression loss is applied on positives with
part labels only; `--no-parts` trains the detection-only network of the paper's ablation the same way.

The second stage (the verifier, a wider network that rescores only the windows the first stage proposes) is trained
with the same loop, its hard negatives being exactly what the shipped first stage proposes on the negative frames:

    python -m pedlog.training.train --proposals pedlog/models/pedlog-mtnet.onnx --width 2 --epochs 16 \
        --neg 50000 --hard-max 100000 --hard-every 0 --hue 30 --feet-order image --reg-only 25000 \
        --proposal-scales 0.7 0.78 0.85 0.92 1.0 1.1 1.2 1.32 1.45 1.6 1.75 1.92 2.1 2.3 \
        --out pedlog/models/pedlog-verifier.onnx

Either ends by fitting the head and feet calibration on CamVid's labelled pedestrians of the training sequences
(pedlog.training.calibrate_parts) and recording it in the exported model. The shipped first stage is then quantised
to int8 and calibrated again, the verifier after it (the cascade's calibration runs through the first stage):

    python -m pedlog.training.quantize pedlog/models/pedlog-mtnet.onnx --out pedlog/models/pedlog-mtnet.onnx
    python -m pedlog.training.calibrate_parts --no-verifier --write
    python -m pedlog.training.calibrate_parts --write
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from pedlog.datasets import driving, loaders
from pedlog.datasets.loaders import NegativeFrame, PartCrop
from pedlog.datasets.window import STRIDE, WIN_H, WIN_W, Geometry
from pedlog.datasets.windowsets import IGNORE, Jitter, WindowSet, flip, make_windows, regression_windows
from pedlog.evaluation.windows import miss_rate_at_fppw
from pedlog.training.calibrate_parts import calibrate
from pedlog.training.distill import Teacher, soft_parts_loss, soft_score_loss
from pedlog.training.export import export_onnx
from pedlog.training.model import ARCHS, PedNet, predict, predict_logits, to_tensor
from pedlog.training.validation import (
    VAL_PROPOSAL_SCALES,
    cap_pool,
    fit_temperature,
    mine_proposals,
    operating_threshold,
    validation_windows,
)

# -- augmentation and hard negatives -------------------------------------------------------------------------------


def photometric(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Jitter contrast, brightness, colour balance, greyness and noise: (N,3,H,W) float 0..255 in and out."""
    n = x.shape[0]
    a = torch.empty(n, 1, 1, 1).uniform_(0.6, 1.4, generator=g)
    b = torch.empty(n, 1, 1, 1).uniform_(-35, 35, generator=g)
    gain = torch.empty(n, 3, 1, 1).uniform_(0.88, 1.12, generator=g)
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * a * gain + mean + b
    # Grey in-car cameras exist, and the street negatives are grey: grey positives keep colour from being a cue.
    grey = torch.rand(n, generator=g) < 0.25
    x[grey] = x[grey].mean(dim=1, keepdim=True).expand(-1, 3, -1, -1)
    x = x + torch.randn(x.shape, generator=g) * torch.empty(n, 1, 1, 1).uniform_(0, 6, generator=g)
    return x.clamp_(0, 255)


def rotate_hue(x: torch.Tensor, g: torch.Generator, max_deg: float, frac: float = 0.5) -> torch.Tensor:
    """Rotate the colours of a fraction of windows about the grey axis by up to +-max_deg: (N,3,H,W) in and out.

    Autumn foliage, red kerbs and orange signs are what the first stage confuses with people on driving frames, and
    the negative frames (grey, or CamVid's green English suburbs) hold few such colours: hue rotation supplies them.
    """
    n = x.shape[0]
    ang = torch.empty(n).uniform_(-max_deg, max_deg, generator=g) * (torch.rand(n, generator=g) < frac)
    a = torch.deg2rad(ang)
    c, s = torch.cos(a), torch.sin(a)
    k = float(1.0 / np.sqrt(3.0))
    # Rodrigues' rotation about the unit grey axis (1,1,1)/sqrt(3): R = cI + s[k]x + (1-c)kk^T.
    eye = torch.eye(3).expand(n, 3, 3)
    cross = torch.tensor([[0.0, -k, k], [k, 0.0, -k], [-k, k, 0.0]], dtype=torch.float32).expand(n, 3, 3)
    outer = torch.full((3, 3), k * k).expand(n, 3, 3)
    r = c[:, None, None] * eye + s[:, None, None] * cross + (1 - c)[:, None, None] * outer
    return torch.einsum("nij,njhw->nihw", r, x).clamp_(0, 255)


def blur_some(ws: WindowSet, rng: np.random.Generator, frac: float = 0.2) -> None:
    """Blur a fraction of windows in place (defocus and motion blur of real cameras)."""
    for i in np.flatnonzero(rng.random(len(ws.y)) < frac):
        k = int(rng.choice([3, 5]))
        ws.x[i] = cv2.GaussianBlur(ws.x[i], (k, k), 0) if rng.random() < 0.5 else cv2.blur(ws.x[i], (k, 1))


def norm_parts(p: np.ndarray, window: tuple[int, int] = (WIN_H, WIN_W)) -> torch.Tensor:
    """Parts in px (n, 6) -> fractions of the (h, w) window."""
    scale = np.array([window[1], window[0]] * 3, np.float32)
    return torch.from_numpy(p / scale)


def mine_hard(
    net: PedNet, frames: list[NegativeFrame], rng: np.random.Generator, limit: int, thr: float = 0.3
) -> np.ndarray:
    """Scan negative frames densely over a pyramid and return the windows the network calls pedestrian."""
    net.eval()
    found: list[np.ndarray] = []
    order = rng.permutation(len(frames))
    with torch.no_grad():
        for fi in order:
            f = frames[fi]
            h, w = f.image.shape[:2]
            for wh in (72, 96, 128, 170, 230, 300):
                s = WIN_H / wh
                if h * s < WIN_H or w * s < WIN_W:
                    continue
                img = cv2.resize(f.image, (int(w * s), int(h * s)), interpolation=cv2.INTER_AREA)
                logits, _ = net(to_tensor(img[None]))
                p = torch.softmax(logits, 1)[0, 1].numpy()
                ys, xs = np.nonzero(p > thr)
                if len(ys) > 12:
                    keep = np.argsort(-p[ys, xs])[:12]
                    ys, xs = ys[keep], xs[keep]
                for yy, xx in zip(ys, xs, strict=True):
                    y0, x0 = yy * STRIDE, xx * STRIDE
                    if f.forbidden is not None:
                        ii = f.forbidden
                        a, b = int(y0 / s), int(x0 / s)
                        c, d = min(int((y0 + WIN_H) / s), h), min(int((x0 + WIN_W) / s), w)
                        if ii[c, d] - ii[a, d] - ii[c, b] + ii[a, b] > 0:
                            continue
                    win = img[y0 : y0 + WIN_H, x0 : x0 + WIN_W]
                    if win.shape[:2] == (WIN_H, WIN_W):  # the receptive field is 71x39: the last row may be missing
                        found.append(win.copy())
            if len(found) >= limit:
                break
    net.train()
    return np.stack(found[:limit]) if found else np.zeros((0, WIN_H, WIN_W, 3), np.uint8)


# -- the steps of a training run, in the order main() takes them --------------------------------------------------


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Return the training options; the defaults are the shipped first stage's recipe."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=loaders.default_data_root())
    ap.add_argument("--out", type=Path, default=Path("pedlog/models/pedlog-mtnet.onnx"))
    ap.add_argument("--epochs", type=int, default=16)
    ap.add_argument("--market", type=int, default=30000, help="Market positives drawn per epoch")
    ap.add_argument("--inria", type=int, default=10000, help="INRIA positives drawn per epoch")
    ap.add_argument("--neg", type=int, default=90000, help="negatives drawn per epoch (including misaligned ones)")
    ap.add_argument("--misaligned", type=int, default=25000,
                    help="of those, pedestrians at the wrong scale or offset (0: background only)")
    ap.add_argument("--hard-every", type=int, default=4, help="mine hard negatives every N epochs")
    ap.add_argument("--hard-max", type=int, default=40000)
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument("--arch", choices=sorted(ARCHS), default="classic",
                    help="the trunk (pedlog.training.model.ARCHS): classic 3x3 / 2 layers, or a 4x4 / 4 patchify stem")
    ap.add_argument("--reg-weight", type=float, default=10.0)
    ap.add_argument("--no-parts", action="store_true", help="detection-only ablation (no regression loss)")
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--proposals", type=Path, default=None,
                    help="train a verifier: the hard negatives are what this first-stage ONNX model proposes")
    ap.add_argument("--proposal-threshold", type=float, default=0.3)
    ap.add_argument("--proposal-scales", type=float, nargs="+", default=list(VAL_PROPOSAL_SCALES),
                    help="the negative frames are resized by these factors before the first stage proposes on them")
    ap.add_argument("--proposal-every", type=int, default=1,
                    help="mine the proposals on every Nth training negative frame only (the mining's cost)")
    ap.add_argument("--proposal-scale-sets", type=int, default=1,
                    help="K > 1: deal the sorted --proposal-scales round-robin into K sets and mine frame i at set i mod K "
                         "only (1/K of the mining's cost, every scale still seen)")
    ap.add_argument("--hue", type=float, default=0.0, help="rotate the hue of half the windows by up to this (deg)")
    ap.add_argument("--reg-only", type=int, default=0,
                    help="Market windows per epoch placed within +-35%% scale / +-10 px with part targets only (no class)")
    ap.add_argument("--feet-order", choices=("anatomical", "image"), default="anatomical",
                    help="image: the left-foot target is the foot on the image's left (unambiguous from behind)")
    ap.add_argument("--init", type=Path, default=None,
                    help="fine-tune this exported ONNX model (read back fused, pedlog.training.model.PedNet.from_onnx) "
                         "instead of starting from random weights; --width is then the model's")
    ap.add_argument("--camvid-pos", type=int, default=0,
                    help="windows per epoch on CamVid's training-sequence pedestrians (parts from their masks)")
    ap.add_argument("--paste-pos", type=int, default=0,
                    help="windows per epoch of Market people pasted into CamVid frames where the ground puts them")
    ap.add_argument("--object-neg", type=int, default=0,
                    help="negative windows per epoch on CamVid's poles, sign posts and trees at pedestrian sizes")
    ap.add_argument("--object-standing", type=float, default=0.0,
                    help="the share of --object-neg windows whose person box stands on the foot of a post on the road "
                         "or pavement, 1-2.4 times its height (a bollard read as legs and body: "
                         "pedlog.datasets.driving.object_windows)")
    ap.add_argument("--hard-repeat", type=int, default=1,
                    help="a verifier's proposals that --init already scores >= 0.5 (its false positives) appear this "
                         "many times per epoch")
    ap.add_argument("--no-calibrate-parts", action="store_true",
                    help="skip the head and feet calibration at the end (run pedlog.training.calibrate_parts later)")
    ap.add_argument("--distill", type=Path, default=None,
                    help="train a student of this exported model (a verifier, an ensemble, or a first stage): its "
                         "scores and parts on the same augmented windows are targets beside the labels "
                         "(pedlog.training.distill)")
    ap.add_argument("--distill-weight", type=float, default=0.5,
                    help="the teacher's share of the classification loss (the labels' is 1 minus it)")
    ap.add_argument("--distill-temperature", type=float, default=2.0,
                    help="both scores are divided by this before the teacher's is matched")
    ap.add_argument("--context", type=int, default=0,
                    help="a verifier that sees this many px of the scene around the first stage's window on every "
                         "side (the same person size; pedlog.datasets.window.Geometry)")
    ap.add_argument("--seed", type=int, default=1501)
    args = ap.parse_args(argv)
    if args.context < 0 or (args.context and args.proposals is None):
        ap.error("--context must be >= 0 and is for a verifier (--proposals): a first stage slides its own window")
    if args.context and args.hard_every > 0:
        ap.error("--context needs --hard-every 0: self-mining cuts the first stage's window")
    return args


@dataclass
class TrainingData:
    """The training split's sources, the fixed validation windows and the first pool of hard negatives."""

    market: list[PartCrop]
    inria: list[np.ndarray]
    negatives: list[NegativeFrame]
    val: WindowSet
    hard: np.ndarray  # (n, 72, 40, 3) uint8: a verifier's first-stage proposals; empty for a first stage
    driving: list[driving.DrivingFrame] = field(default_factory=list)  # CamVid training-sequence frames
    people: list[driving.DrivingPerson] = field(default_factory=list)  # their single, whole pedestrians
    height_row: tuple[float, float] = (0.0, 0.0)  # person height against feet row on those frames


def build_data(args: argparse.Namespace, t0: float) -> TrainingData:
    """Load the training and validation splits, draw the validation windows and, for a verifier, mine the proposals."""
    order = args.feet_order
    market = loaders.load_market(args.data, "train", feet_order=order)
    inria = loaders.load_inria(args.data, "train")
    negs = loaders.load_negatives(args.data, "train")
    vm, vi = loaders.load_market(args.data, "val", feet_order=order), loaders.load_inria(args.data, "val")
    vn = loaders.load_negatives(args.data, "val")
    print(f"train: {len(market)} market, {len(inria)} inria, {len(negs)} negative frames; "
          f"val: {len(vm)}, {len(vi)}, {len(vn)} ({time.time() - t0:.0f}s)", flush=True)
    geo = Geometry(args.context)
    val = validation_windows(vm, vi, vn, args.proposals, args.proposal_threshold, args.threads, geo)
    hard = np.zeros((0, geo.win_h, geo.win_w, 3), np.uint8)
    if args.proposals is not None:
        scales = tuple(args.proposal_scales)
        cache = args.out.with_suffix(".proposals.npy")
        if cache.exists():  # a restarted run of the same recipe: the first stage's proposals do not change
            hard = np.load(cache)
        else:
            hard = _mine_training_proposals(args, negs[:: args.proposal_every], scales)
            cache.parent.mkdir(parents=True, exist_ok=True)
            np.save(cache, hard)
        print(f"first-stage proposals on negative frames: {len(hard)} train ({time.time() - t0:.0f}s)", flush=True)
        if args.init is not None and args.hard_repeat > 1:
            hard = _repeat_false_positives(args.init, hard, args.hard_repeat)
    data = TrainingData(market, inria, negs, val, hard)
    if args.camvid_pos or args.paste_pos or args.object_neg:
        data.driving = driving.load_frames(args.data, driving.TRAIN_SEQUENCES)
        data.people = driving.load_people(data.driving)
        data.height_row = driving.fit_height_row(data.people)
        print(f"CamVid training frames: {len(data.driving)}, {len(data.people)} single pedestrians; height = "
              f"{data.height_row[0]:.3f} x (feet row - {data.height_row[1]:.1f}) ({time.time() - t0:.0f}s)", flush=True)
    return data


def _mine_training_proposals(args: argparse.Namespace, negs: list[NegativeFrame], scales: tuple[float, ...]) -> np.ndarray:
    """Return the first stage's proposals on the training negative frames, at every scale or dealt in K sets."""
    k = max(1, args.proposal_scale_sets)
    geo = Geometry(args.context)
    if k == 1:
        return mine_proposals(args.proposals, negs, args.proposal_threshold, scales, args.hard_max, args.threads, geo)
    # Mining every frame at all 14 scales was on course for about 70 min on two cores (stopped after 14). Frame i at
    # set i mod K sees each structure at K times fewer sizes, and the frames together still cover every size. Sets are
    # mined in turn, so the pool's order (and the epochs drawn from it) is the same whatever K processes mined it.
    ordered = sorted(scales)
    pools = [
        mine_proposals(args.proposals, negs[j::k], args.proposal_threshold, tuple(ordered[j::k]), args.hard_max,
                       args.threads, geo)
        for j in range(k)
    ]
    return cap_pool(np.concatenate(pools), args.hard_max)


def _repeat_false_positives(model: Path, hard: np.ndarray, times: int) -> np.ndarray:
    """Repeat the proposals that `model` (the network being fine-tuned) scores >= 0.5: the cascade's false positives."""
    net, _ = PedNet.from_onnx(model)
    score, _ = predict(net, hard)
    fp = hard[score >= 0.5]
    print(f"  {len(fp)} of {len(hard)} proposals score >= 0.5 with {model.name}: repeated {times}x", flush=True)
    return np.concatenate([hard, *([fp] * (times - 1))]) if len(fp) else hard


@dataclass
class Optimisation:
    """The network, its optimiser and schedule; `step` counts batches over all epochs (the schedule's clock)."""

    net: PedNet
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.OneCycleLR
    reg_weight: float
    teacher: Teacher | None = None
    step: int = 0


def start_optimisation(args: argparse.Namespace, pool: int) -> Optimisation:
    """Build the network, AdamW and a one-cycle schedule sized for --epochs epochs of windows plus `pool` hard ones."""
    if args.init is not None:
        net, _ = PedNet.from_onnx(args.init)
        args.width = net.trunk[0][0].out_channels / ARCHS[net.arch][0][2]
        args.arch = net.arch
    else:
        geo = Geometry(args.context)
        net = PedNet(width=args.width, arch=args.arch, window=(geo.win_h, geo.win_w))
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=1e-4)
    extra = args.camvid_pos + args.paste_pos + args.object_neg
    steps_per_epoch = (args.market + args.inria + args.neg + pool + args.reg_only + extra) // args.batch
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=args.epochs * steps_per_epoch + 10)
    teacher = Teacher(args.distill, args.threads) if args.distill is not None else None
    return Optimisation(net, opt, sched, 0.0 if args.no_parts else args.reg_weight, teacher)


def epoch_windows(args: argparse.Namespace, d: TrainingData, hard: np.ndarray, rng: np.random.Generator) -> WindowSet:
    """Draw one epoch's fresh windows: positives, negatives, the hard pool and any regression-only ones, some blurred."""
    geo = Geometry(args.context)
    ws = make_windows(
        d.market, d.inria, d.negatives, args.market, args.inria, args.neg, rng, hard=hard, n_misaligned=args.misaligned,
        geo=geo,
    )
    if args.reg_only > 0:
        extra = regression_windows(d.market, d.negatives, args.reg_only, rng, geo=geo)
        flip(extra, rng.random(len(extra.y)) < 0.5)
        ws = WindowSet.concat([ws, extra])
    parts: list[WindowSet] = [ws]
    jit = Jitter()
    if args.camvid_pos > 0 and d.people:
        x, p = driving.person_windows(d.driving, d.people, args.camvid_pos, rng, jit, geo)
        parts.append(WindowSet(x, np.ones(len(x), np.int64), p, np.ones(len(x), bool)))
    if args.paste_pos > 0 and d.driving:
        x, p = driving.pasted_windows(d.driving, d.market, args.paste_pos, rng, jit, d.height_row, geo)
        pasted = WindowSet(x, np.ones(len(x), np.int64), p, np.ones(len(x), bool))
        flip(pasted, rng.random(len(x)) < 0.5)
        parts.append(pasted)
    if args.object_neg > 0 and d.driving:
        parts.append(WindowSet.negatives(driving.object_windows(d.driving, args.object_neg, rng, geo, args.object_standing)))
    ws = WindowSet.concat(parts) if len(parts) > 1 else ws
    blur_some(ws, rng)
    return ws


def train_epoch(
    o: Optimisation, ws: WindowSet, args: argparse.Namespace, rng: np.random.Generator, g: torch.Generator
) -> dict[str, float]:
    """Run one shuffled pass of batches over the epoch's windows; return the mean classification and part losses."""
    o.net.train()
    perm = rng.permutation(len(ws.y))
    tot = {"cls": 0.0, "reg": 0.0, "n": 0}
    for i in range(0, len(perm) - args.batch + 1, args.batch):
        if o.step >= o.sched.total_steps - 1:
            break
        idx = perm[i : i + args.batch]
        x = photometric(to_tensor(ws.x[idx]), g)
        if args.hue > 0:
            x = rotate_hue(x, g, args.hue)
        y = torch.from_numpy(ws.y[idx])
        logits, reg = o.net(x)
        labelled = y != IGNORE
        # Regression-only windows (--reg-only) carry no class: the classification loss skips them.
        loss_cls = F.cross_entropy(logits[:, :, 0, 0], y) if bool(labelled.any()) else torch.zeros(())
        has = torch.from_numpy(ws.has_parts[idx])
        window = (ws.x.shape[1], ws.x.shape[2])
        target = norm_parts(ws.parts[idx][has.numpy()], window)
        loss_reg = F.mse_loss(reg[has, :, 0, 0], target) if has.any() else torch.zeros(())
        if o.teacher is not None:
            t = o.teacher(x, context=args.context)
            a = args.distill_weight
            loss_cls = (1 - a) * loss_cls + a * soft_score_loss(logits[:, :, 0, 0], t.logit, args.distill_temperature)
            loss_reg = loss_reg + soft_parts_loss(reg[:, :, 0, 0], t, has)
        loss = loss_cls + o.reg_weight * loss_reg
        o.opt.zero_grad()
        loss.backward()
        o.opt.step()
        o.sched.step()
        o.step += 1
        tot["cls"] += loss_cls.item()
        tot["reg"] += loss_reg.item()
        tot["n"] += 1
    return {"loss_cls": tot["cls"] / max(tot["n"], 1), "loss_reg": tot["reg"] / max(tot["n"], 1)}


def validate(net: PedNet, val: WindowSet) -> dict[str, float]:
    """Return the validation miss rates at 1e-3 and 1e-2 false positives per window, and the mean part error (px)."""
    sv, pv = predict(net, val.x)
    mr3, _ = miss_rate_at_fppw(sv, val.y, 1e-3)
    mr2, _ = miss_rate_at_fppw(sv, val.y, 1e-2)
    perr = np.abs(pv[val.has_parts] - val.parts[val.has_parts]).reshape(-1, 3, 2)
    perr_px = float(np.mean(np.hypot(perr[..., 0], perr[..., 1])))
    return {"val_miss_at_1e-3": mr3, "val_miss_at_1e-2": mr2, "val_part_err_px": perr_px}


def save_checkpoint(net: PedNet, args: argparse.Namespace, history: list[dict[str, float]]) -> None:
    """Write the weights, width, history and options beside --out, as OUT.pt (what `export` re-exports) and OUT.eN.pt."""
    ckpt = args.out.with_suffix(".pt")
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    options = {k: str(v) for k, v in vars(args).items()}
    state = {
        "state": net.state_dict(), "width": args.width, "arch": args.arch, "fused": net.fused, "history": history,
        "args": options,
    }
    torch.save(state, ckpt)
    # Each epoch's weights too (OUT.eN.pt), so that the epoch can be chosen on validation frames afterwards.
    torch.save(state, ckpt.with_suffix(f".e{len(history) - 1}.pt"))


def train(
    args: argparse.Namespace, d: TrainingData, rng: np.random.Generator, g: torch.Generator
) -> tuple[PedNet, list[dict[str, float]]]:
    """Train for --epochs, mining hard negatives every --hard-every epochs; report and checkpoint after each epoch."""
    hard = d.hard
    # The one-cycle schedule must end with the last batch. Self-mining fills its pool towards --hard-max; a verifier's
    # pool of proposals is fixed (and counted as it is).
    o = start_optimisation(args, len(hard) if args.proposals is not None else args.hard_max)
    history: list[dict[str, float]] = []
    for epoch in range(args.epochs):
        te = time.time()
        if args.hard_every > 0 and epoch > 0 and epoch % args.hard_every == 0:
            new = mine_hard(o.net, d.negatives, rng, limit=args.hard_max // 2)
            hard = np.concatenate([hard, new])[-args.hard_max :]
            print(f"  mined {len(new)} hard negatives, pool {len(hard)}", flush=True)
        ws = epoch_windows(args, d, hard, rng)
        tgen = time.time() - te
        losses = train_epoch(o, ws, args, rng, g)
        rec = {"epoch": epoch, **losses, **validate(o.net, d.val), "gen_s": tgen, "epoch_s": time.time() - te}
        history.append(rec)
        print(json.dumps(rec), flush=True)
        save_checkpoint(o.net, args, history)
    return o.net, history


def calibrate_scores(net: PedNet, val: WindowSet) -> tuple[float, float]:
    """Return the score temperature fitted on the validation windows and the operating threshold it gives."""
    net.eval()
    val_logits = predict_logits(net, val.x)
    temperature = fit_temperature(val_logits, val.y)
    print(f"score temperature fitted on the validation windows: {temperature:.3f}", flush=True)
    return temperature, operating_threshold(val_logits, val.y, temperature)


def export(
    args: argparse.Namespace, net: PedNet, history: list[dict[str, float]], temperature: float, operating: float,
    t0: float,
) -> None:
    """Write the ONNX model to --out with its metadata (a verifier's role and proposal threshold included)."""
    export_onnx(
        net, args.out, parts=not args.no_parts, history=history, args=vars(args), temperature=temperature,
        feet_order=args.feet_order, verifier_threshold=args.proposal_threshold if args.proposals is not None else None,
        operating=operating, geo=Geometry(args.context),
    )
    print(f"exported {args.out} after {time.time() - t0:.0f}s", flush=True)


def calibrate_exported_parts(args: argparse.Namespace) -> None:
    """Fit the head and feet calibration of the exported detector, record it in --out and print the report."""
    # The calibration belongs to the whole detector (a verifier's: with its first stage), fitted on CamVid's
    # training-sequence pedestrians and recorded in the exported file (pedlog.training.calibrate_parts).
    if args.out.suffix != ".onnx" or args.no_calibrate_parts:
        return
    first, second = (args.proposals, args.out) if args.proposals is not None else (args.out, None)
    for line in calibrate(args.data, first, second, write=True):
        print(line, flush=True)


def main(argv: list[str] | None = None) -> None:
    """Train, validate, export."""
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    g = torch.Generator().manual_seed(args.seed)
    t0 = time.time()
    d = build_data(args, t0)
    net, history = train(args, d, rng, g)
    temperature, operating = calibrate_scores(net, d.val)
    export(args, net, history, temperature, operating, t0)
    calibrate_exported_parts(args)


if __name__ == "__main__":
    main()
