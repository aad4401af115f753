"""What the subcommands share: the parser that raises UsageError, and the per-log options of `run` and `batch`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from pedlog.cmdline import add_verifier_options, positive_float, probability, verifier_choice
from pedlog.errors import UsageError


class Parser(argparse.ArgumentParser):
    """argparse that raises UsageError instead of exiting, so every error takes the same one-line path."""

    def error(self, message: str) -> None:  # type: ignore[override]
        """Raise the usage error as a UsageError that names --help."""
        msg = f"{self.prog}: {message} (see {self.prog} --help)"
        raise UsageError(msg)


def add_run_options(p: argparse.ArgumentParser) -> None:
    """Add the per-log options (camera, detector, events, output, rerun) that `run` and `batch` share."""
    g = p.add_argument_group("camera")
    g.add_argument("--topics", nargs="+", metavar="T", help="camera topics to process (default: every camera channel)")
    g.add_argument("--camera-height", type=positive_float, metavar="M", help="camera height above the ground (m)")
    g.add_argument("--camera-pitch", type=float, metavar="DEG", help="camera pitch, positive looking down (degrees)")
    g.add_argument("--camera-roll", type=float, metavar="DEG", help="camera roll (degrees)")
    g.add_argument("--camera-file", type=Path, metavar="JSON", help="intrinsics and mounting (see README)")
    for k in ("fx", "fy", "cx", "cy"):
        g.add_argument(f"--{k}", type=float, help="intrinsics in pixels (all four together), overriding the log's")
    g.add_argument("--ground-frame", default="base_footprint", help="tf frame of the ground under the vehicle")
    g.add_argument("--time-source", choices=("log", "publish", "header"), default="log",
                   help="which timestamp orders and labels the output (default: log)")
    d = p.add_argument_group("detector")
    d.add_argument("--detector-threshold", type=probability, default=None, metavar="P",
                   help="final pedestrian score a detection needs (default: the model's validated operating point, "
                        "recorded in its metadata; see pedlog/models/MODEL_CARD.md)")
    d.add_argument("--model", type=Path, help="an ONNX model following pedlog's model contract (default: shipped)")
    add_verifier_options(d)
    d.add_argument("--min-height", type=positive_float, default=50.0, metavar="PX",
                   help="smallest pedestrian height searched for (px)")
    d.add_argument("--max-frames", type=int, metavar="N",
                   help="process at most N frames per camera (all messages are still copied)")
    e = p.add_argument_group("events")
    e.add_argument("--range-event", type=positive_float, default=10.0, metavar="M",
                   help="mark pedestrians closer than M metres")
    e.add_argument("--ttc-event", type=positive_float, default=2.0, metavar="S",
                   help="mark time to collision below S seconds")
    o = p.add_argument_group("output")
    o.add_argument("--force", action="store_true", help="overwrite an existing output")
    o.add_argument("--chunk-size", type=int, default=4 * 1024 * 1024, metavar="BYTES")
    o.add_argument("--compression", choices=("auto", "none", "lz4", "zstd"), default="auto",
                   help="chunk compression (auto: an indexed input's chunks are copied as they are and pedlog's own "
                        "channels get lz4; an unindexed input is rewritten, none for JPEG/PNG logs and lz4 for raw "
                        "images; none/lz4/zstd rewrite every chunk)")
    r = p.add_argument_group("rerun")
    r.add_argument("--rerun-save", type=Path, metavar="PATH.rrd", help="save a rerun recording")
    r.add_argument("--rerun-spawn", action="store_true", help="spawn a rerun viewer")
    r.add_argument("--rerun-connect", metavar="URL",
                   help="stream to a running viewer (e.g. rerun+http://127.0.0.1:9876/proxy)")
    r.add_argument("--rerun-web", action="store_true", help="serve the web viewer")
    r.add_argument("--rerun-web-host", default="127.0.0.1", help="address the web viewer binds to (default localhost)")
    r.add_argument("--rerun-thin", type=int, default=1, metavar="N", help="send every Nth image to rerun (long logs)")
    r.add_argument("--rerun-in-process", action="store_true",
                   help="run rerun in pedlog's own process (default: a child process beside the pipeline)")


def per_log_config(args: argparse.Namespace) -> dict[str, Any]:
    """Return the RunConfig fields that the run options give for every log alike (not input, output or the viewer)."""
    return {
        "force": args.force,
        "topics": args.topics,
        "camera_height": args.camera_height,
        "camera_pitch_deg": args.camera_pitch,
        "camera_roll_deg": args.camera_roll,
        "camera_file": args.camera_file,
        "fx": args.fx,
        "fy": args.fy,
        "cx": args.cx,
        "cy": args.cy,
        "ground_frame": args.ground_frame,
        "detector_threshold": args.detector_threshold,
        "model": args.model,
        "verifier": verifier_choice(args),
        "min_height_px": args.min_height,
        "max_frames": args.max_frames,
        "time_source": args.time_source,
        "chunk_size": args.chunk_size,
        "compression": args.compression,
        "range_event_m": args.range_event,
        "ttc_event_s": args.ttc_event,
        "rerun_connect": args.rerun_connect,
        "rerun_web_host": args.rerun_web_host,
        "rerun_thin": args.rerun_thin,
    }
