"""What the subcommands share: the parser that raises UsageError, and the per-log options of `run` and `batch`."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from pedlog.cmdline import add_verifier_options, number_type, positive_int, probability, verifier_choice
from pedlog.errors import UsageError
from pedlog.io.limits import MAX_OUTPUT_CHUNK_BYTES

# The numeric options' types: argparse names the option in its one-line error ("argument --max-frames: expected a
# whole number of at least 1, got -5"), exit 2. Each refuses what no run can use, nan and inf included (float()
# reads both, and a comparison with nan is always false, so every check is written to fail for it).
positive_number = number_type(float, lambda v: 0 < v < math.inf, "a positive number")
finite_number = number_type(float, math.isfinite, "a finite number")
# As pedlog.perception.mounting checks the flags (abs(angle) < 90), but as a usage error before anything is read.
# --start / --end: seconds from the log's first message (RunConfig checks end > start).
seconds = number_type(float, lambda v: 0 <= v < math.inf, "a number of seconds of at least 0")
mounting_angle = number_type(float, lambda v: -90 < v < 90, "an angle in degrees between -90 and 90")
# The network sees a person 52 px tall; searching for smaller ones upscales every frame by 52 / --min-height, so a
# few pixels would ask for frames of hundreds of megapixels. 16 px (3.25x) is the smallest pedlog will try.
MIN_HEIGHT_PX = 16
min_height = number_type(float, lambda v: MIN_HEIGHT_PX <= v < math.inf, f"a height of at least {MIN_HEIGHT_PX} px")
# A chunk is held in memory (with its compressed copy) until it is written: at most 32 MiB
# (pedlog.io.limits.MAX_OUTPUT_CHUNK_BYTES, within what pedlog's reader accepts).
CHUNK_BYTES = (1024, MAX_OUTPUT_CHUNK_BYTES)
chunk_bytes = number_type(
    int, lambda v: CHUNK_BYTES[0] <= v <= CHUNK_BYTES[1], f"a size in bytes from {CHUNK_BYTES[0]} to {CHUNK_BYTES[1]}"
)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's help with each option's default shown; descriptions wrapped, the examples kept as written."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        """Return the option's help with "(default: X)" added, unless it has no default to show or says it itself."""
        text = action.help or ""
        # None and False are "not given" (store_true flags, options the run fills in from the log): nothing to show.
        if action.default is None or action.default is False or "default" in text:
            return text
        return super()._get_help_string(action)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        """Wrap each paragraph of a description, but keep a paragraph of indented lines (examples) as it is."""
        wrap = super()._fill_text
        filled = []
        for para in text.split("\n\n"):
            lines = para.splitlines()
            raw = any(line.startswith(" ") for line in lines)
            filled.append("\n".join(indent + line for line in lines) if raw else wrap(para, width, indent))
        return "\n\n".join(filled)


class Parser(argparse.ArgumentParser):
    """argparse that raises UsageError instead of exiting, so every error takes the same one-line path."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        """Raise the usage error as a UsageError that names --help (the CLI prints it after its own "pedlog:")."""
        msg = f"{message} (see {self.prog} --help)"
        raise UsageError(msg)


def examples(*lines: str) -> str:
    """Return a help epilog listing example command lines."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


# The events' defaults, as RunConfig's (tests/test_cli_help.py holds them equal); --help says them.
RANGE_EVENT_M = 10.0
TTC_EVENT_S = 2.0

# The option groups of `run` and `batch`, in the order --help shows them; each subcommand adds its own options to them.
GROUPS = {
    "input": "input",
    "detection": "detection",
    "mounting": "geometry and mounting",
    "events": "tracking and events",
    "outputs": "outputs",
    "rerun": "rerun",
    "performance": "performance",
}
GROUP_DESCRIPTIONS = {
    "mounting": "Intrinsics come from the log's CameraInfo / CameraCalibration unless --fx/--fy/--cx/--cy or "
                "--camera-file give them; the mounting from --camera-height/--camera-pitch/--camera-roll, a "
                "--camera-file, or /tf_static from --ground-frame to the camera's frame.",
    "events": "Tracks are kept per camera and their range smoothed with a Kalman filter. Events are on by default: "
              f"a pedestrian closer than --range-event ({RANGE_EVENT_M:g} m) or with a time to collision under "
              f"--ttc-event ({TTC_EVENT_S:g} s) is an event, written to /pedlog/events and listed in the run's "
              "summary (list them later with `pedlog events OUT.mcap`).",
}


def run_option_groups(p: argparse.ArgumentParser) -> dict[str, argparse._ArgumentGroup]:
    """Create the option groups of `run` / `batch` on p, in --help's order, and return them by key (GROUPS)."""
    return {key: p.add_argument_group(title, GROUP_DESCRIPTIONS.get(key)) for key, title in GROUPS.items()}


def add_run_options(groups: dict[str, argparse._ArgumentGroup], *, single_log: bool = True) -> None:
    """Add the per-log options (input, detection, mounting, events, outputs, rerun) that `run` and `batch` share.

    With single_log=False (batch) the rerun options that take one viewer or one .rrd are hidden from --help; they
    still parse, so that batch can refuse them with a line that says what to use instead.
    """
    g = groups["input"]
    g.add_argument("--topics", nargs="+", metavar="T", help="camera topics to process (default: every camera channel)")
    g.add_argument("--time-source", choices=("log", "publish", "header"), default="log",
                   help="which timestamp orders the frames and drives the tracker's clock")
    g.add_argument("--max-frames", type=positive_int, metavar="N",
                   help="process at most N frames per camera (all messages are still copied)")
    g.add_argument("--start", type=seconds, metavar="S",
                   help="process frames from S seconds after the log's first message (earlier ones are copied only)")
    g.add_argument("--end", type=seconds, metavar="S",
                   help="process frames before S seconds after the log's first message (later ones are copied only)")
    g.add_argument("--every", type=positive_int, default=1, metavar="N",
                   help="process every Nth frame of each camera (the others are copied, not annotated)")
    d = groups["detection"]
    d.add_argument("--detector-threshold", type=probability, default=None, metavar="P",
                   help="score a detection needs. Scores are calibrated probabilities: on validation driving frames, "
                        "detections scored about 0.8 were pedestrians about 80%% of the time. Raise it for fewer false "
                        "positives, lower it for more found (default: the model's operating point, the F1 optimum on "
                        "those frames, recorded in its metadata; see pedlog/models/MODEL_CARD.md)")
    d.add_argument("--model", type=Path, metavar="ONNX",
                   help="an ONNX model following pedlog's model contract (default: the shipped one)")
    add_verifier_options(d)
    d.add_argument("--min-height", type=min_height, default=50.0, metavar="PX",
                   help=f"smallest pedestrian height searched for, in pixels (at least {MIN_HEIGHT_PX})")
    d.add_argument("--full-pyramid", action="store_true",
                   help="score every pyramid level whole. By default every third level is, and the levels between "
                        "only around its likely windows: the same windows near people in 0.6-0.8 of the run time")
    g = groups["mounting"]
    g.add_argument("--camera-height", type=positive_number, metavar="M", help="camera height above the ground (m)")
    g.add_argument("--camera-pitch", type=mounting_angle, metavar="DEG", help="camera pitch, positive looking down (degrees)")
    g.add_argument("--camera-roll", type=mounting_angle, metavar="DEG", help="camera roll (degrees)")
    g.add_argument("--camera-file", type=Path, metavar="JSON", help="intrinsics and mounting (see README)")
    # Focal lengths > 0; the principal point may lie outside a cropped image.
    for k, what in (("fx", "focal length along x"), ("fy", "focal length along y"), ("cx", "principal point x"),
                    ("cy", "principal point y")):
        g.add_argument(f"--{k}", type=positive_number if k.startswith("f") else finite_number, metavar="PX",
                       help=f"{what} in pixels" + (" (--fx, --fy, --cx, --cy go together and override the log's "
                                                   "intrinsics)" if k == "cy" else ""))
    g.add_argument("--ground-frame", default="base_footprint", metavar="FRAME",
                   help="tf frame of the ground under the vehicle")
    e = groups["events"]
    e.add_argument("--range-event", type=positive_number, default=RANGE_EVENT_M, metavar="M",
                   help="mark pedestrians closer than M metres")
    e.add_argument("--ttc-event", type=positive_number, default=TTC_EVENT_S, metavar="S",
                   help="mark a time to collision below S seconds")
    o = groups["outputs"]
    o.add_argument("--force", action="store_true", help="overwrite an existing output")
    o.add_argument("--chunk-size", type=chunk_bytes, default=4 * 1024 * 1024, metavar="BYTES",
                   help=f"size of the output's chunks in bytes (default: 4 MiB; {CHUNK_BYTES[0]} to {CHUNK_BYTES[1]})")
    o.add_argument("--compression", choices=("auto", "none", "lz4", "zstd"), default="auto",
                   help="chunk compression (auto: an indexed input's chunks are copied as they are and pedlog's own "
                        "channels get lz4; an unindexed input is rewritten, none for JPEG/PNG logs and lz4 for raw "
                        "images; none/lz4/zstd rewrite every chunk)")
    r = groups["rerun"]
    one = (lambda text: text) if single_log else (lambda _text: argparse.SUPPRESS)
    r.add_argument("--rerun-save", type=Path, metavar="PATH.rrd", help=one("save a rerun recording"))
    r.add_argument("--rerun-spawn", action="store_true", help=one("spawn a rerun viewer"))
    r.add_argument("--rerun-connect", metavar="URL",
                   help="stream to a running viewer (e.g. rerun+http://127.0.0.1:9876/proxy)")
    r.add_argument("--rerun-web", action="store_true", help=one("serve the web viewer"))
    r.add_argument("--rerun-web-host", default="127.0.0.1", metavar="HOST",
                   help=one("address the web viewer binds to"))
    r.add_argument("--rerun-thin", type=positive_int, default=1, metavar="N",
                   help="send every Nth image to rerun (long logs); of a video channel, every packet and every Nth frame's boxes")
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
        "full_pyramid": args.full_pyramid,
        "max_frames": args.max_frames,
        "start_s": args.start,
        "end_s": args.end,
        "every": args.every,
        "time_source": args.time_source,
        "chunk_size": args.chunk_size,
        "compression": args.compression,
        "range_event_m": args.range_event,
        "ttc_event_s": args.ttc_event,
        "rerun_connect": args.rerun_connect,
        "rerun_web_host": args.rerun_web_host,
        "rerun_thin": args.rerun_thin,
    }
