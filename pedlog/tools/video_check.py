"""Is detection on decoded video as good as on the JPEG frames? An H.264 copy of a KITTI folder, scored both ways.

    python -m pedlog.tools.video_check --kitti DIR --out OUT [--crf 23] [--json]

Writes OUT/video.mcap (the folder's frames as one foxglove.CompressedVideo H.264 stream, by pedlog.testing.videologs,
calibrated from the first frame's P2), decodes it through pedlog's own stream (pedlog.pipeline.stream, the decoder
`pedlog run` uses), writes the decoded pictures losslessly as OUT/decoded/image_2/*.png beside the folder's labels
and calibration, and runs `python -m pedlog.evaluation.frames` on both folders: the same detectors, the same matching, the only
difference being what the frames went through. Frames whose size is odd are padded to even for the encoder; the
padding is cut off again before scoring, so that the comparison is about the codec alone.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from pedlog.io.source import LogSource
from pedlog.pipeline.clock import NoClock
from pedlog.pipeline.stream import CameraFrame, SkippedFrame, stream
from pedlog.testing.videologs import VIDEO_TOPIC, write_video_protobuf
from pedlog.types import CameraModel


def _images(kitti: Path) -> list[Path]:
    """Return the folder's labelled images, in the order pedlog.evaluation.frames reads them (by label name)."""
    out = []
    for label in sorted((kitti / "label_2").glob("*.txt")):
        found = [p for p in (kitti / "image_2" / f"{label.stem}{ext}" for ext in (".png", ".jpg")) if p.exists()]
        if not found:
            msg = f"{kitti / 'image_2'}: no image for label {label.name}"
            raise SystemExit(msg)
        out.append(found[0])
    return out


def _camera(calib: Path, width: int, height: int) -> CameraModel | None:
    """Return the intrinsics of a KITTI calib file's P2 (the colour camera), None without one."""
    if not calib.exists():
        return None
    for line in calib.read_text().splitlines():
        if line.startswith("P2:"):
            p = np.array([float(v) for v in line.split()[1:13]]).reshape(3, 4)
            return CameraModel(width, height, float(p[0, 0]), float(p[1, 1]), float(p[0, 2]), float(p[1, 2]))
    return None


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def decode_log(path: Path) -> tuple[list[CameraFrame], list[str]]:
    """Return the decoded frames of a log's video channel and the skip reasons, through pedlog's stream."""
    with LogSource(path) as src:
        (cam,) = [c for c in src.cameras() if c.topic == VIDEO_TOPIC]
        items = stream(src, {cam.channel_id: cam.kind}, chunks=False, max_frames=None, time_source="log", prefetch=0,
                       clock=NoClock())
        got = list(items)
    return [i for i in got if isinstance(i, CameraFrame)], [i.reason for i in got if isinstance(i, SkippedFrame)]


def main(argv: list[str] | None = None) -> int:
    """Write the H.264 copy, decode it, score both; print the two LAMRs and their difference per detector."""
    ap = argparse.ArgumentParser(prog="python -m pedlog.tools.video_check", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kitti", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--crf", type=int, default=23, help="x264's constant rate factor (23 is its default)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    images = _images(args.kitti)
    originals = [_rgb(p) for p in images]
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "video.mcap"
    h, w = originals[0].shape[:2]
    camera = _camera(args.kitti / "calib" / f"{images[0].stem}.txt", w, h)
    write_video_protobuf(log, originals, camera, crf=args.crf, fps=10.0)
    decoded, skipped = decode_log(log)
    if len(decoded) != len(originals) or skipped:
        print(f"decoded {len(decoded)} of {len(originals)} frames; skipped: {skipped}", file=sys.stderr)
        return 1
    root = args.out / "decoded"
    (root / "image_2").mkdir(parents=True, exist_ok=True)
    psnr = []
    for path, orig, item in zip(images, originals, decoded, strict=True):
        oh, ow = orig.shape[:2]
        img = item.frame.image[:oh, :ow]  # the encoder's padding off
        mse = float(np.mean((img.astype(np.float64) - orig) ** 2))
        psnr.append(10 * np.log10(255**2 / max(mse, 1e-9)))
        cv2.imwrite(str(root / "image_2" / f"{path.stem}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    for sub in ("label_2", "calib"):
        link = root / sub
        if not link.exists() and (args.kitti / sub).exists():
            os.symlink((args.kitti / sub).resolve(), link)
    ev, dv = evaluate(args.kitti), evaluate(root)
    video_bytes = log.stat().st_size
    jpeg_bytes = sum(p.stat().st_size for p in images)
    rows = [{"detector": a["detector"], "lamr_jpeg": round(a["lamr"], 4), "lamr_video": round(b["lamr"], 4),
             "difference": round(b["lamr"] - a["lamr"], 4)} for a, b in zip(ev, dv, strict=True)]
    report = {"frames": len(originals), "crf": args.crf, "psnr_db_mean": round(float(np.mean(psnr)), 2),
              "psnr_db_min": round(float(np.min(psnr)), 2), "video_log_bytes": video_bytes, "jpeg_bytes": jpeg_bytes,
              "rows": rows}
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"{len(originals)} frames, H.264 crf {args.crf}: {video_bytes} bytes (the JPEG files: {jpeg_bytes}); "
              f"PSNR {report['psnr_db_mean']} dB mean, {report['psnr_db_min']} dB lowest")
        for r in rows:
            print(f"  {r['detector']:<40} LAMR jpeg {r['lamr_jpeg']:.3f}  video {r['lamr_video']:.3f}  "
                  f"difference {r['difference']:+.3f}")
    return 0


def evaluate(kitti: Path) -> list[dict]:
    """Return `python -m pedlog.evaluation.frames --kitti DIR --json`'s rows, run as a user would run it."""
    cmd = [sys.executable, "-m", "pedlog.evaluation.frames", "--kitti", str(kitti), "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout)


if __name__ == "__main__":
    sys.exit(main())
