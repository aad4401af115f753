"""`pedlog bench` runs end to end on a tiny log and prints every figure it promises."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pedlog.cli import main


def test_bench_prints_fps_stages_memory_and_ratios(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "bench.json"
    argv = ["bench", "--frames", "6", "--long-factor", "2", "--sizes", "1242x375", "--repeat", "2", "--json", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "1242x375" in text and "copying 100,000 small JSON messages" in text
    figures = json.loads(out.read_text())
    (r,) = figures["results"]
    assert r["frames"] == 6 and r["long_frames"] == 12
    assert r["fps"] > 0 and r["end_to_end_over_decode_floor"] > 1.0
    assert {"read", "decode", "detect", "geometry", "track", "write"} <= set(r["ms_per_frame"])
    assert 0 < r["peak_rss_mb"] < 4096 and r["copy_over_read"] > 0 and figures["small_copy_over_read"] > 0
    assert r["copy_over_read_cpu"] > 0
    assert len(r["rrd_extra_cost_runs"]) == len(r["fps_runs"]) == 2
    assert r["rrd_extra_cost"] == pytest.approx(sum(r["rrd_extra_cost_runs"]) / 2)  # the median of two
    assert "fps of the plain runs" in text and "small_copy_over_read_per_message" in figures
