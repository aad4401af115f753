"""`pedlog bench`: build logs of realistic frames with pedestrians and print speed, time per stage and peak memory.

All figures of one table come from one run on one machine, so their ratios hold even on a shared, noisy machine:
end-to-end frames per second (and, on the same log, with decoding inline instead of on the read-ahead thread, and with
the first stage of the detector alone), seconds per frame for each stage (read and decode overlap the network when
they run ahead, so the stages then add up to more than the wall time), the ratio of end-to-end time to only reading
and decoding the same JPEGs (the floor), the extra cost of saving an .rrd (medians of alternating runs; rerun in its
child process, and in the pipeline's own for comparison), peak memory for a log and for one ten times longer, and how
fast the non-camera channels are copied compared with reading them. The same frames stored as H.264 video
(foxglove.CompressedVideo) are measured beside the JPEG log: their decode floor, end to end, and the ratio of the two.
The pipeline's stages are timed by this module's StageClock, which each benchmark run passes in (RunConfig.clock); a
plain `pedlog run` times nothing.

The frames come from the bundled sample log (real pedestrians, elevated camera), resized to each benchmark size; the logs
are written with pedlog.testing.logwriters (mcap_ros2) as JPEG CompressedImage + CameraInfo + /tf_static, and with
pedlog.testing.videologs (mcap_protobuf, x264 at its default quality) as video.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from pedlog.io import decode
from pedlog.io.source import LogSource
from pedlog.io.video import VideoDecoder
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import write_ros2
from pedlog.testing.videologs import write_video_protobuf
from pedlog.types import CameraModel, Transform

# Level cameras like a car's: KITTI's colour camera, and a 1280x720 camera with a 90 degree field of view.
SIZES = {
    "1242x375": (CameraModel(1242, 375, 707.0, 707.0, 621.0, 187.5, frame_id="cam"), 1.65),
    "1280x720": (CameraModel(1280, 720, 640.0, 640.0, 640.0, 360.0, frame_id="cam"), 1.5),
}
LEVEL_OPTICAL = (-0.5, 0.5, -0.5, 0.5)  # base_footprint -> optical frame (z forward, x right, y down)


class StageClock:
    """The pipeline's Clock (pedlog.pipeline.clock) for the benchmark: wall time per stage, and the loop's time.

    The stages are read, decode, detect, geometry, track, write, rerun and rerun_close; read and decode overlap the
    rest when they run ahead. The loop's figures are its wall time and the CPU time of the process (all its threads).
    """

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}
        self.loop_seconds: float | None = None
        self.loop_cpu_seconds: float | None = None

    def add(self, stage: str, seconds: float) -> None:
        """Charge `seconds` to `stage`."""
        self.totals[stage] = self.totals.get(stage, 0.0) + seconds

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        """Charge the wall time of the block to `stage`."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(stage, time.perf_counter() - t0)

    @contextlib.contextmanager
    def loop(self) -> Iterator[None]:
        """Measure the message loop's wall and CPU time."""
        t0, cpu0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.loop_seconds = time.perf_counter() - t0
            self.loop_cpu_seconds = time.process_time() - cpu0


def sample_frames() -> list[np.ndarray]:
    """Decode the bundled sample log's frames (RGB)."""
    dec = decode.MessageDecoder()
    out = []
    with LogSource(SAMPLE_LOG) as src:
        (cam,) = src.cameras()
        for schema, channel, message in src.topic_messages(cam.topic):
            obj = dec.decode(schema, channel, message.data)
            out.append(decode.frame_from(cam.kind, obj, channel.topic, message.log_time, message.publish_time, 0).image)
    return out


def _fit(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """Scale and centre-crop to w x h so people keep their proportions."""
    s = max(w / img.shape[1], h / img.shape[0])
    big = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_LINEAR)
    y0, x0 = (big.shape[0] - h) // 2, (big.shape[1] - w) // 2
    return big[y0 : y0 + h, x0 : x0 + w]


def build_log(path: Path, size: str, n: int, frames: list[np.ndarray]) -> None:
    """Write a JPEG camera log of n frames of one benchmark size (frames cycle forward and back)."""
    camera, height = SIZES[size]
    fitted = [_fit(f, camera.width, camera.height) for f in frames]
    cycle = fitted + fitted[-2:0:-1]

    def gen() -> Iterator[np.ndarray]:
        for i in range(n):
            yield cycle[i % len(cycle)]

    tf = Transform("base_footprint", "cam", (0.0, 0.0, height), LEVEL_OPTICAL, static=True)
    write_ros2(path, gen(), camera, topic="/cam/image_raw/compressed", camera_info_topic="/cam/camera_info",
               encoding="jpeg", fps=10.0, frame_id="cam", tf_static=tf, jpeg_quality=90, compression="none")


def build_video_log(path: Path, size: str, n: int, frames: list[np.ndarray]) -> None:
    """Write the same frames as build_log's as one H.264 foxglove.CompressedVideo stream (x264's defaults, 10 fps)."""
    camera, height = SIZES[size]
    fitted = [_fit(f, camera.width, camera.height) for f in frames]
    cycle = fitted + fitted[-2:0:-1]
    tf = Transform("base_footprint", "cam", (0.0, 0.0, height), LEVEL_OPTICAL, static=True)
    write_video_protobuf(path, (cycle[i % len(cycle)] for i in range(n)), camera, frame_id="cam", tf_static=tf,
                         fps=10.0)


def video_decode_floor(path: Path) -> float:
    """Return the seconds to read every packet of a video log and decode it to RGB pictures, and nothing else."""
    dec = decode.MessageDecoder()
    t0 = time.perf_counter()
    with LogSource(path) as src:
        (cam,) = src.cameras()
        video = VideoDecoder(cam.topic)
        for schema, channel, message in src.topic_messages(cam.topic):
            video.push(decode.video_packet_from(dec.decode(schema, channel, message.data), channel.topic,
                                                message.log_time, message.publish_time))
        video.flush()
    return time.perf_counter() - t0


def bench_video(tmp: Path, size: str, n: int, frames: list[np.ndarray], jpeg_log: Path) -> dict:
    """Measure the video copy of a benchmark log beside the JPEG one: its decode floor, end to end, their ratio."""
    log = tmp / f"{size}.video.mcap"
    build_video_log(log, size, n, frames)
    floor = video_decode_floor(log)
    run = _run_child(log, tmp / f"{size}.video.out.mcap")
    return {
        "frames": run["frames"],
        "fps": run["frames"] / run["seconds"],
        "decode_floor_fps": run["frames"] / floor,
        "end_to_end_over_decode_floor": run["seconds"] / floor,
        "ms_per_frame": {k: 1000 * v / max(run["frames"], 1) for k, v in sorted(run["stages"].items())},
        "log_bytes": log.stat().st_size,
        "jpeg_log_bytes": jpeg_log.stat().st_size,
        "peak_rss_mb": run["peak_rss_mb"],
    }


def decode_floor(path: Path) -> float:
    """Return the seconds to read and decode every image of a log, and nothing else."""
    dec = decode.MessageDecoder()
    t0 = time.perf_counter()
    with LogSource(path) as src:
        (cam,) = src.cameras()
        for schema, channel, message in src.topic_messages(cam.topic):
            decode.frame_from(cam.kind, dec.decode(schema, channel, message.data), channel.topic, message.log_time,
                              message.publish_time, 0)
    return time.perf_counter() - t0


def _run_child(
    log: Path,
    out: Path,
    *,
    rrd: bool = False,
    rrd_in_process: bool = False,
    max_frames: int | None = None,
    prefetch: int = 4,
    verifier: str | None = "auto",
) -> dict:
    """Run the pipeline in a fresh process (so peak memory is its own), timed by a StageClock; return its figures.

    'cpu' is the CPU seconds of that process and of its children (the rerun process, when it saved an .rrd): what the
    run cost in CPU, which the hypervisor's stolen time disturbs less than the wall time.

    The options are RunConfig's: save an .rrd beside `out` (from a child process, or from the pipeline's own with
    rrd_in_process), process at most max_frames, decode `prefetch` frames ahead (0: inline), and the verifier
    ("auto" or None: the first stage alone).
    """
    code = (
        "import json,resource,sys;from pathlib import Path;from pedlog.pipeline import RunConfig,run;"
        "from pedlog.tools.bench import StageClock;"
        "a=json.loads(sys.argv[1]);"
        "s=run(RunConfig(input=Path(a['log']),output=Path(a['out']),force=True,"
        "rerun_save=Path(a['rrd']) if a['rrd'] else None,rerun_in_process=a['in_process'],max_frames=a['max_frames'],"
        "prefetch=a['prefetch'],verifier=a['verifier'],clock=StageClock()));"
        "print(json.dumps({'seconds':s.seconds,'loop':s.loop_seconds,'loop_cpu':s.loop_cpu_seconds,'frames':sum(s.frames.values()),"
        "'stages':s.stage_seconds,'copied':s.messages_copied,"
        "'peak_rss_mb':resource.getrusage(resource.RUSAGE_SELF).ru_maxrss/1024,"
        "'cpu':sum(r.ru_utime+r.ru_stime for r in map(resource.getrusage,"
        "(resource.RUSAGE_SELF,resource.RUSAGE_CHILDREN)))}))"
    )
    args = {
        "log": str(log), "out": str(out), "rrd": str(out.with_suffix(".rrd")) if rrd or rrd_in_process else None,
        "in_process": rrd_in_process,
        "max_frames": max_frames, "prefetch": prefetch, "verifier": verifier,
    }
    res = subprocess.run([sys.executable, "-c", code, json.dumps(args)], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        msg = f"benchmark run failed: {res.stderr.strip().splitlines()[-1] if res.stderr.strip() else res.returncode}"
        raise RuntimeError(msg)
    return json.loads(res.stdout.strip().splitlines()[-1])


def _alternate(
    log: Path, tmp: Path, stem: str, repeat: int, *, in_process: bool = False
) -> tuple[list[tuple[dict, dict]], list[float], list[float]]:
    """Run the plain and the .rrd-saving pipeline on `log` `repeat` times in turn; return the pairs and their ratios.

    With in_process, each round also saves the .rrd from the pipeline's own process (the third list: its ratios to
    the same round's plain run; empty otherwise).
    """
    pairs, in_process_ratios = [], []
    for _ in range(max(1, repeat)):
        plain = _run_child(log, tmp / f"{stem}.out.mcap")
        pairs.append((plain, _run_child(log, tmp / f"{stem}.rrd.mcap", rrd=True)))
        if in_process:
            same = _run_child(log, tmp / f"{stem}.rrd-in.mcap", rrd_in_process=True)
            in_process_ratios.append(same["seconds"] / plain["seconds"] - 1.0)
    return pairs, [r["seconds"] / p["seconds"] - 1.0 for p, r in pairs], in_process_ratios


def _cpu_ratios(pairs: list[tuple[dict, dict]]) -> list[float]:
    """The .rrd runs' extra CPU time (all processes of the run) over the plain runs', per pair."""
    return [r["cpu"] / p["cpu"] - 1.0 for p, r in pairs]


def _median_pair(pairs: list[tuple[dict, dict]]) -> tuple[dict, dict]:
    """The pair whose plain run is the median one."""
    return sorted(pairs, key=lambda pr: pr[0]["seconds"])[len(pairs) // 2]


def rrd_cost_split(short: list[tuple[dict, dict]], long: list[tuple[dict, dict]]) -> tuple[float, float]:
    """Split the .rrd's extra time into a fixed part (s) and a part per frame (s), from a short and a long log.

    extra(n) = fixed + per_frame * n, solved from the median extra seconds of each log's pairs. Rerun's imports and
    its first blueprint are paid once per process; a log ten times longer shows what is paid per frame.
    """
    n_s, n_l = short[0][0]["frames"], long[0][0]["frames"]
    extra_s = float(np.median([r["seconds"] - p["seconds"] for p, r in short]))
    extra_l = float(np.median([r["seconds"] - p["seconds"] for p, r in long]))
    if n_l <= n_s:
        return math.nan, math.nan
    per_frame = (extra_l - extra_s) / (n_l - n_s)
    return extra_s - per_frame * n_s, per_frame


def bench_size(
    tmp: Path, size: str, n: int, frames: list[np.ndarray], long_factor: int, repeat: int = 3, long_repeat: int = 1
) -> dict:
    """Measure one benchmark size; return its figures.

    The plain run and the run that also saves an .rrd alternate `repeat` times: fps is the median plain run's, and the
    .rrd's cost the median of the pairs' ratios (on a shared machine one pair can be off by tens of points). On the
    log `long_factor` times longer they alternate `long_repeat` times, and the two logs split the .rrd's cost into
    a fixed part and a part per frame.
    """
    log = tmp / f"{size}.mcap"
    build_log(log, size, n, frames)
    floor = decode_floor(log)
    pairs, ratios, in_process_ratios = _alternate(log, tmp, size, repeat, in_process=True)
    plain, rrd = _median_pair(pairs)
    # The same log decoded inline (no read-ahead thread) and detected by the first stage alone: what each costs.
    inline = _run_child(log, tmp / f"{size}.inline.mcap", prefetch=0)
    one_stage = _run_child(log, tmp / f"{size}.one.mcap", verifier=None)
    result = {
        "size": size,
        "frames": plain["frames"],
        "fps": plain["frames"] / plain["seconds"],
        # Stages of the plain run, and the rerun stage of the run that saved an .rrd.
        "ms_per_frame": {
            **{k: 1000 * v / plain["frames"] for k, v in sorted(plain["stages"].items())},
            **{k: 1000 * rrd["stages"].get(k, 0.0) / max(rrd["frames"], 1) for k in ("rerun", "rerun_close")},
        },
        "end_to_end_over_decode_floor": plain["seconds"] / floor,
        "decode_floor_fps": plain["frames"] / floor,
        "rrd_extra_cost": float(np.median(ratios)),
        "rrd_extra_cost_runs": ratios,
        "rrd_extra_cpu": float(np.median(_cpu_ratios(pairs))),
        "rrd_extra_cpu_runs": _cpu_ratios(pairs),
        # The same, with the same sink in the pipeline's own process (--rerun-in-process): what the child saves.
        "rrd_in_process_extra_cost": float(np.median(in_process_ratios)),
        "rrd_in_process_extra_cost_runs": in_process_ratios,
        "fps_runs": [p["frames"] / p["seconds"] for p, _ in pairs],
        "fps_decoding_inline": inline["frames"] / inline["seconds"],
        "fps_first_stage_only": one_stage["frames"] / one_stage["seconds"],
        "ms_per_frame_first_stage_only": {k: 1000 * v / one_stage["frames"] for k, v in sorted(one_stage["stages"].items())},
        "peak_rss_mb": plain["peak_rss_mb"],
        # The same frames stored as H.264 video (foxglove.CompressedVideo): the decode floor and end to end.
        "video": bench_video(tmp, size, n, frames, log),
    }
    if long_factor > 1:
        long_log = tmp / f"{size}-long.mcap"
        build_log(long_log, size, n * long_factor, frames)
        # The .rrd's cost on the long log too: start-up costs (rerun's imports, the blueprint) weigh less there.
        long_pairs, long_ratios, _ = _alternate(long_log, tmp, f"{size}-long", long_repeat)
        long, _ = _median_pair(long_pairs)
        result["long_frames"] = long["frames"]
        result["long_fps"] = long["frames"] / long["seconds"]
        result["long_peak_rss_mb"] = max(p["peak_rss_mb"] for p, _ in long_pairs)
        result["long_rrd_extra_cost"] = float(np.median(long_ratios))
        result["long_rrd_extra_cost_runs"] = long_ratios
        fixed, per_frame = rrd_cost_split(pairs, long_pairs)
        result["rrd_fixed_s"] = fixed
        result["rrd_ms_per_frame"] = 1000 * per_frame
        result["rrd_per_frame_share"] = per_frame / (long["seconds"] / long["frames"])
        # Copying without processing: every message read and written, no frame processed. Only the copying itself:
        # the message loop's wall time, without start-up (imports, model load) and finishing. Both are short (a
        # fraction of a second), so each is the fastest of three tries.
        # Writing can wait on the disk while reading comes from the page cache, so the CPU time is given too: what
        # the copying itself costs, whatever the disk does.
        loops, cpus, reads, read_cpus = [], [], [], []
        for _ in range(3):
            copy = _run_child(long_log, tmp / f"{size}-copy.mcap", max_frames=0)
            loops.append(copy["loop"])
            cpus.append(copy["loop_cpu"])
            t0, c0 = time.perf_counter(), time.process_time()
            with LogSource(long_log) as src:
                nread = sum(1 for _ in src.messages())
            reads.append(time.perf_counter() - t0)
            read_cpus.append(time.process_time() - c0)
        result["copy_over_read"] = min(loops) / min(reads)
        result["copy_over_read_cpu"] = min(cpus) / min(read_cpus)
        result["copy_messages"] = nread
    return result


def small_message_copy(tmp: Path, n: int = 100_000) -> tuple[float, float]:
    """Return copy time over read time for a log of n small JSON messages (an IMU-like channel), in-process.

    Two figures: copying its chunks verbatim (what `pedlog run` does with an indexed log) and message by message (what
    it does with an unindexed one, or when asked for another compression).
    """
    from mcap.writer import Writer

    from pedlog.io.sink import OutputLog
    from pedlog.io.source import RawChunk

    src = tmp / "small.mcap"
    with src.open("wb") as f:
        w = Writer(f)
        w.start(profile="", library="pedlog-bench")
        cid = w.register_channel("/imu", "json", w.register_schema("imu", "jsonschema", b"{}"))
        for i in range(n):
            w.add_message(cid, i * 1000, json.dumps({"seq": i, "accel": [0.1, 0.2, 9.8]}).encode(), i * 1000, i)
        w.finish()

    def read() -> None:
        with LogSource(src) as s:
            for _ in s.messages():
                pass

    def verbatim() -> None:
        with LogSource(src) as s, OutputLog(tmp / "small.verbatim.mcap", force=True) as out:
            out.declare_input(*s.declared_records())
            for item in s.messages_and_chunks():
                if isinstance(item, RawChunk):
                    out.copy_chunk(item)

    def per_message() -> None:
        with LogSource(src) as s, OutputLog(tmp / "small.out.mcap", force=True) as out:
            for schema, channel, message in s.messages():
                out.copy_message(channel, message, schema)

    best: dict[str, float] = {}
    for _ in range(3):  # interleaved, fastest of three each
        for name, fn in (("read", read), ("verbatim", verbatim), ("per_message", per_message)):
            t0 = time.perf_counter()
            fn()
            best[name] = min(best.get(name, float("inf")), time.perf_counter() - t0)
    return best["verbatim"] / best["read"], best["per_message"] / best["read"]


def format_report(results: list[dict], machine: str) -> str:
    """Return a readable table of the figures."""
    lines = [f"machine: {machine}", ""]
    stages = sorted({k for r in results for k in r["ms_per_frame"]})
    head = [
        "size", "frames", "fps", "fps inline decode", "fps 1st stage only", "x floor", "rrd +%", "rrd in-process +%",
        "peak MB",
        "long log", "long peak MB", "long rrd +%", "copy/read", "copy/read CPU",
    ] + [f"{s} ms" for s in stages]
    lines.append(" | ".join(head))
    lines.append(" | ".join("---" for _ in head))
    for r in results:
        row = [
            r["size"], str(r["frames"]), f"{r['fps']:.1f}", f"{r['fps_decoding_inline']:.1f}",
            f"{r['fps_first_stage_only']:.1f}", f"{r['end_to_end_over_decode_floor']:.2f}",
            f"{100 * r['rrd_extra_cost']:.0f}", f"{100 * r['rrd_in_process_extra_cost']:.0f}",
            f"{r['peak_rss_mb']:.0f}", str(r.get("long_frames", "-")),
            f"{r.get('long_peak_rss_mb', float('nan')):.0f}", f"{100 * r.get('long_rrd_extra_cost', float('nan')):.0f}",
            f"{r.get('copy_over_read', float('nan')):.2f}", f"{r.get('copy_over_read_cpu', float('nan')):.2f}",
        ] + [f"{r['ms_per_frame'].get(s, 0.0):.2f}" for s in stages]
        lines.append(" | ".join(row))
    return "\n".join(lines)


def machine_description() -> str:
    """Describe this machine in one line."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def run_bench(
    n_frames: int, sizes: list[str], long_factor: int, repeat: int, long_repeat: int, json_path: Path | None
) -> int:
    """Run the benchmark on generated logs of each size, print the report (and write it as JSON); return 0."""
    frames = sample_frames()
    with tempfile.TemporaryDirectory(prefix="pedlog-bench-") as tmp:
        results = [
            bench_size(Path(tmp), s, n_frames, frames, long_factor, repeat, long_repeat)
            for s in sizes
        ]
        small = small_message_copy(Path(tmp))
    report = format_report(results, machine_description())
    print(report)
    for r in results:
        runs = ", ".join(f"{100 * x:+.0f}%" for x in r["rrd_extra_cost_runs"])
        fps = ", ".join(f"{x:.1f}" for x in r["fps_runs"])
        in_process = ", ".join(f"{100 * x:+.0f}%" for x in r["rrd_in_process_extra_cost_runs"])
        cpu = ", ".join(f"{100 * x:+.0f}%" for x in r["rrd_extra_cpu_runs"])
        print(f"{r['size']}: fps of the plain runs {fps}; .rrd cost per pair {runs}; with rerun in process {in_process}")
        print(f"{r['size']}: .rrd cost in CPU time (all processes) per pair {cpu}")
        if "rrd_fixed_s" in r:
            long_runs = ", ".join(f"{100 * x:+.0f}%" for x in r["long_rrd_extra_cost_runs"])
            print(
                f"{r['size']}: .rrd cost per pair on {r['long_frames']} frames {long_runs}; split over the two logs: "
                f"{r['rrd_fixed_s']:.2f} s once + {r['rrd_ms_per_frame']:.2f} ms a frame "
                f"({100 * r['rrd_per_frame_share']:.0f}% of a frame)"
            )
    for r in results:
        v = r["video"]
        print(
            f"{r['size']} as H.264 video ({v['log_bytes'] / 1e6:.1f} MB against {v['jpeg_log_bytes'] / 1e6:.1f} MB of "
            f"JPEG): {v['fps']:.1f} frames/s end to end (JPEG {r['fps']:.1f}), decode floor {v['decode_floor_fps']:.0f} "
            f"frames/s (JPEG {r['decode_floor_fps']:.0f}), end to end {v['end_to_end_over_decode_floor']:.2f}x the floor "
            f"(JPEG {r['end_to_end_over_decode_floor']:.2f}x), decode {v['ms_per_frame'].get('decode', 0.0):.2f} ms a frame"
        )
    print(
        f"\ncopying 100,000 small JSON messages takes {small[0]:.2f}x the time of reading them "
        f"({small[1]:.2f}x message by message)"
    )
    if json_path is not None:
        json_path.write_text(
            json.dumps({"machine": machine_description(), "results": results, "small_copy_over_read": small[0],
                        "small_copy_over_read_per_message": small[1]}, indent=2)
        )
    return 0
