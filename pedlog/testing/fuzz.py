"""Fuzz pedlog's input side for a time budget: damaged MCAP logs, image payloads and calibrations.

    python -m pedlog.testing.fuzz --seconds 60 [--cases N] [--seed N] [--target all|logs|images|calibration] [--save DIR]

--cases stops after N cases, so that a run with a given --seed is the same on any machine.

The rule checked: whatever bytes come in, reading them (LogSource channels / cameras / messages / attachments /
metadata, then decode.frame_from / camera_from / transforms_from on every camera, calibration and tf message) either
works or raises a pedlog.errors.PedlogError subclass. Any other exception, or a result that breaks a contract, is a
bug; it is printed with a reproducer (the seed log, the mutation list and, with --save, the damaged file). The
contracts checked besides the exception rule:
- a frame is (H, W, 3) uint8, of the size a raw image message states;
- a raw image whose data length is not height * step is a DecodeError, never a frame;
- CameraModel.problem() refuses non-finite or non-positive focal lengths;
- a log cut short (truncation only) is read up to the cut with its damage reported: the messages read are the
  clean log's first messages, exactly as many as lie in whole records before the cut (recoverable_messages); a cut
  inside the magic bytes is refused with an InputError.

The generators here are shared with tests/test_fuzz.py, which drives them through hypothesis (with shrinking) in a
bounded number of examples; this driver draws them from random.Random instead, for longer local runs.
"""

from __future__ import annotations

import argparse
import base64
import functools
import hashlib
import io
import random
import struct
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.reader import breakup_chunk
from mcap.records import Chunk, Message

from pedlog.errors import DecodeError, InputError, PedlogError
from pedlog.io.decode import (
    MessageDecoder,
    camera_from,
    classify,
    frame_from,
    transforms_from,
)
from pedlog.io.pixels import RAW_ENCODINGS
from pedlog.io.source import LogSource
from pedlog.testing.logwriters import write_foxglove_json, write_foxglove_protobuf, write_ros1, write_ros2
from pedlog.types import CameraModel, Transform

MAGIC = b"\x89MCAP0\r\n"
_OP_CHUNK, _OP_CHUNK_INDEX, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL = 0x06, 0x08, 0x02, 0x03, 0x04
_OP_MESSAGE = 0x05

# Values a corrupted length or offset field takes: zero, off by one, the 32/63/64-bit edges, just over pedlog's 1 GiB
# record limit, and a few sizes relative to the file (filled in per case).
HUGE_VALUES = (0, 1, 7, 2**16 - 1, 2**31 - 1, 2**32 - 1, 2**32, 1 << 30, (1 << 30) + 1, 2**40, 2**63 - 1, 2**64 - 1)

# ---------------------------------------------------------------------------------------------------------------------
# Seed logs: small, real logs of every flavour pedlog reads, written by pedlog.testing.logwriters


W, H = 16, 12


def _pattern(i: int, h: int = H, w: int = W) -> np.ndarray:
    y, x = np.mgrid[:h, :w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), (x + y + 40 * i) % 256], -1).astype(np.uint8)


SEED_CAMERA = CameraModel(W, H, 13.0, 13.0, 7.5, 5.5, "plumb_bob", (-0.1, 0.01, 0.0, 0.0, 0.0), "cam_optical")
SEED_TF = Transform("base_footprint", "cam_optical", (1.0, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5))

# name -> (writer, encoding, chunk compression). "none" seeds keep their inner records visible to byte mutations.
SEED_SPECS: dict[str, tuple[Callable[..., int], str, str]] = {
    "ros2_rgb8": (write_ros2, "rgb8", "zstd"),
    "ros2_jpeg": (write_ros2, "jpeg", "none"),
    "ros2_rgb8_plain": (write_ros2, "rgb8", "none"),
    "ros1_bgr8": (write_ros1, "bgr8", "lz4"),
    "ros1_jpeg_plain": (write_ros1, "jpeg", "none"),
    "foxglove_protobuf_png": (write_foxglove_protobuf, "png", "none"),
    "foxglove_protobuf_mono8": (write_foxglove_protobuf, "mono8", "zstd"),
    "foxglove_json_rgb8": (write_foxglove_json, "rgb8", "none"),
    "foxglove_json_jpeg": (write_foxglove_json, "jpeg", "lz4"),
}


def write_seed(name: str, path: Path, frames: int = 3) -> Path:
    """Write the seed log `name` (see SEED_SPECS) to path and return it."""
    writer, encoding, compression = SEED_SPECS[name]
    writer(
        path, [_pattern(i) for i in range(frames)], SEED_CAMERA, encoding=encoding, tf_static=SEED_TF,
        extra_channels=True, attachments=[("notes.txt", "text/plain", b"seed")], metadata={"drive": {"id": "1"}},
        compression=compression,
    )
    return path


def build_seeds(folder: Path, names: Sequence[str] | None = None) -> dict[str, bytes]:
    """Write the seed logs into folder and return {name: bytes}."""
    out = {}
    for name in names or SEED_SPECS:
        out[name] = write_seed(name, folder / f"seed-{name}.mcap").read_bytes()
    return out


# ---------------------------------------------------------------------------------------------------------------------
# Where the length fields are: so that "overwrite a length with a huge value" hits lengths, not pixels


def records(data: bytes) -> list[tuple[int, int, int]]:
    """Return the top-level records as (opcode, start, end) as far as they parse; [] for a file without magic."""
    if data[:8] != MAGIC:
        return []
    out, p, n = [], 8, len(data)
    while p + 9 <= n:
        opcode, length = struct.unpack_from("<BQ", data, p)
        end = p + 9 + length
        if end > n:
            break
        out.append((opcode, p, end))
        if opcode == _OP_FOOTER:
            break
        p = end
    return out


def length_fields(data: bytes) -> list[tuple[int, int]]:
    """Return (offset, width in bytes) of the length, size and offset fields of a valid MCAP's records.

    Covers every record's length, a chunk's uncompressed size, compression-name length and records length, the
    records inside an uncompressed chunk, schema / channel string and map lengths, chunk index offsets, the footer.
    """
    out: list[tuple[int, int]] = []
    for opcode, start, end in records(data):
        out.append((start + 1, 8))
        body = start + 9
        if opcode == _OP_CHUNK and end - body >= 36:
            out += [(body + 16, 8), (body + 28, 4)]
            (clen,) = struct.unpack_from("<I", data, body + 28)
            comp = data[body + 32 : body + 32 + clen]
            p = body + 32 + clen
            if p + 8 <= end:
                out.append((p, 8))
                if comp == b"":
                    out += _inner_fields(data, p + 8, end)
        elif opcode in (_OP_SCHEMA, _OP_CHANNEL):
            out += _schema_channel_fields(data, opcode, body, end)
        elif opcode == _OP_CHUNK_INDEX and end - body >= 36:
            out += [(body + 16, 8), (body + 24, 8), (body + 32, 4)]
        elif opcode == _OP_FOOTER and end - body >= 16:
            out += [(body, 8), (body + 8, 8)]
    return out


def _inner_fields(data: bytes, p: int, end: int) -> list[tuple[int, int]]:
    out = []
    while p + 9 <= end:
        opcode, length = struct.unpack_from("<BQ", data, p)
        out.append((p + 1, 8))
        if opcode in (_OP_SCHEMA, _OP_CHANNEL):
            out += _schema_channel_fields(data, opcode, p + 9, min(end, p + 9 + length))
        p += 9 + length
    return out


def _schema_channel_fields(data: bytes, opcode: int, body: int, end: int) -> list[tuple[int, int]]:
    """Return the u32 string / bytes / map length fields of a schema or channel record."""
    out = []
    p = body + (2 if opcode == _OP_SCHEMA else 4)
    for _ in range(3):  # schema: name, encoding, data; channel: topic, message_encoding, metadata
        if p + 4 > end:
            break
        out.append((p, 4))
        (n,) = struct.unpack_from("<I", data, p)
        p += 4 + n
    return out


def recoverable_messages(data: bytes, cut: int) -> tuple[int, int]:
    """Return the least and the most messages of the valid MCAP `data` that a reader of data[:cut] must recover.

    The least: the messages of every chunk that ends before the cut, those of an uncompressed chunk whose own records
    end before it, and top-level message records that end before it. The most adds the messages of a compressed chunk
    that the cut goes through: how much of a cut-off lz4 or zstd stream still decompresses depends on the codec.
    """
    least = most = 0
    for opcode, start, end in records(data):
        if opcode == _OP_MESSAGE and end <= cut:
            least += 1
        elif opcode == _OP_CHUNK and start < cut:
            body = start + 9
            (clen,) = struct.unpack_from("<I", data, body + 28)
            chunk = Chunk.read(ReadDataStream(io.BytesIO(data[body:end])))
            if end <= cut:
                least += sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            elif chunk.compression:
                most += sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            else:
                p = body + 32 + clen + 8
                while p + 9 <= end:
                    inner, length = struct.unpack_from("<BQ", data, p)
                    p += 9 + length
                    least += inner == _OP_MESSAGE and p <= cut
    return least, least + most


# ---------------------------------------------------------------------------------------------------------------------
# Mutations: plain tuples, so that hypothesis can shrink them and a failure prints as a reproducer
#   ("flip", pos, mask)                xor one byte (pos taken modulo the size)
#   ("field", k, value)                overwrite the k-th length field of the seed (modulo their number)
#   ("word", pos, value)               overwrite 8 bytes anywhere with a little-endian u64
#   ("truncate", pos)                  cut the file at pos (modulo the size)
#   ("splice", a, n, dst)              copy n bytes from a over dst
#   ("record", action, i, j)           drop / duplicate / swap whole top-level records (chunks, indexes, ...)
#   ("graft", donor, i, j)             insert record i of another seed log before record j


Op = tuple


def apply(data: bytes, ops: Sequence[Op], fields: Sequence[tuple[int, int]], donors: Sequence[bytes] = ()) -> bytes:
    """Return data with the mutations applied in order."""
    buf = bytearray(data)
    for op in ops:
        kind = op[0]
        n = len(buf)
        if kind == "flip" and n:
            buf[op[1] % n] ^= (op[2] % 255) + 1
        elif kind == "field" and fields:
            off, width = fields[op[1] % len(fields)]
            if off + width <= n:
                buf[off : off + width] = (op[2] % (1 << (8 * width))).to_bytes(width, "little")
        elif kind == "word" and n >= 8:
            off = op[1] % (n - 7)
            buf[off : off + 8] = (op[2] % (1 << 64)).to_bytes(8, "little")
        elif kind == "truncate" and n:
            del buf[op[1] % n :]
        elif kind == "splice" and n:
            a, length, dst = op[1] % n, op[2] % 4096, op[3] % n
            piece = bytes(buf[a : a + length])
            buf[dst : dst + len(piece)] = piece
        elif kind == "record":
            buf = bytearray(_record_op(bytes(buf), op[1], op[2], op[3]))
        elif kind == "graft" and donors:
            buf = bytearray(_graft(bytes(buf), donors[op[1] % len(donors)], op[2], op[3]))
    return bytes(buf)


def _record_op(data: bytes, action: str, i: int, j: int) -> bytes:
    recs = [r for r in records(data) if r[0] != _OP_FOOTER and r[0] != 0x01]  # keep magic, header and footer
    if not recs:
        return data
    chunks = [r for r in recs if r[0] == _OP_CHUNK] or recs
    _, a0, a1 = chunks[i % len(chunks)]
    _, b0, b1 = chunks[j % len(chunks)]
    if action == "drop":
        return data[:a0] + data[a1:]
    if action == "dup":
        return data[:b1] + data[a0:a1] + data[b1:]
    if a0 == b0:  # swap with itself
        return data
    (a0, a1), (b0, b1) = sorted([(a0, a1), (b0, b1)])
    return data[:a0] + data[b0:b1] + data[a1:b0] + data[a0:a1] + data[b1:]


def _graft(data: bytes, donor: bytes, i: int, j: int) -> bytes:
    theirs = [r for r in records(donor) if r[0] not in (0x01, _OP_FOOTER)]
    ours = [r for r in records(data) if r[0] != 0x01]
    if not theirs or not ours:
        return data
    _, d0, d1 = theirs[i % len(theirs)]
    _, at, _ = ours[j % len(ours)]
    return data[:at] + donor[d0:d1] + data[at:]


def random_ops(rng: random.Random, size: int, n_fields: int, n_donors: int) -> list[Op]:
    """Draw 1-4 mutations for a file of `size` bytes (the random.Random twin of tests/test_fuzz.py's strategy)."""
    ops: list[Op] = []
    for _ in range(rng.randint(1, 4)):
        kind = rng.choice(("flip", "flip", "field", "field", "word", "truncate", "splice", "record", "graft"))
        if kind == "flip":
            ops.append(("flip", rng.randrange(size), rng.randrange(255)))
        elif kind == "field":
            ops.append(("field", rng.randrange(max(n_fields, 1)), huge_value(rng, size)))
        elif kind == "word":
            ops.append(("word", rng.randrange(size), huge_value(rng, size)))
        elif kind == "truncate":
            ops.append(("truncate", rng.randrange(size)))
        elif kind == "splice":
            ops.append(("splice", rng.randrange(size), rng.randrange(4096), rng.randrange(size)))
        elif kind == "record":
            ops.append(("record", rng.choice(("drop", "dup", "swap")), rng.randrange(64), rng.randrange(64)))
        else:
            ops.append(("graft", rng.randrange(max(n_donors, 1)), rng.randrange(64), rng.randrange(64)))
    return ops


def huge_value(rng: random.Random, size: int) -> int:
    """Draw a value for a corrupted length field."""
    return rng.choice((*HUGE_VALUES, size, size + 1, 2 * size, rng.randrange(2**64)))


# ---------------------------------------------------------------------------------------------------------------------
# Targets: each raises only PedlogError for bad input; anything else escapes to the caller as a bug


_KINDS_DECODED = ("image", "compressed_image", "camera_info", "tf")


def consume_log(path: Path) -> dict[str, Any]:
    """Read a log completely the way `pedlog run` and `pedlog info` do; return counts; raise only PedlogError."""
    decoder = MessageDecoder()
    counts = {"messages": 0, "frames": 0, "decode_errors": 0, "attachments": 0, "metadata": 0}
    with LogSource(path) as src:
        src.channels()
        src.cameras()
        _ = src.duration_ns
        for schema, channel, message in src.messages():
            counts["messages"] += 1
            if not isinstance(message.data, (bytes, bytearray, memoryview)):
                msg = f"message data is {type(message.data).__name__}, not bytes"
                raise AssertionError(msg)
            kind = classify(schema.name if schema else "", channel.message_encoding)
            if kind not in _KINDS_DECODED:
                continue
            try:
                obj = decoder.decode(schema, channel, message.data)
                if kind in ("image", "compressed_image"):
                    frame = frame_from(kind, obj, channel.topic, message.log_time, message.publish_time, 0)
                    check_frame(frame.image)
                    counts["frames"] += 1
                elif kind == "camera_info":
                    check_camera(camera_from(obj, schema.name if schema else "", channel.topic))
                else:
                    transforms_from(obj, schema.name if schema else "", static=False)
            except DecodeError:
                counts["decode_errors"] += 1
        counts["attachments"] = sum(1 for _ in src.attachments())
        counts["metadata"] = sum(1 for _ in src.metadata())
        counts["damaged"] = src.damage is not None
    return counts


def read_messages(path: Path) -> tuple[list[tuple[str, int, int, str]], str | None]:
    """Return the messages of a log as (topic, log time, publish time, sha256 of the data), and its damage report."""
    with LogSource(path) as src:
        out = [
            (channel.topic, message.log_time, message.publish_time, hashlib.sha256(message.data).hexdigest())
            for _, channel, message in src.messages()
        ]
        return out, src.damage


def truncation_problem(
    path: Path, clean: Sequence[tuple[str, int, int, str]], expected: tuple[int, int], cut: int
) -> str | None:
    """Return what is wrong with reading the log at path, cut at byte `cut`, whose clean messages are `clean`.

    `expected` is recoverable_messages(clean bytes, cut): (least, most). None when all is well: a cut inside the magic
    raises InputError; any other cut is read with its damage reported, and the messages read are the first n of
    clean, least <= n <= most.
    """
    try:
        got, damage = read_messages(path)
    except InputError as err:
        if cut < len(MAGIC):
            return None
        return f"a log cut at byte {cut} (past its magic) was refused instead of read up to the cut: {err}"
    if cut < len(MAGIC):
        return f"a log cut at byte {cut}, inside its magic bytes, was read ({len(got)} messages) instead of refused"
    if damage is None:
        return f"a log cut at byte {cut} was read without its damage being reported"
    least, most = expected
    if not least <= len(got) <= most:
        wanted = f"{least}" if least == most else f"{least} to {most}"
        return f"a log cut at byte {cut} gave {len(got)} messages, not the {wanted} in whole records before the cut"
    if got != list(clean[: len(got)]):
        k = next(i for i, message in enumerate(got) if i >= len(clean) or message != clean[i])
        clean_k = clean[k][:3] if k < len(clean) else "none"
        return (
            f"a log cut at byte {cut} gave messages that are not the clean log's first ones: "
            f"message {k} is {got[k][:3]}, the clean log's is {clean_k}"
        )
    return None


def check_frame(image: np.ndarray, width: int | None = None, height: int | None = None) -> None:
    """Raise AssertionError unless image is an (H, W, 3) uint8 array (of the given size)."""
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        msg = f"frame image is {type(image).__name__} {getattr(image, 'shape', '')} {getattr(image, 'dtype', '')}"
        raise AssertionError(msg)
    if width is not None and image.shape[:2] != (height, width):
        msg = f"frame image is {image.shape[1]}x{image.shape[0]}, the message said {width}x{height}"
        raise AssertionError(msg)


def check_camera(model: CameraModel) -> str | None:
    """Return model.problem(); raise AssertionError when it accepts unusable focal lengths or principal point."""
    problem = model.problem()
    vals = (model.fx, model.fy, model.cx, model.cy)
    bad = not all(np.isfinite(v) for v in vals) or model.fx <= 0 or model.fy <= 0
    if bad and problem is None:
        msg = f"CameraModel.problem() accepts fx={model.fx} fy={model.fy} cx={model.cx} cy={model.cy}"
        raise AssertionError(msg)
    return problem


# -- image payloads ----------------------------------------------------------------------------------------------------


def seed_images() -> dict[str, bytes]:
    """Return small valid JPEG / PNG (colour and grey, 8 and 16 bit) payloads."""
    rgb = cv2.cvtColor(_pattern(1), cv2.COLOR_RGB2BGR)
    gray = cv2.cvtColor(rgb, cv2.COLOR_BGR2GRAY)
    return {
        "jpeg": cv2.imencode(".jpg", rgb)[1].tobytes(),
        "jpeg_gray": cv2.imencode(".jpg", gray)[1].tobytes(),
        "png": cv2.imencode(".png", rgb)[1].tobytes(),
        "png16": cv2.imencode(".png", gray.astype(np.uint16) * 257)[1].tobytes(),
        "png_rgba": cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_BGR2BGRA))[1].tobytes(),
    }


def sof_offsets(data: bytes) -> list[int]:
    """Return where a JPEG's SOF height field or a PNG's IHDR width field sits (dimension overwrites go there)."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return [16, 20]
    out = []
    i = data.find(b"\xff\xc0")
    if i < 0:
        i = data.find(b"\xff\xc2")
    if i >= 0:
        out += [i + 5, i + 7]
    return out


COMPRESSED_FORMATS = (
    "jpeg", "png", "jpg", "rgb8; jpeg compressed bgr8", "rgb8; jpeg compressed rgb8", "mono8; png compressed mono8",
    "bgr8; compressedDepth png", "", "tiff", "JPEG ", "rgb8; png compressed rgba8",
)


def compressed_case(payload: bytes, ops: Sequence[Op], fmt: str, *, as_json: bool) -> dict[str, Any]:
    """Return a CompressedImage message (dict as the JSON decoder gives) carrying a mutated payload.

    Extra op ("dims", k, value): overwrite a JPEG SOF / PNG IHDR dimension (16-bit / 32-bit big-endian).
    """
    buf = bytearray(payload)
    plain_ops = []
    for op in ops:
        if op[0] == "dims":
            offs = sof_offsets(bytes(buf))
            if offs:
                off = offs[op[1] % len(offs)]
                width = 4 if buf[:4] == b"\x89PNG" else 2
                if off + width <= len(buf):
                    buf[off : off + width] = (op[2] % (1 << (8 * width))).to_bytes(width, "big")
        else:
            plain_ops.append(op)
    data = apply(bytes(buf), plain_ops, ())
    field_data: Any = base64.b64encode(data).decode() if as_json else data
    return {"timestamp": {"sec": 1, "nsec": 2}, "frame_id": "cam", "format": fmt, "data": field_data}


def raw_case(
    width: Any, height: Any, step: Any, encoding: Any, data_len: int, *, as_json: bool, bigendian: int = 0, fill: int = 7
) -> dict[str, Any]:
    """Return a raw image message (dict) with the given, possibly absurd, fields and data_len bytes of pixels."""
    data = bytes([fill % 256]) * max(0, min(data_len, 1 << 22))
    return {
        "header": {"stamp": {"sec": 1, "nanosec": 2}, "frame_id": "cam"},
        "width": width, "height": height, "step": step, "encoding": encoding, "is_bigendian": bigendian,
        "data": base64.b64encode(data).decode() if as_json else data,
    }


def decode_image(kind: str, obj: dict[str, Any]) -> np.ndarray | None:
    """Run frame_from on a message; return the image, None on DecodeError; any other exception escapes."""
    try:
        frame = frame_from(kind, obj, "/fuzz/image", 10, 11, 0)
    except DecodeError:
        return None
    if kind == "image":
        check_frame(frame.image, int(obj["width"]), int(obj["height"]))
        data = obj["data"]
        size = len(base64.b64decode(data)) if isinstance(data, str) else len(data)
        if size != int(obj["step"]) * int(obj["height"]):
            msg = (
                f"frame_from decoded a raw image whose data has {size} bytes, not height*step = "
                f"{obj['height']}*{obj['step']}; a wrong data length must be a DecodeError"
            )
            raise AssertionError(msg)
    else:
        check_frame(frame.image)
    return frame.image


# -- calibration -------------------------------------------------------------------------------------------------------


CALIBRATION_VALUES = (float("nan"), float("inf"), -float("inf"), 0.0, -0.0, -500.0, 1e-300, 1e300, 500.0, 320.0)


def calibration_case(
    k: Sequence[Any], d: Sequence[Any] | None, width: Any, height: Any, model: Any, *, ros2: bool
) -> dict[str, Any]:
    """Return a CameraInfo / CameraCalibration message (dict) with the given K, D, size and distortion model."""
    obj: dict[str, Any] = {"width": width, "height": height, "distortion_model": model}
    obj["k" if ros2 else "K"] = list(k)
    if d is not None:
        obj["d" if ros2 else "D"] = list(d)
    obj["header" if ros2 else "frame_id"] = {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "cam"} if ros2 else "cam"
    return obj


def decode_calibration(obj: dict[str, Any]) -> str | None:
    """Run camera_from then CameraModel.problem(); return the problem ("decode error: ..." on DecodeError)."""
    try:
        model = camera_from(obj, "foxglove.CameraCalibration", "/fuzz/camera_info")
    except DecodeError as err:
        return f"decode error: {err}"
    return check_camera(model)


# ---------------------------------------------------------------------------------------------------------------------
# Running one case and reporting a failure


@dataclass
class Failure:
    """A case that raised something other than PedlogError (or broke a contract)."""

    target: str
    reproducer: str
    error: str
    trace: str
    saved: Path | None = None

    def report(self) -> str:
        """Return the failure as text: what ran, what it raised, and how to run it again."""
        lines = [f"pedlog fuzz: {self.target} case raised {self.error}", f"  reproducer: {self.reproducer}"]
        if self.saved is not None:
            lines.append(f"  damaged input saved as {self.saved} (python -c \"from pedlog.testing.fuzz import consume_log; "
                         f"consume_log('{self.saved}')\")")
        lines.append(self.trace.rstrip())
        return "\n".join(lines)


def run_case(target: str, reproducer: str, fn: Callable[[], object]) -> Failure | None:
    """Run fn; return None when it returns or raises PedlogError, else a Failure describing it."""
    try:
        fn()
    except PedlogError:
        return None
    except Exception as err:  # everything else is caught on purpose: it is the bug being looked for
        return Failure(target, reproducer, f"{type(err).__name__}: {err}", traceback.format_exc())
    return None


def log_case(folder: Path, seeds: dict[str, bytes], fields: dict[str, list], name: str, ops: Sequence[Op]) -> Failure | None:
    """Mutate seed `name` with ops, write it to folder and read it fully; return a Failure or None."""
    donors = [seeds[k] for k in sorted(seeds)]
    data = apply(seeds[name], ops, fields[name], donors)
    path = folder / "case.mcap"
    path.write_bytes(data)
    reproducer = f"seed={name!r} ops={list(ops)!r} ({len(data)} bytes)"
    failure = run_case("log", reproducer, lambda: consume_log(path))
    if failure is None and ops and all(op[0] == "truncate" for op in ops):  # data is seeds[name][:len(data)]
        clean = _clean_messages(folder, name, seeds[name])
        problem = truncation_problem(path, clean, recoverable_messages(seeds[name], len(data)), len(data))
        if problem is not None:
            failure = Failure("log", reproducer, f"truncation contract broken: {problem}", "")
    return failure


_CLEAN: dict[str, list[tuple[str, int, int, str]]] = {}  # sha256 of a seed log -> its messages, read once


def _clean_messages(folder: Path, name: str, data: bytes) -> list[tuple[str, int, int, str]]:
    """Return the messages of the undamaged seed log `name` (read once per content)."""
    key = hashlib.sha256(data).hexdigest()
    if key not in _CLEAN:
        path = folder / f"clean-{name}.mcap"
        path.write_bytes(data)
        messages, damage = read_messages(path)
        if damage is not None:
            msg = f"seed log {name} reads as damaged: {damage}"
            raise AssertionError(msg)
        _CLEAN[key] = messages
    return _CLEAN[key]


# ---------------------------------------------------------------------------------------------------------------------
# The time-budget driver


@dataclass
class Tally:
    """How many cases of each target ran, and the failures."""

    counts: dict[str, int] = field(default_factory=lambda: {"logs": 0, "images": 0, "calibration": 0})
    failures: list[Failure] = field(default_factory=list)


def _random_image_case(rng: random.Random, payloads: dict[str, bytes]) -> tuple[str, dict[str, Any]]:
    as_json = rng.random() < 0.5
    if rng.random() < 0.5:
        payload = payloads[rng.choice(sorted(payloads))]
        ops: list[Op] = []
        for _ in range(rng.randint(0, 3)):
            r = rng.random()
            if r < 0.3:
                ops.append(("dims", rng.randrange(4), rng.choice((0, 1, 65535, 16385, 20000, rng.randrange(1 << 32)))))
            elif r < 0.6:
                ops.append(("flip", rng.randrange(len(payload)), rng.randrange(255)))
            elif r < 0.85:
                ops.append(("truncate", rng.randrange(len(payload))))
            else:
                ops.append(("splice", rng.randrange(len(payload)), rng.randrange(64), rng.randrange(len(payload))))
        fmt = rng.choice(COMPRESSED_FORMATS)
        return "compressed_image", compressed_case(payload, ops, fmt, as_json=as_json)
    dims = (0, 1, 2, 3, 16, -1, -(2**31), 2**31 - 1, 2**32 - 1, 2**63, 16384, 16385, 100_000)
    width = rng.choice(dims) if rng.random() < 0.3 else rng.randint(1, 24)
    height = rng.choice(dims) if rng.random() < 0.3 else rng.randint(1, 24)
    enc = rng.choice((*RAW_ENCODINGS, "", "rgb16", "bayer_rggb16", "nv12", "\x00"))
    bpp = {"mono8": 1, "mono16": 2, "32FC1": 4, "rgba8": 4, "bgra8": 4}.get(enc, 3)
    step = rng.choice((0, -1, width * bpp if isinstance(width, int) else 0, 2**32 - 1, rng.randint(0, 128)))
    good = step * height if isinstance(step, int) and isinstance(height, int) and 0 < step * height < (1 << 22) else 0
    data_len = rng.choice((good, good, max(good - 1, 0), good + 1, 0, rng.randrange(4096)))
    return "image", raw_case(width, height, step, enc, data_len, as_json=as_json, bigendian=rng.randrange(2))


def _random_calibration(rng: random.Random) -> dict[str, Any]:
    n = rng.choice((9, 9, 9, 0, 1, 8, 10, 12))
    k = [rng.choice(CALIBRATION_VALUES) if rng.random() < 0.4 else rng.uniform(-10, 600) for _ in range(n)]
    d = None if rng.random() < 0.2 else [rng.choice(CALIBRATION_VALUES) for _ in range(rng.choice((0, 4, 5, 8, 14)))]
    if rng.random() < 0.05:
        k = "not a list"  # type: ignore[assignment]
    model = rng.choice(("plumb_bob", "rational_polynomial", "equidistant", "", "fisheye", "\x00"))
    size = rng.choice((0, -1, 640, 2**32 - 1, "x"))
    return calibration_case(k, d, size, size, model, ros2=rng.random() < 0.5)


def drive(
    seconds: float,
    seed: int,
    targets: Sequence[str],
    save: Path | None = None,
    say: Callable[[str], None] = print,
    max_cases: int | None = None,
) -> Tally:
    """Run random cases of the targets for `seconds` (and at most max_cases of them); return the tally."""
    rng = random.Random(seed)
    tally = Tally()
    payloads = seed_images()
    with tempfile.TemporaryDirectory(prefix="pedlog-fuzz-") as tmp:
        folder = Path(tmp)
        seeds = build_seeds(folder) if "logs" in targets else {}
        fields = {k: length_fields(v) for k, v in seeds.items()}
        names = sorted(seeds)
        deadline = time.monotonic() + seconds
        # A case count makes a run the same on any machine (the tests use it); the time budget alone does not.
        while time.monotonic() < deadline and (max_cases is None or sum(tally.counts.values()) < max_cases):
            target = rng.choice(list(targets))
            case_seed = rng.randrange(2**32)
            crng = random.Random(case_seed)  # one seed per case, so a failure can be replayed alone
            failure: Failure | None
            if target == "logs":
                name = crng.choice(names)
                ops = random_ops(crng, len(seeds[name]), len(fields[name]), len(seeds))
                failure = log_case(folder, seeds, fields, name, ops)
                if failure is not None and save is not None:
                    save.mkdir(parents=True, exist_ok=True)
                    failure.saved = save / f"fuzz-{case_seed}.mcap"
                    failure.saved.write_bytes((folder / "case.mcap").read_bytes())
            elif target == "images":
                kind, obj = _random_image_case(crng, payloads)
                failure = run_case("image", f"frame_from({kind!r}, {_short(obj)})", functools.partial(decode_image, kind, obj))
            else:
                obj = _random_calibration(crng)
                failure = run_case("calibration", f"camera_from({obj!r})", functools.partial(decode_calibration, obj))
            tally.counts[target] += 1
            if failure is not None:
                failure.reproducer += f" [driver seed {seed}, case seed {case_seed}]"
                tally.failures.append(failure)
                say(failure.report())
    return tally


def _short(obj: dict[str, Any]) -> str:
    """Return a message dict as text with its data field shortened to its length and first bytes."""
    out = dict(obj)
    data = out.get("data")
    if isinstance(data, (bytes, str)) and len(data) > 48:
        out["data"] = f"<{len(data)} {'chars base64' if isinstance(data, str) else 'bytes'}: {data[:32]!r}...>"
    return repr(out)


def main(argv: list[str] | None = None) -> int:
    """Run the fuzz driver; exit 1 when any case failed."""
    p = argparse.ArgumentParser(prog="python -m pedlog.testing.fuzz", description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0, help="time budget (default 60)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: from the clock, printed)")
    p.add_argument("--cases", type=int, default=None, help="stop after this many cases (within the time budget)")
    p.add_argument("--target", choices=("all", "logs", "images", "calibration"), default="all")
    p.add_argument("--save", type=Path, help="folder to save failing damaged logs into")
    args = p.parse_args(argv)
    seed = args.seed if args.seed is not None else int(time.time())
    targets = ("logs", "images", "calibration") if args.target == "all" else (args.target,)
    t0 = time.monotonic()
    tally = drive(args.seconds, seed, targets, args.save, say=lambda s: print(s, file=sys.stderr), max_cases=args.cases)
    total = sum(tally.counts.values())
    per = ", ".join(f"{k}: {v}" for k, v in tally.counts.items() if k in targets)
    print(
        f"pedlog fuzz: {total} cases ({per}) in {time.monotonic() - t0:.1f} s, seed {seed}; "
        f"{len(tally.failures)} failure(s)"
    )
    return 1 if tally.failures else 0


if __name__ == "__main__":
    sys.exit(main())
