"""Pixels: raw image encodings and JPEG / PNG bytes -> (H, W, 3) uint8 RGB arrays; pedlog.io's only image decoder.

Sizes are checked before any pixel buffer is allocated, and a damaged image is reported as one DecodeError line, by
pedlog. JPEGs are decoded by simplejpeg (libjpeg-turbo's TurboJPEG API), which hands libjpeg's warnings back as
errors instead of printing them: a corrupt scan ("Corrupt JPEG data: premature end of data segment") is refused by
name, where OpenCV printed the warning on stderr and returned the frame with its lost blocks made up. PNGs are decoded
by Pillow (its own PNG reader over zlib), which raises on a truncated or undecodable stream and prints nothing;
through OpenCV, libpng printed its warnings on fd 2, which had to be pointed at /dev/null meanwhile, and that is
process-wide: another thread's message written then was lost. Only JPEGs of other than 8 bits (12-bit and lossless
ones, which neither simplejpeg nor Pillow reads) still go through OpenCV with fd 2 silenced (STDERR_LOCK).

A JPEG or PNG header states the image's size, and a decoder allocates that size before it reads any pixel data: a
5 KiB JPEG whose header was forged to say 16000x6000 decodes as a 96-megapixel grey frame (1.8 GB, 23 s). So the
claimed size is held against what the compressed bytes can possibly code (`check_plausible`), with bounds taken from
the formats themselves, so that no real image is ever refused:
- PNG: the pixels are deflated rows (a filter byte, then width x samples x bit depth bits), and deflate cannot
  compress better than 1032:1 (each 258-byte match costs at least two bits). A flat 16000x6000 grey PNG from
  cv2.imencode comes to 930 pixels per byte (the bound for it: 1032), a flat colour one to 330 (bound 344), a flat
  1-bit one to 3851 (bound 8256).
- Huffman-coded JPEG (baseline, extended, progressive, lossless): every 8x8 block of the full-resolution component
  codes at least its DC coefficient, one bit at the very least, so at most 512 pixels per byte. cv2.imencode's flat
  16000x6000 JPEGs come to 64-85 pixels per byte baseline, 170 progressive.
- Arithmetic-coded JPEG has no such floor (an adaptive coder spends a small fraction of a bit on a flat block); it is
  held to 4096 pixels per byte, eight times the Huffman floor. Such files are rare; no camera driver writes them.
The memory a decode takes (its output, and a progressive JPEG's coefficients) is bounded too (MAX_DECODE_BYTES), and
so are a frame's pixels (MAX_PIXELS: the detector's memory grows with them); both in pedlog.io.limits.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import simplejpeg

from pedlog.errors import DecodeError
from pedlog.io.limits import MAX_DECODE_BYTES, MAX_PIXELS, MAX_SIDE

# Resource limits (pedlog.io.limits, where the reasons are), checked before any pixel buffer is allocated.
# The most pixels per compressed byte that each format can code (see the module docstring for where they come from).
DEFLATE_MAX_RATIO = 1032
JPEG_HUFFMAN_PIXELS_PER_BYTE = 512
JPEG_ARITHMETIC_PIXELS_PER_BYTE = 4096


def check_size(topic: str, width: int, height: int, what: str) -> None:
    """Refuse absurd dimensions before any buffer of that size exists."""
    if width <= 0 or height <= 0:
        msg = f"{topic}: {what} has empty size {width}x{height}"
        raise DecodeError(msg)
    if width > MAX_SIDE or height > MAX_SIDE or width * height > MAX_PIXELS:
        msg = (
            f"{topic}: {what} claims {width}x{height} pixels, over pedlog's limit for a camera frame "
            f"({MAX_SIDE} per side, {MAX_PIXELS / 1e6:.1f} megapixels in all); refusing to allocate it"
        )
        raise DecodeError(msg)


# ---------------------------------------------------------------------------------------------------------------------
# Raw images

# Other names for the same layouts (OpenCV type names, foxglove's synonyms).
_ALIASES = {
    "8UC1": "mono8",
    "8UC3": "bgr8",
    "8UC4": "bgra8",
    "16UC1": "mono16",
    "uyvy": "yuv422",
    "yuyv": "yuv422_yuy2",
}
_BAYER = {
    # ROS names the 2x2 pattern from the top-left pixel; OpenCV names it from the second row, second column.
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
_BPP = {  # bytes per pixel of each encoding _raw_to_rgb converts
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "mono16": 2,
    "32FC1": 4,
    "yuv422": 2,
    "yuv422_yuy2": 2,
    **dict.fromkeys(_BAYER, 1),
}
RAW_ENCODINGS = tuple(_BPP) + tuple(_ALIASES)


def _raw_to_rgb(rows: np.ndarray, width: int, height: int, enc: str, bigendian: bool) -> np.ndarray:
    """Convert (H, W*bpp) uint8 rows (maybe a strided view) to a new (H, W, 3) uint8 RGB array."""
    if enc == "rgb8":
        return rows.reshape(height, width, 3)  # a view; decode_raw copies it
    if enc == "bgr8":
        return cv2.cvtColor(rows.reshape(height, width, 3), cv2.COLOR_BGR2RGB)
    if enc == "rgba8":
        return cv2.cvtColor(rows.reshape(height, width, 4), cv2.COLOR_RGBA2RGB)
    if enc == "bgra8":
        return cv2.cvtColor(rows.reshape(height, width, 4), cv2.COLOR_BGRA2RGB)
    if enc == "mono8":
        return cv2.cvtColor(np.ascontiguousarray(rows), cv2.COLOR_GRAY2RGB)
    if enc == "mono16":
        mono = np.ascontiguousarray(rows).view(">u2" if bigendian else "<u2")
        # Fixed shift, not per-frame min/max: brightness must not flicker from frame to frame.
        return cv2.cvtColor((mono >> 8).astype(np.uint8), cv2.COLOR_GRAY2RGB)
    if enc == "32FC1":
        mono = np.ascontiguousarray(rows).view(">f4" if bigendian else "<f4")
        gray = np.clip(np.nan_to_num(mono, nan=0.0) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return cv2.cvtColor(gray, cv2.COLOR_GRAY2RGB)
    if enc in _BAYER:
        return cv2.cvtColor(np.ascontiguousarray(rows), _BAYER[enc])
    if enc == "yuv422":
        return cv2.cvtColor(np.ascontiguousarray(rows).reshape(height, width, 2), cv2.COLOR_YUV2RGB_UYVY)
    if enc == "yuv422_yuy2":
        return cv2.cvtColor(np.ascontiguousarray(rows).reshape(height, width, 2), cv2.COLOR_YUV2RGB_YUY2)
    raise AssertionError(enc)  # _BPP and this function list the same encodings


def decode_raw(
    data: bytes | memoryview,
    width: int,
    height: int,
    step: int,
    encoding: str,
    *,
    bigendian: bool = False,
    topic: str = "",
) -> np.ndarray:
    """Turn raw pixel bytes of a sensor_msgs/Image or foxglove.RawImage into an (H, W, 3) uint8 RGB array."""
    enc = _ALIASES.get(encoding, encoding)
    bpp = _BPP.get(enc)
    if bpp is None:
        supported = ", ".join(RAW_ENCODINGS)
        msg = f"{topic}: field 'encoding' is {encoding!r}, which pedlog cannot decode (supported: {supported})"
        raise DecodeError(msg)
    check_size(topic, width, height, "image")
    if enc.startswith("yuv422") and width % 2:
        msg = f"{topic}: field 'width' is {width}, but {encoding} packs pixel pairs and needs an even width"
        raise DecodeError(msg)
    if enc in _BAYER and (width % 2 or height % 2):
        msg = f"{topic}: image is {width}x{height}, but {encoding} needs an even width and height"
        raise DecodeError(msg)
    row = width * bpp
    if step < row:
        msg = f"{topic}: field 'step' is {step}, less than width*bytes_per_pixel = {width}*{bpp} = {row} for {encoding}"
        raise DecodeError(msg)
    if len(data) != step * height:
        msg = f"{topic}: field 'data' has {len(data)} bytes, expected height*step = {height}*{step} = {step * height}"
        raise DecodeError(msg)
    buf = np.frombuffer(data, dtype=np.uint8).reshape(height, step)
    rows = buf[:, :row] if step != row else buf
    rgb = _raw_to_rgb(rows, width, height, enc, bigendian)
    if (
        not rgb.flags.writeable or not rgb.flags.c_contiguous
    ):  # a view on the message bytes: give the frame its own copy
        rgb = np.array(rgb, copy=True, order="C")
    return rgb


# ---------------------------------------------------------------------------------------------------------------------
# Compressed images

_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # start-of-frame markers (DHT, JPG, DAC excluded)


def jpeg_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """Return (width, height) from a JPEG's SOF segment, or None when the header is damaged or lacks one."""
    head = jpeg_header(data)
    return None if head is None else (head.width, head.height)


@dataclass(frozen=True)
class ImageHeader:
    """What a JPEG's SOF or a PNG's IHDR says, before any pixel is decoded."""

    width: int
    height: int
    samples: int  # components per pixel (JPEG) or samples per pixel of the colour type (PNG; 1 for a palette)
    bit_depth: int = 8
    marker: int = 0  # JPEG: the SOF marker (0xC0 baseline, 0xC2 progressive, 0xC9.. arithmetic)
    colour_type: int = 0  # PNG
    coverage: float = 0.0  # JPEG: the components' samples per pixel, after subsampling (3.0 for 4:4:4, 1.5 for 4:2:0)


def jpeg_header(data: bytes | memoryview) -> ImageHeader | None:
    """Return a JPEG's size, components and SOF kind from its SOF segment, or None when the header is damaged."""
    mv = memoryview(data)
    n = len(mv)
    if n < 4 or mv[0] != 0xFF or mv[1] != 0xD8:
        return None
    i = 2
    while i + 4 <= n:
        if mv[i] != 0xFF:
            return None
        marker = mv[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any SOF
            return None
        (length,) = struct.unpack_from(">H", mv, i + 2)
        if length < 2:
            return None
        if marker in _JPEG_SOF:
            if i + 9 > n or length < 7:
                return None
            height, width = struct.unpack_from(">HH", mv, i + 5)
            components = mv[i + 9] if i + 9 < n else 0
            factors = [mv[j] for j in range(i + 11, min(i + 10 + 3 * components, n), 3)]  # (h << 4 | v) each
            hmax = max((f >> 4 for f in factors), default=1) or 1
            vmax = max((f & 15 for f in factors), default=1) or 1
            coverage = sum((f >> 4) * (f & 15) for f in factors) / (hmax * vmax) if factors else float(components)
            return ImageHeader(width, height, components, mv[i + 4], marker, coverage=coverage)
        i += 2 + length
    return None


def png_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """Return (width, height) from a PNG's IHDR chunk, or None when the signature or IHDR is missing."""
    head = png_header(data)
    return None if head is None else (head.width, head.height)


_PNG_SAMPLES = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples per pixel in the deflated rows


def png_header(data: bytes | memoryview) -> ImageHeader | None:
    """Return a PNG's size, bit depth and colour type from its IHDR chunk, or None when it is missing."""
    mv = memoryview(data)
    if len(mv) < 24 or bytes(mv[:8]) != b"\x89PNG\r\n\x1a\n" or bytes(mv[12:16]) != b"IHDR":
        return None
    width, height = struct.unpack_from(">II", mv, 16)
    depth, colour = (mv[24], mv[25]) if len(mv) >= 26 else (1, 0)
    return ImageHeader(width, height, _PNG_SAMPLES.get(colour, 1), depth, colour_type=colour)


def check_plausible(topic: str, kind: str, head: ImageHeader, nbytes: int) -> None:
    """Refuse a JPEG / PNG whose header claims more pixels than its bytes can code, or a decode too big to hold.

    The bounds are the formats' own (module docstring): a real image never exceeds them, so one that does has a
    forged or damaged header, and decoding it would allocate the claimed size for nothing but grey.
    """
    w, h = head.width, head.height
    name = kind.upper()
    if kind == "png":
        # The deflated rows hold at least this many bytes: a filter byte and the samples of each row.
        bits = max(1, min(head.bit_depth, 16)) * head.samples
        rows = h * (1 + (w * bits + 7) // 8)
        possible = rows <= DEFLATE_MAX_RATIO * nbytes
        per_byte = DEFLATE_MAX_RATIO * 8 // bits
    else:
        arithmetic = head.marker >= 0xC9
        per_byte = JPEG_ARITHMETIC_PIXELS_PER_BYTE if arithmetic else JPEG_HUFFMAN_PIXELS_PER_BYTE
        possible = w * h <= per_byte * nbytes
    if not possible:
        msg = (
            f"{topic}: field 'data' is a suspicious {name}: its header claims {w}x{h} pixels, more than its {nbytes} "
            f"bytes can code (at most {per_byte} pixels per byte for this {name}); its header is forged or damaged"
        )
        raise DecodeError(msg)
    need = decode_bytes(kind, head)
    if need > MAX_DECODE_BYTES:
        msg = (
            f"{topic}: {name} header claims {w}x{h} pixels, which would take {need // 1_000_000} MB to decode, over "
            f"pedlog's limit of {MAX_DECODE_BYTES // 1_000_000} MB; refusing to allocate it"
        )
        raise DecodeError(msg)


def decode_bytes(kind: str, head: ImageHeader) -> int:
    """Return about what decoding an image allocates: OpenCV's output, libjpeg's coefficients, the RGB copy."""
    px = head.width * head.height
    if kind == "png":
        channels = {0: 1, 2: 3, 3: 3, 4: 4, 6: 4}.get(head.colour_type, 4)  # OpenCV expands palettes, grey+alpha
        out = px * channels * (2 if head.bit_depth == 16 else 1)
        coefficients = 0
    else:
        channels = max(1, head.samples)
        out = px * min(channels, 3)
        # A progressive JPEG's scans refine every coefficient, so libjpeg keeps them all (2 bytes each) until the end.
        coefficients = int(px * head.coverage * 2) if head.marker in (0xC2, 0xC6, 0xCA, 0xCE) else 0
    return out + coefficients + px * 3


def compressed_kind(fmt: str) -> tuple[str, bool] | None:
    """Return ("jpeg" | "png", stored_as_rgb) from a CompressedImage format string, or None when unsupported.

    Accepts rosbag2 / image_transport strings ("rgb8; jpeg compressed bgr8", "mono8; png compressed mono8") and
    plain ones ("jpeg", "jpg", "png"). stored_as_rgb is True when the producer compressed RGB-ordered pixels
    ("... compressed rgb8"), so the decoder must not swap channels.
    """
    f = fmt.strip().lower()
    if "compresseddepth" in f:  # a 12-byte depth header precedes the PNG; not a camera image
        return None
    m = re.search(r"\b(jpeg|jpg|png)\b", f)
    if m is None:
        return None
    kind = "png" if m.group(1) == "png" else "jpeg"
    stored = re.search(r"compressed\s+(\w+)", f)
    stored_as_rgb = bool(stored and stored.group(1).startswith("rgb"))
    return kind, stored_as_rgb


# Held while fd 2 points at /dev/null. fd 2 belongs to the whole process: two threads silencing it at once could
# restore each other's /dev/null for good, and a line written to stderr meanwhile would vanish. Decoding may run on
# pedlog.pipeline.prefetch's worker thread, so whoever writes to stderr during a run (the pipeline's progress lines) takes it.
STDERR_LOCK = threading.Lock()


@contextlib.contextmanager
def _fd2_silenced() -> Iterator[None]:
    """Point file descriptor 2 at /dev/null meanwhile: libjpeg and libpng print warnings there from C code.

    pedlog reports a damaged image as one DecodeError line in the run's summary; libjpeg's "Corrupt JPEG data: ..."
    lines beside it would break the one-line rule. Three syscalls per image; the caller holds STDERR_LOCK.
    """
    try:
        saved = os.dup(2)
    except OSError:  # no stderr at all: nothing to silence
        yield
        return
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, 2)
        finally:
            os.close(devnull)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _imdecode_quietly(data: bytes | memoryview) -> np.ndarray | None:
    """Return cv2.imdecode's image, with OpenCV's log and libjpeg / libpng's warnings on fd 2 off meanwhile.

    A damaged image makes these libraries print on stderr beside pedlog's one-line report; the DecodeError says it.
    """
    log = cv2.utils.logging
    with STDERR_LOCK:  # OpenCV's log level is process-wide too
        level = log.getLogLevel()
        log.setLogLevel(log.LOG_LEVEL_SILENT)
        try:
            with _fd2_silenced():
                return cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        finally:
            log.setLogLevel(level)


# libjpeg's warnings (jerror.h, JWRN_*) after which every pixel is still the encoder's: bytes between two segments
# (UVC cameras pad their MJPEG buffers so), an unknown JFIF revision or Adobe transform code, a damaged ICC profile
# (pedlog ignores it). Every other warning means pixels lost or made up (a premature end of a data segment, a bad
# Huffman or arithmetic code, a lost restart marker, a premature end of the file), and the frame is refused.
_HARMLESS_JPEG_WARNINGS = ("extraneous bytes before marker", "unknown JFIF revision", "bad ICC marker", "Adobe color transform")


def _first_line(err: Exception) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else "undecodable"


def _decode_jpeg(data: bytes | memoryview, stored_as_rgb: bool, topic: str) -> np.ndarray:
    """Decode an 8-bit JPEG to (H, W, 3) RGB, refusing it by libjpeg's own words when pixels are lost.

    simplejpeg gives the same pixels as cv2.imdecode (both libjpeg-turbo, the accurate DCT, fancy upsampling: tests/
    test_decode.py), converts to RGB in the decoder itself, releases the GIL, and prints nothing. `stored_as_rgb`
    (the producer fed RGB to an encoder that takes BGR) asks for the channels in the decoder's BGR order.
    """
    colorspace = "BGR" if stored_as_rgb else "RGB"
    try:
        return simplejpeg.decode_jpeg(data, colorspace=colorspace, strict=True)
    except ValueError as err:  # strict: a warning stops the decode and is raised with libjpeg's message
        reason = _first_line(err)
    if any(w in reason for w in _HARMLESS_JPEG_WARNINGS):
        try:
            return simplejpeg.decode_jpeg(data, colorspace=colorspace, strict=False)
        except ValueError as err:
            reason = _first_line(err)
    msg = f"{topic}: field 'data' is a corrupt JPEG ({len(data)} bytes; libjpeg: {reason[:120]})"
    raise DecodeError(msg)


def _decode_png(data: bytes | memoryview, stored_as_rgb: bool, topic: str, head: ImageHeader) -> np.ndarray:
    """Decode a PNG of any colour type and bit depth to (H, W, 3) uint8 RGB, refusing a damaged one by Pillow's words.

    The pixels are libpng's through OpenCV, to the bit (tests/test_decode.py holds every colour type against it):
    16-bit samples keep their high byte, 1-, 2- and 4-bit grey are scaled to 0-255, a palette is expanded, alpha is
    dropped. `stored_as_rgb` (the producer fed RGB to an encoder that takes BGR) swaps the file's channels back.
    """
    # Pillow comes with rerun-sdk too; imported here, where the first PNG needs it. The PNG reader itself, not
    # Image.open: that one folds every reader's reason into "cannot identify image file".
    from PIL import PngImagePlugin

    try:
        with PngImagePlugin.PngImageFile(io.BytesIO(data)) as png:
            png.load()
            mode = png.mode
            # A palette expanded, alpha dropped, 1-bit grey to 0 / 255: as libpng hands them to OpenCV.
            out = png.convert("L" if mode in ("1", "LA") else "RGB") if mode in ("1", "P", "PA", "LA", "RGBA") else png
            arr = np.asarray(out)
    except Exception as err:  # Pillow reports damage as OSError, SyntaxError, ValueError, EOFError, zlib.error
        size = f"{len(data)} bytes, header says {head.width}x{head.height}"
        msg = f"{topic}: field 'data' is a corrupt PNG ({size}): {_first_line(err)[:120]}"
        raise DecodeError(msg) from None
    if arr.dtype != np.uint8:  # 16-bit grey ("I;16", or "I" in older Pillow): the same fixed scaling as mono16
        arr = np.right_shift(arr, 8).astype(np.uint8)
    if arr.ndim == 2:
        return cv2.cvtColor(arr, cv2.COLOR_GRAY2RGB)
    return np.ascontiguousarray(arr[..., ::-1]) if stored_as_rgb else arr


def decode_compressed(data: bytes | memoryview, fmt: str, *, topic: str = "") -> tuple[np.ndarray, str]:
    """Decode JPEG / PNG bytes into an (H, W, 3) uint8 RGB array; return it and "jpeg" or "png"."""
    parsed = compressed_kind(fmt)
    if parsed is None:
        msg = f"{topic}: field 'format' is {fmt!r}, which pedlog cannot decode (supported: jpeg, png)"
        raise DecodeError(msg)
    kind, stored_as_rgb = parsed
    head = jpeg_header(data) if kind == "jpeg" else png_header(data)
    if head is None:
        msg = f"{topic}: field 'data' is not a valid {kind.upper()} (damaged or missing header, {len(data)} bytes)"
        raise DecodeError(msg)
    width, height = head.width, head.height
    check_size(topic, width, height, f"{kind.upper()} header")
    check_plausible(topic, kind, head, len(data))
    if kind == "jpeg":
        # libjpeg fills a truncated image with grey and only warns, so require an end-of-image marker after the last
        # start-of-scan. Neither marker can occur inside entropy-coded data (0xFF is always stuffed), an EXIF
        # thumbnail's markers come before the main scan, and zero padding after EOI (UVC MJPEG buffers) is fine.
        raw = data if isinstance(data, bytes) else bytes(data)
        sos = raw.rfind(b"\xff\xda")
        if sos < 0 or raw.rfind(b"\xff\xd9") < sos:
            msg = f"{topic}: field 'data' is a truncated JPEG (no scan or no end-of-image marker after it, {len(data)} bytes)"
            raise DecodeError(msg)
    # Pillow (PNG) and simplejpeg (8-bit JPEG) hand back RGB (or the stored order); OpenCV's >8-bit JPEG is converted below.
    rgb = kind == "png" or head.bit_depth == 8
    if kind == "png":
        img = _decode_png(data, stored_as_rgb, topic, head)
    else:
        img = _decode_jpeg(data, stored_as_rgb, topic) if rgb else _imdecode_quietly(data)
    if img is None or img.shape[0] != height or img.shape[1] != width:
        msg = f"{topic}: field 'data' is a corrupt {kind.upper()} ({len(data)} bytes, header says {width}x{height})"
        raise DecodeError(msg)
    if rgb:
        return img, kind
    if img.dtype == np.uint16:  # OpenCV's >8-bit JPEG: the fixed scaling of mono16 (in place: no second 16-bit copy)
        img = np.right_shift(img, 8, out=img).astype(np.uint8)
    elif img.dtype != np.uint8:
        msg = f"{topic}: {kind.upper()} has {img.dtype} pixels, expected 8 or 16 bit"
        raise DecodeError(msg)
    if img.ndim == 2 or img.shape[2] == 1:  # (a JPEG has no alpha: OpenCV gives grey or BGR, CMYK converted)
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB), kind
    return (np.ascontiguousarray(img) if stored_as_rgb else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)), kind
