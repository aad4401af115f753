"""mcap's private Writer state that pedlog.io.sink relies on: still there, and still of the kind sink uses.

sink's _FastWriter reaches into mcap's Writer through name-mangled attributes (pyproject pins mcap below 1.7 for them).
Where one is missing it falls back to mcap's own, slower code without verbatim chunk copying, so no other test would
fail on an mcap that changed them; this one does, naming the attribute, on a real Writer of the installed mcap.
"""

from __future__ import annotations

import collections
import inspect
import io
import re
from collections.abc import Callable
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, MessageIndex, Schema, Statistics
from mcap.writer import CompressionType, IndexType, Writer

from pedlog.io import sink

MCAP = version("mcap")
CHUNK_SIZE = 12345
Check = Callable[[Any, io.BytesIO], bool]


def _no_arg_method(v: Any, _out: io.BytesIO) -> bool:
    return inspect.ismethod(v) and not inspect.signature(v).parameters


def _one_arg_method(v: Any, _out: io.BytesIO) -> bool:
    return inspect.ismethod(v) and len(inspect.signature(v).parameters) == 1


def _int(v: Any, _out: io.BytesIO) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# Each private of Writer that pedlog.io.sink uses: what sink uses it as, and how to tell. The Writer is built by
# `writer()` below: chunked, lz4, CRCs on and data CRCs off, chunk size CHUNK_SIZE, one schema, channel and message.
WRITER_STATE: dict[str, tuple[str, Check]] = {
    "_Writer__statistics": (
        "an mcap.records.Statistics counting the message added, whose channel_message_counts is a defaultdict(int)",
        lambda v, _: isinstance(v, Statistics) and v.message_count == 1
        and isinstance(v.channel_message_counts, collections.defaultdict)
        and v.channel_message_counts.default_factory is int,
    ),
    "_Writer__chunk_builder": ("mcap's ChunkBuilder (its state: CHUNK_BUILDER_STATE)", lambda v, _: v is not None),
    "_Writer__chunk_size": ("the int chunk size given to Writer()", lambda v, _: v == CHUNK_SIZE and _int(v, _)),
    "_Writer__stream": ("the output stream given to Writer() itself", lambda v, out: v is out),
    "_Writer__record_builder": ("an mcap.data_stream.RecordBuilder", lambda v, _: isinstance(v, RecordBuilder)),
    "_Writer__compression": ("the CompressionType given to Writer()", lambda v, _: v is CompressionType.LZ4),
    "_Writer__enable_crcs": ("the bool enable_crcs given to Writer()", lambda v, _: v is True),
    "_Writer__enable_data_crcs": ("the bool enable_data_crcs given to Writer()", lambda v, _: v is False),
    "_Writer__index_types": ("the IndexType given to Writer()", lambda v, _: isinstance(v, IndexType) and v == IndexType.ALL),
    "_Writer__chunk_indices": ("a list of ChunkIndex (empty before any chunk is written)", lambda v, _: v == []),
    "_Writer__schemas": (
        "a dict of schema id -> mcap.records.Schema",
        lambda v, _: isinstance(v, dict) and list(v) == [1] and isinstance(v[1], Schema),
    ),
    "_Writer__channels": (
        "a dict of channel id -> mcap.records.Channel",
        lambda v, _: isinstance(v, dict) and list(v) == [1] and isinstance(v[1], Channel),
    ),
    "_Writer__flush": ("a method taking no arguments that writes the record builder out", _no_arg_method),
    "_Writer__finalize_chunk": ("a method taking no arguments (sink overrides it)", _no_arg_method),
}

# The chunk builder's state that sink's add_message and _Writer__finalize_chunk read and reset.
CHUNK_BUILDER_STATE: dict[str, tuple[str, Check]] = {
    "record_writer": ("an mcap.data_stream.RecordBuilder", lambda v, _: isinstance(v, RecordBuilder)),
    "num_messages": ("the int count of messages in the open chunk (1)", lambda v, _: v == 1 and _int(v, _)),
    "message_start_time": ("the int log time of the chunk's first message", lambda v, _: v == 10 and _int(v, _)),
    "message_end_time": ("the int log time of the chunk's last message", lambda v, _: v == 10 and _int(v, _)),
    "message_indices": (
        "a dict of channel id -> mcap.records.MessageIndex",
        lambda v, _: isinstance(v, dict) and isinstance(v.get(1), MessageIndex) and v[1].records == [(10, v[1].records[0][1])],
    ),
    "add_schema": ("a method taking the Schema to write into the chunk", _one_arg_method),
    "add_channel": ("a method taking the Channel to write into the chunk", _one_arg_method),
}


def _fail(where: str, name: str, problem: str) -> None:
    pytest.fail(
        f"mcap {MCAP}: {where}.{name} {problem}. pedlog.io.sink (_FastWriter) relies on it: check pedlog.io.sink against "
        "this mcap version (and mcap's pin in pyproject.toml)",
        pytrace=False,
    )


def writer() -> tuple[Writer, io.BytesIO]:
    """Return a real mcap Writer, started, with one schema, one channel and one message in its open chunk."""
    out = io.BytesIO()
    w = Writer(
        out, chunk_size=CHUNK_SIZE, compression=CompressionType.LZ4, index_types=IndexType.ALL, use_chunking=True,
        enable_crcs=True, enable_data_crcs=False,
    )
    w.start(profile="", library="test")
    sid = w.register_schema("s", "jsonschema", b"{}")
    cid = w.register_channel("/t", "json", sid)
    w.add_message(cid, log_time=10, data=b"{}", publish_time=10)
    return w, out


def _check(where: str, obj: object, out: io.BytesIO, name: str, table: dict[str, tuple[str, Check]]) -> None:
    what, ok = table[name]
    if not hasattr(obj, name):
        _fail(where, name, f"is missing (sink uses it as {what})")
    value = getattr(obj, name)
    if not ok(value, out):
        _fail(where, name, f"is now {type(value).__name__} {value!r:.80}, not {what}")


@pytest.mark.parametrize("name", sorted(WRITER_STATE))
def test_writer_private_state_is_there(name: str) -> None:
    """Check each private of Writer that sink uses exists on a real Writer and is of the kind sink uses."""
    w, out = writer()
    _check("Writer", w, out, name, WRITER_STATE)


@pytest.mark.parametrize("name", sorted(CHUNK_BUILDER_STATE))
def test_chunk_builder_state_is_there(name: str) -> None:
    """Check the Writer's chunk builder has what sink's fast add_message and chunk writing use."""
    w, out = writer()
    _check("Writer._Writer__chunk_builder", w._Writer__chunk_builder, out, name, CHUNK_BUILDER_STATE)


def test_record_builder_keeps_its_bytes_in_a_bytesio() -> None:
    """Check RecordBuilder writes into `_buffer`, a BytesIO whose position is `count`: sink writes and swaps it."""
    rb = writer()[0]._Writer__chunk_builder.record_writer
    buf = getattr(rb, "_buffer", None)
    if not isinstance(buf, io.BytesIO):
        problem = "is missing" if buf is None else f"is {type(buf).__name__}"
        _fail("RecordBuilder", "_buffer", f"{problem}, not the io.BytesIO that the records are written into")
    before = rb.count
    rb.write(b"abc")
    if not (rb.count == buf.tell() == before + 3 and rb._buffer is buf):
        _fail("RecordBuilder", "_buffer", "no longer holds what write() writes at position count")


def test_writer_calls_finalize_chunk_by_its_mangled_name() -> None:
    """Check Writer.finish and flush call `self.__finalize_chunk`, so that they run _FastWriter's override."""
    for method in (Writer.finish, Writer.flush):
        if sink.FINALIZE_CHUNK not in method.__code__.co_names:
            _fail("Writer", method.__name__, f"no longer calls {sink.FINALIZE_CHUNK}, which _FastWriter overrides")
    if not inspect.isfunction(vars(Writer).get(sink.FINALIZE_CHUNK)):
        _fail("Writer", sink.FINALIZE_CHUNK, "is not a method defined on Writer (sink falls back to Writer's own)")


def test_this_table_covers_every_private_sink_uses() -> None:
    """Check every `_Writer__` name in sink.py, and every name sink checks for, is checked here, and the reverse."""
    used = set(re.findall(r"_Writer__\w+", Path(sink.__file__).read_text(encoding="utf-8")))
    declared = {*sink.MESSAGE_STATE, *sink.CHUNK_STATE, sink.FINALIZE_CHUNK}
    missing = sorted((used | declared) - set(WRITER_STATE))
    assert not missing, f"pedlog.io.sink uses {missing} of mcap's Writer: add them to WRITER_STATE in this test"
    unchecked = sorted(used - declared)
    assert not unchecked, f"pedlog.io.sink uses {unchecked} without checking for them: add them to MESSAGE_STATE or CHUNK_STATE"
    builder = sorted(set(sink.BUILDER_STATE) ^ set(CHUNK_BUILDER_STATE))
    assert not builder, f"pedlog.io.sink's BUILDER_STATE and CHUNK_BUILDER_STATE here differ in {builder}: make them agree"


def test_sink_takes_its_fast_paths_on_this_mcap() -> None:
    """Check _FastWriter finds all it needs on the installed mcap, so the copy runs the code the tests check."""
    w = sink._FastWriter(io.BytesIO())
    assert w._fast and w._fast_chunks, (
        f"mcap {MCAP}: pedlog.io.sink's _FastWriter falls back to mcap's own path; see the failures above"
    )
