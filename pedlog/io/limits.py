"""Every bound on what one input can make pedlog hold in memory, in one place: a run stays under 1 GiB RSS.

The budget (docs/reliability.md has the measured figures): a run's own start-up (Python, numpy, OpenCV, onnxruntime,
the two networks, mcap) takes about 170 MiB; the detector takes about 60 bytes per pixel of the frame it is given
(its first pyramid level and the network's activations: a 3840x2160 frame about 500 MiB, measured); what is left
is shared by the records being read, the frames read ahead and the frames on their way to rerun, each bounded
below. Nothing here depends on the input's honesty: a record, a chunk, a frame or a queue over its bound is refused,
skipped or waited on, never allocated.

Used by pedlog.io.mcap_records and pedlog.io.source (records, chunks, the time-order heap), pedlog.io.pixels (frames),
pedlog.pipeline.prefetch's caller (the read-ahead) and pedlog.review (the rerun process and sink).
"""

from __future__ import annotations

MiB = 1 << 20

# One record (a message, an attachment, a schema). The largest frame pedlog processes (MAX_PIXELS at 4 bytes a
# pixel, rgba8 / 32FC1: 33 MB) fits with room for row padding; a record over it is reported as damage (exit 3) and
# not read.
MAX_RECORD_BYTES = 48 * MiB
# One chunk's uncompressed data: a writer closes a chunk once it passes its chunk size, so a chunk holds up to one
# largest record beyond what the writer's chunk size let in before it (mcap's default is 1 MiB, rosbag2's 4 MiB;
# pedlog's --chunk-size at most 32 MiB, and pedlog's own writer closes a chunk before it would pass this). A chunk
# is held up to three times while it is parsed (its compressed bytes, its data, the messages copied out of it).
MAX_CHUNK_BYTES = MAX_RECORD_BYTES + 16 * MiB
# The largest --chunk-size: pedlog's writer holds its open chunk and the chunk's compressed copy.
MAX_OUTPUT_CHUNK_BYTES = 32 * MiB

# The messages of time-overlapping chunks that LogSource holds to hand them out in log-time order (chunks are read
# by start time; a chunk whose messages reach far ahead keeps them waiting). Past this, no further chunk is opened
# until enough of them were handed out: the log-time order is then only as good as that allows (a camera frame
# that comes out of order is skipped as "time did not advance", counted). Real logs never come close.
MAX_HELD_MESSAGE_BYTES = 48 * MiB

# The frames pedlog detects pedestrians in: 3840x2160 (8.3 megapixels, the largest automotive cameras: 8 MP
# sensors). The detector's memory grows with the pixels (above); a larger frame is skipped before it is decoded,
# with the reason counted in the run's summary. Also a cap per side, so that a frame 1 pixel high and a million wide
# cannot make the image pyramid's padding explode.
MAX_PIXELS = 3840 * 2160
MAX_SIDE = 16384

# What decoding one JPEG / PNG may allocate (its output and, for a progressive JPEG, the coefficients libjpeg holds):
# a bound on the decoder alone, checked from the header before decoding. Within MAX_PIXELS no image needs more than
# 92 MB (a 16-bit RGBA PNG); the bound says so for a caller of pedlog.io.pixels that does not check the pixels.
MAX_DECODE_BYTES = 640_000_000

# What the read-ahead thread may hold in decoded frames and read messages before the main thread takes them
# (besides its item count, --prefetch): a 3840x2160 frame with its message; always at least one item.
READ_AHEAD_BYTES = 48 * MiB

# Frames being detected ahead of the main thread (pedlog.pipeline.detecting): two per detection worker keep each
# worker busy while the main thread tracks and writes (at 3840x2160, 25 MB each); and the chunks and messages to copy
# that wait behind them, besides the first.
AHEAD_FRAMES_PER_WORKER = 2
AHEAD_BYTES = 48 * MiB

# Frame pixels detected at once when --threads is not given (one frame per worker, each worker keeping its largest
# pyramid level's buffers: about 20 bytes a frame pixel, 170 MB at 3840x2160): two 4K frames, or 18 at 1280x720. A
# camera of unknown size counts as MAX_PIXELS.
DETECT_PIXELS = 2 * MAX_PIXELS

# Frames on their way to the rerun child process (queued in pedlog's process, besides their count), and JPEG / PNG
# bytes the rerun sink buffers between flushes (in the child, besides its frame count).
RERUN_QUEUE_BYTES = 32 * MiB
RERUN_BUFFER_BYTES = 32 * MiB

__all__ = [
    "AHEAD_BYTES", "AHEAD_FRAMES_PER_WORKER", "DETECT_PIXELS",
    "MAX_CHUNK_BYTES", "MAX_DECODE_BYTES", "MAX_HELD_MESSAGE_BYTES", "MAX_OUTPUT_CHUNK_BYTES", "MAX_PIXELS",
    "MAX_RECORD_BYTES", "MAX_SIDE", "READ_AHEAD_BYTES", "RERUN_BUFFER_BYTES", "RERUN_QUEUE_BYTES", "MiB",
]
