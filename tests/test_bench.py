"""`pedlog bench` runs end to end on tiny logs and computes every figure it promises (nothing here is timed)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pedlog.cli import main

pytestmark = pytest.mark.usefixtures("shipped_model")


def test_quick_bench_reports_ratios_to_the_floor_first_frame_stage_shares_and_rrd_cost(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "bench.json"
    argv = ["bench", "--quick", "--sizes", "1242x375", "--repeat", "2", "--long-factor", "2", "--diagnostics"]
    assert main([*argv, "--json", str(out)]) == 0
    text = capsys.readouterr().out
    figures = json.loads(out.read_text())
    assert figures["frames"] == 6 and figures["repeat"] == 2 and len(figures["load_average"]["start"]) == 3
    one, rig = figures["results"]
    assert (one["name"], one["frames"]) == ("1242x375", 6)
    assert (rig["name"], rig["cameras"], rig["frames_per_camera"], rig["frames"]) == ("6x1280x720", 6, 2, 12)
    for r in (one, rig):
        # Each round's ratios come from that round's own figures; the headline is their median.
        for key in ("decode_floor_runs", "imdecode_floor_runs", "whole_runs", "loop_runs", "first_frame_runs"):
            assert len(r[key]) == 2 and all(v > 0 for v in r[key]), key
        for i in range(2):
            assert r["whole_over_floor_runs"][i] == pytest.approx(r["whole_runs"][i] / r["decode_floor_runs"][i])
            assert r["loop_over_floor_runs"][i] == pytest.approx(r["loop_runs"][i] / r["decode_floor_runs"][i])
            assert r["whole_over_imdecode_floor_runs"][i] == pytest.approx(r["whole_runs"][i] / r["imdecode_floor_runs"][i])
            # The loop and the first frame lie inside the whole process.
            assert r["loop_runs"][i] < r["whole_runs"][i] and r["first_frame_runs"][i] < r["whole_runs"][i]
        assert r["whole_over_floor"] == pytest.approx(sum(r["whole_over_floor_runs"]) / 2)  # the median of two
        # What 3x the floor leaves the loop a frame, once the time outside the loop is taken from it.
        for i in range(2):
            outside = r["whole_runs"][i] - r["loop_runs"][i]
            want = 1000 * (3.0 * r["decode_floor_runs"][i] - outside) / r["frames"]
            assert r["target_loop_ms_per_frame_runs"][i] == pytest.approx(want)
        assert r["target_loop_ms_per_frame"] == pytest.approx(sum(r["target_loop_ms_per_frame_runs"]) / 2)
        assert r["loop_ms_per_frame"] == pytest.approx(1000 * sum(r["loop_runs"]) / 2 / r["frames"])
        assert r["whole_over_floor"] > r["loop_over_floor"] > 1.0
        # detect is the workers' own time: with two of them it can pass 100% of the loop.
        assert r["stage_share_pct"]["detect"] > 0 and {"read", "decode", "write"} <= set(r["stage_share_pct"])
        assert r["ms_per_frame"]["detect"] > 0 and r["clocked_loop_s"] > 0
        assert 50 < r["peak_rss_mb"] < 1024
    # The networks' own time on the one-camera log, and the lowest ratio a pipeline around them could reach.
    assert len(one["network_s_runs"]) == 2 and all(s > 0 for s in one["network_s_runs"]) and one["cores"] >= 1
    for i in range(2):
        want = (one["decode_floor_runs"][i] + one["network_s_runs"][i]) / (one["cores"] * one["decode_floor_runs"][i])
        assert one["network_bound_over_floor_runs"][i] == pytest.approx(want)
        # The start-up floor runs before any frame, on one core's clock, and adds its share of the floor.
        start = one["startup_floor_runs"][i] / one["decode_floor_runs"][i]
        assert one["network_startup_bound_over_floor_runs"][i] == pytest.approx(want + start)
    # A process that only imports the libraries and opens both sessions still takes a measurable time.
    assert all(0.05 < s < 30 for s in one["startup_floor_runs"])
    assert one["network_ms_per_frame"] == pytest.approx(1000 * sum(one["network_s_runs"]) / 2 / one["frames"])
    assert "network_s_runs" not in rig  # the bound is taken for the one-camera logs, whose sizes the targets name
    assert len(one["rrd_extra_cost_runs"]) == len(one["rrd_extra_cpu_runs"]) == 2 and "rrd_extra_cost" not in rig
    assert one["rrd_extra_cost"] == pytest.approx(sum(one["rrd_extra_cost_runs"]) / 2)
    # --long-factor 2: the long log's memory and .rrd cost, and copying against reading.
    assert one["long_frames"] == 12 and 50 < one["long_peak_rss_mb"] < 1024 and len(one["long_rrd_extra_cost_runs"]) == 1
    assert all(isinstance(one[k], float) for k in ("rrd_fixed_s", "rrd_ms_per_frame", "rrd_per_frame_share"))
    assert one["copy_over_read"] > 0 and one["copy_over_read_cpu"] > 0 and figures["small_copy_over_read"] > 0
    # --diagnostics: the other ways to run the same log, and the same frames as H.264 video.
    d, v = one["diagnostics"], one["video"]
    assert min(d["fps_pipeline"], d["fps_decoding_inline"], d["fps_first_stage_only"]) > 0
    assert v["frames"] == 6 and v["whole_over_floor"] > 1.0 and 0 < v["log_bytes"] < v["jpeg_log_bytes"]
    assert v["decode_floor_ms_per_frame"] > 0
    for line in ("whole run against the decode floor", "6x1280x720, each round: whole / floor", "saving an .rrd as well",
                 "stage shares:", "can add up to more than 100%", "issue 19's targets: whole_over_floor",
                 "1242x375: 3x the floor leaves the loop", "1242x375: the shipped networks alone take",
                 "1242x375 as H.264 video", "s once +",
                 "copying 100,000 small JSON messages"):
        assert line in text, line


def test_quick_settings_match_the_tools() -> None:
    from pedlog.cli import bench as cli_bench
    from pedlog.tools import bench

    assert cli_bench.QUICK == bench.QUICK


def test_stage_shares_are_percent_of_the_loop() -> None:
    from pedlog.tools.bench import stage_shares

    shares = stage_shares({"loop": 2.0, "stages": {"detect": 1.5, "decode": 0.5, "read": 0.1}})
    assert shares == pytest.approx({"decode": 25.0, "detect": 75.0, "read": 5.0})


def test_rrd_cost_split_recovers_a_fixed_and_a_per_frame_cost() -> None:
    from pedlog.tools.bench import rrd_cost_split

    def pair(frames: int, plain_s: float) -> tuple[dict, dict]:
        return {"frames": frames, "seconds": plain_s}, {"frames": frames, "seconds": plain_s + 0.6 + 0.001 * frames}

    fixed, per_frame = rrd_cost_split([pair(200, 4.0), pair(200, 4.2)], [pair(2000, 38.0)])
    assert fixed == pytest.approx(0.6) and per_frame == pytest.approx(0.001)


def test_network_bound_is_the_decode_and_the_networks_spread_over_the_cores() -> None:
    from pedlog.tools.bench import network_bound

    # 1 s of decoding and 5 s of networks on 2 cores take at least 3 s: three times the floor.
    assert network_bound(1.0, 5.0, 2) == pytest.approx(3.0)
    assert network_bound(0.5, 0.0, 1) == pytest.approx(1.0)  # nothing but the decode, on one core: the floor itself
    assert network_bound(1.0, 1.0, 0) == pytest.approx(2.0)  # no core reported: counted as one
    # Start-up comes before the first frame, so it is not spread: 0.5 s of it on a 1 s floor adds 0.5x.
    assert network_bound(1.0, 5.0, 2, 0.5) == pytest.approx(3.5)


def test_startup_floor_imports_and_opens_the_shipped_sessions(monkeypatch: pytest.MonkeyPatch) -> None:
    from pedlog.tools import bench

    assert 0.05 < bench.startup_floor() < 30
    # A floor whose process fails (a model that does not open, say) is an error, not a small number.
    monkeypatch.setattr(bench, "_STARTUP_FLOOR_CODE", "import onnxruntime as ort; ort.InferenceSession(b'not a model')")
    with pytest.raises(RuntimeError, match="start-up floor failed"):
        bench.startup_floor()
