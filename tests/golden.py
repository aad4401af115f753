"""Fingerprints of pedlog outputs, to hold the output unchanged across refactors (tests/test_golden_outputs.py).

A fingerprint keeps what a refactor must not change:
- every input record as copied: each channel's messages (topic, schema, times, sha256 of the bytes), attachments and
  metadata records, exactly;
- pedlog's own channels: message counts and times exactly, and the decoded PedestrianArray messages with their numbers
  rounded to 1e-3 (onnxruntime's float results may differ in the last bits between CPUs; a real change moves them far more);
- the `pedlog` metadata record but for the version and command line.

The inputs are written here with the real writer libraries from the bundled sample's JPEGs, read with mcap's own reader,
so building them does not depend on the code under test.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.reader import make_reader

PEDLOG_SUFFIXES = ("/pedlog/pedestrians", "/pedlog/annotations", "/pedlog/ranges")
EVENTS_TOPIC = "/pedlog/events"
VOLATILE_METADATA = ("pedlog_version", "command_line")


def sample_jpegs(sample: Path, n: int) -> list[np.ndarray]:
    """Return the first n frames of the bundled sample log as RGB arrays, decoded with mcap_ros2 and OpenCV."""
    from mcap_ros2.decoder import DecoderFactory

    out: list[np.ndarray] = []
    with open(sample, "rb") as f:
        for _schema, _channel, _message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/camera/image_raw/compressed"]
        ):
            bgr = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR)
            out.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            if len(out) == n:
                break
    return out


def _round(obj: Any) -> Any:
    if isinstance(obj, float):
        return round(obj, 3)
    if isinstance(obj, dict):
        return {k: _round(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_round(v) for v in obj]
    return obj


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def fingerprint(path: Path) -> dict[str, Any]:
    """Return the fingerprint of one MCAP file (see the module docstring)."""
    channels: dict[str, dict[str, Any]] = {}
    pedestrians: dict[str, list[Any]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            own = channel.topic.endswith(PEDLOG_SUFFIXES) or channel.topic == EVENTS_TOPIC
            entry = channels.setdefault(channel.topic, {
                "schema": schema.name if schema else "", "encoding": channel.message_encoding, "count": 0,
                "times": hashlib.sha256(), "data": hashlib.sha256(),
            })
            entry["count"] += 1
            entry["times"].update(f"{message.log_time},{message.publish_time};".encode())
            if not own:
                entry["data"].update(_sha(message.data).encode())
            if channel.topic.endswith("/pedlog/pedestrians"):
                pedestrians.setdefault(channel.topic, []).append(_round(json.loads(message.data)))
        attachments = sorted((a.name, a.media_type, a.log_time, _sha(a.data)) for a in reader.iter_attachments())
        metadata = []
        for m in reader.iter_metadata():
            values = dict(m.metadata)
            if m.name == "pedlog":
                for key in VOLATILE_METADATA:
                    values.pop(key, None)
                values = {k: json.dumps(_round(json.loads(v))) if k in ("cameras", "events") else v for k, v in values.items()}
            metadata.append([m.name, values])
    for topic, entry in channels.items():
        own = topic.endswith(PEDLOG_SUFFIXES) or topic == EVENTS_TOPIC  # held by count, times and pedestrians instead
        entry["times"] = entry["times"].hexdigest()
        entry["data"] = None if own else entry["data"].hexdigest()
    return {
        "channels": dict(sorted(channels.items())),
        "attachments": [list(a) for a in attachments],
        "metadata": sorted(metadata),
        "pedestrians": pedestrians,
    }


# The sample's camera: 768x576, 6 m up, pitched 35 degrees down (pedlog/sample/build.py), as its /tf_static says.
SAMPLE_INTRINSICS = (768, 576, 640.0, 640.0, 384.0, 288.0)


def build_cases(folder: Path, sample: Path, writers: dict[str, Any], camera_model: type, transform: type) -> dict[str, Path]:
    """Write the golden inputs into folder and return {case name: input log}; the bundled sample is one of them.

    `writers` maps "ros1", "foxglove_protobuf" and "foxglove_json" to pedlog's test writers (their module moved in the
    layout change: the caller passes them); the frames are the sample's own people, so each case has detections.
    """
    import math

    frames = sample_jpegs(sample, 6)
    w, h, fx, fy, cx, cy = SAMPLE_INTRINSICS
    cam = camera_model(w, h, fx, fy, cx, cy, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0), "cam_optical")
    pitch = math.radians(35.0)
    # base_footprint -> optical frame for a camera pitched down: the level optical rotation, then a pitch about x.
    level = np.array([-0.5, 0.5, -0.5, 0.5])  # x, y, z, w
    p = np.array([math.sin(pitch / 2), 0.0, 0.0, math.cos(pitch / 2)])

    def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ax, ay, az, aw = a
        bx, by, bz, bw = b
        return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                         aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])

    q = tuple(float(v) for v in qmul(level, p))
    tf = transform("base_footprint", "cam_optical", (0.0, 0.0, 6.0), q, static=True)
    cases = {"sample": sample}
    folder.mkdir(parents=True, exist_ok=True)
    cases["ros1_jpeg"] = folder / "ros1_jpeg.mcap"
    writers["ros1"](cases["ros1_jpeg"], frames, cam, encoding="jpeg", tf_static=tf, extra_channels=True,
                    attachments=[("notes.txt", "text/plain", b"golden")], metadata={"drive": {"id": "g1"}})
    cases["foxglove_protobuf_raw"] = folder / "foxglove_protobuf_raw.mcap"
    writers["foxglove_protobuf"](cases["foxglove_protobuf_raw"], frames[:4], cam, encoding="rgb8", tf_static=tf)
    cases["foxglove_json_png"] = folder / "foxglove_json_png.mcap"
    writers["foxglove_json"](cases["foxglove_json_png"], frames[:3], cam, encoding="png", tf_static=tf,
                             compression="lz4")
    return cases


# Options per case beyond the defaults: the sample runs as shipped; one case rewrites message by message.
CASE_OPTIONS: dict[str, dict[str, Any]] = {
    "sample": {},
    "ros1_jpeg": {},
    "foxglove_protobuf_raw": {"compression": "zstd"},
    "foxglove_json_png": {"time_source": "header"},
}


GOLDEN = Path(__file__).with_name("data") / "golden_outputs.json"


def input_sha(path: Path) -> str:
    """Return the sha256 of a whole input file."""
    return _sha(Path(path).read_bytes())


def write_golden() -> None:
    """Regenerate tests/data/golden_outputs.json from the code as it is (only when a change is meant to alter outputs)."""
    import tempfile

    from pedlog.pipeline import RunConfig, run
    from pedlog.sample import SAMPLE_LOG
    from pedlog.testing.logwriters import write_foxglove_json, write_foxglove_protobuf, write_ros1
    from pedlog.types import CameraModel, Transform

    writers = {"ros1": write_ros1, "foxglove_protobuf": write_foxglove_protobuf, "foxglove_json": write_foxglove_json}
    with tempfile.TemporaryDirectory() as tmp:
        cases = build_cases(Path(tmp) / "in", Path(SAMPLE_LOG), writers, CameraModel, Transform)
        out: dict[str, Any] = {}
        for name, log in cases.items():
            o = Path(tmp) / f"{name}.out.mcap"
            run(RunConfig(input=log, output=o, command_line="golden", **CASE_OPTIONS[name]))
            out[name] = {"input": input_sha(log), "output": fingerprint(o)}
    GOLDEN.write_text(json.dumps(out, sort_keys=True, separators=(",", ":")) + "\n")


if __name__ == "__main__":
    import sys

    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/golden.py --write")
    write_golden()
