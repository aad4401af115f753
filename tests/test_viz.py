"""viz: a few frames saved to an .rrd file, checked with the `rerun` CLI that rerun-sdk ships."""

from __future__ import annotations

import socket
import urllib.request
from pathlib import Path

import pytest

from pedlog.errors import OutputError, UsageError
from pedlog.review.viz import RerunSink, _entity
from rrd_helpers import TOPIC, chunks, frames, rerun_cli, run_cli


def test_saved_rrd_verifies_and_holds_the_entities(tmp_path: Path) -> None:
    rrd = tmp_path / "run.rrd"
    with RerunSink(save=rrd, thin=2) as sink:
        for fr, d in frames(5, jpeg=True):
            sink.log_frame(fr, d, fr.header_stamp)
    res = run_cli("rrd", "verify", str(rrd))
    assert res.returncode == 0, res.stdout + res.stderr
    listed = chunks(rrd)
    cam = "/" + _entity(TOPIC)
    images = [c for c in listed if c[1] == f"{cam}/image"]
    assert sum(rows for rows, _, _ in images) == 3  # thin=2: frames 0, 2, 4
    assert all("EncodedImage:blob" in cols and "EncodedImage:media_type" in cols for _, _, cols in images)
    peds = [c for c in listed if c[1] == f"{cam}/pedestrians"]
    # Boxes and keypoints every frame, also the empty ones (sent in columns); contexts in rows of their own.
    assert sum(rows for rows, _, cols in peds if "Boxes2D:half_sizes" in cols) == 5
    assert all("Points2D:positions" in cols for _, _, cols in peds if "Boxes2D:half_sizes" in cols)
    cols = " ".join(c for _, _, c in peds)
    for needed in ("Boxes2D:labels", "Points2D:keypoint_ids", "Points2D:class_ids", "AnnotationContext:context"):
        assert needed in cols
    entities = {e for _, e, _ in listed}
    assert {f"{cam}/range/track_3/measured", f"{cam}/range/track_3/smoothed", f"{cam}/ttc/track_3"} <= entities
    # Untracked detections get boxes but no range series.
    assert not any("track_-1" in e for e in entities)
    scalars = [rows for rows, e, c in listed if e == f"{cam}/range/track_3/smoothed" and "Scalars:scalars" in c]
    assert sum(scalars) == 3  # track 3 is in the frames with a pedestrian: 1, 2 and 4


def test_raw_pixels_when_not_compressed(tmp_path: Path) -> None:
    rrd = tmp_path / "raw.rrd"
    sink = RerunSink(save=rrd)
    for fr, d in frames(2, jpeg=False):
        sink.log_frame(fr, d, fr.log_time)
    sink.close()
    sink.close()  # closing twice is harmless
    assert run_cli("rrd", "verify", str(rrd)).returncode == 0
    images = [c for c in chunks(rrd) if c[1].endswith("/image")]
    assert sum(rows for rows, _, _ in images) == 2 and all("Image:buffer" in cols for _, _, cols in images)


def test_bad_arguments() -> None:
    with pytest.raises(UsageError, match="thin must be a whole number >= 1"):
        RerunSink(save=Path("x.rrd"), thin=0)
    with pytest.raises(UsageError, match="needs a destination"):
        RerunSink()
    with pytest.raises(OutputError, match="does not exist; create it"):
        RerunSink(save=Path("/nonexistent-folder-for-pedlog/run.rrd"))


def test_entity_paths() -> None:
    assert _entity("/cam/front/image_raw") == "cam/front/image_raw"
    assert _entity("/cam:1/img.jpg") == "cam_1/img_jpg"
    assert _entity("/") == "camera"


def free_ports(n: int) -> list[int]:
    """Return n distinct ports that are free on 127.0.0.1 now (held all at once while chosen, so they differ)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def serve_web_sink(attempts: int = 5) -> tuple[RerunSink, int, int]:
    """Return a web-serving RerunSink and its gRPC and web ports, choosing new ones when another process took one.

    RerunSink serves on the ports it is given and has no way to hand back one its server picked (port 0), so a port
    seen free here can be taken by another process before the server binds it; the sink then refuses with "cannot
    serve rerun on 127.0.0.1:PORT", and fresh ports are chosen. A sink that always refuses still fails the test.
    """
    for _ in range(attempts):
        grpc_port, web_port = free_ports(2)
        try:
            return RerunSink(serve_web=True, grpc_port=grpc_port, web_port=web_port), grpc_port, web_port
        except OutputError as err:
            if "cannot serve rerun on 127.0.0.1:" not in str(err):
                raise
            taken = err
    pytest.fail(f"no free pair of ports in {attempts} tries; the last: {taken}")


def test_serve_web_binds_localhost_and_stops_on_close() -> None:
    rerun_cli()
    sink, grpc_port, web_port = serve_web_sink()
    try:
        assert sink.web_url is not None and sink.web_url.startswith(f"http://127.0.0.1:{web_port}/?url=")
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=5) as page:
            assert page.status == 200
        fr, d = frames(2, jpeg=True)[1]
        sink.log_frame(fr, d, fr.log_time)
        # Our own server holds grpc_port now: a second one is refused, whatever else runs on the machine.
        with pytest.raises(OutputError, match=f"cannot serve rerun on 127.0.0.1:{grpc_port}"):
            RerunSink(serve_web=True, grpc_port=grpc_port, web_port=free_ports(1)[0])
    finally:
        sink.close()
    with pytest.raises(ConnectionRefusedError):  # the gRPC server is gone, not just busy
        socket.create_connection(("127.0.0.1", grpc_port), timeout=0.5).close()


def test_blob_column_is_one_arrow_array_rerun_takes_as_it_is() -> None:
    import rerun as rr

    from pedlog.review.viz import blob_column

    blobs = [b"\xff\xd8jpeg-one", b"", b"\x89PNG-two"]
    col = blob_column(blobs)
    # The fast path: rerun keeps an array of its own type (a list of bytes would be converted blob by blob).
    assert rr.components.BlobBatch(col).pa_array is col
    assert [bytes(x.as_py()) for x in col] == blobs
