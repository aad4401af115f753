"""Read a log's camera images in order, decoded to RGB: for tools that look at pixels, not for the pipeline.

The pipeline reads through pedlog.pipeline.stream (prefetch, several cameras, damage reporting, video); evaluations
and the bench need only "every image of one camera", which this gives for image and compressed-image channels.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pedlog.errors import InputError
from pedlog.io import decode
from pedlog.io.source import LogSource


def camera_images(path: Path, topic: str | None = None) -> Iterator[np.ndarray]:
    """Yield the (H, W, 3) uint8 RGB images of one camera channel of an MCAP log, in log order.

    `topic` picks the camera; None takes the log's only one. A video channel is refused (decode it with `pedlog run`).
    """
    dec = decode.MessageDecoder()
    with LogSource(path) as src:
        cams = src.cameras([topic] if topic else None)
        if len(cams) != 1:
            names = ", ".join(c.topic for c in cams) or "none"
            msg = f"{path}: give the camera's topic (the log's image channels: {names})"
            raise InputError(msg)
        cam = cams[0]
        if cam.kind == decode.ChannelKind.COMPRESSED_VIDEO:
            msg = f"{path}: {cam.topic} is a video channel; this tool reads image channels only"
            raise InputError(msg)
        for i, (schema, channel, message) in enumerate(src.topic_messages(cam.topic)):
            obj = dec.decode(schema, channel, message.data)
            yield decode.frame_from(cam.kind, obj, channel.topic, message.log_time, message.publish_time, i).image
