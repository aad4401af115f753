"""`pedlog bench` runs end to end on a tiny log and prints every figure it promises."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pedlog.cli import main


def test_bench_prints_fps_stages_memory_and_ratios(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "bench.json"
    argv = ["bench", "--frames", "6", "--long-factor", "2", "--sizes", "1242x375", "--repeat", "2", "--long-repeat", "2"]
    argv += ["--json", str(out)]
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
    assert len(r["rrd_in_process_extra_cost_runs"]) == 2 and "with rerun in process" in text
    assert "fps of the plain runs" in text and "small_copy_over_read_per_message" in figures
    assert len(r["long_rrd_extra_cost_runs"]) == 2 and "s once +" in text
    assert all(isinstance(r[k], float) for k in ("rrd_fixed_s", "rrd_ms_per_frame", "rrd_per_frame_share"))
    v = r["video"]  # the same frames as H.264 video, beside the JPEG log
    assert v["frames"] == 6 and v["fps"] > 0 and v["decode_floor_fps"] > 0 and v["end_to_end_over_decode_floor"] > 1.0
    assert 0 < v["log_bytes"] < v["jpeg_log_bytes"] and v["ms_per_frame"]["decode"] > 0
    assert "1242x375 as H.264 video" in text and "x the floor" in text


def test_rrd_cost_split_recovers_a_fixed_and_a_per_frame_cost() -> None:
    from pedlog.tools.bench import rrd_cost_split

    def pair(frames: int, plain_s: float) -> tuple[dict, dict]:
        return {"frames": frames, "seconds": plain_s}, {"frames": frames, "seconds": plain_s + 0.6 + 0.001 * frames}

    fixed, per_frame = rrd_cost_split([pair(200, 4.0), pair(200, 4.2)], [pair(2000, 38.0)])
    assert fixed == pytest.approx(0.6) and per_frame == pytest.approx(0.001)
