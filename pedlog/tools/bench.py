"""`pedlog bench`: how close a whole `pedlog run` comes to only decoding the log's JPEGs (issue 19), and what it costs.

This machine's speed swings by about three times from hour to hour, so the figures that count are ratios taken within
one run: the wall time of a whole `pedlog run LOG -o OUT --camera-height H` process, launched as a user launches it
(`python -m pedlog`, start-up included, rerun off), over the decode floor, the seconds needed to read and decode the
same JPEGs once with OpenCV (pedlog's own reader and message decoder, then cv2.imdecode and the conversion to RGB, as
pedlog decoded them until session 13; it now decodes JPEGs with simplejpeg, a few per cent faster, and the floor stays
the issue's OpenCV one so that ratios compare across sessions). The pure `cv2.imdecode` of the JPEG bytes
held in memory is reported beside it, so that the two floors can be compared. Each round measures, for every size in
turn, the floors, the plain run and the run that also saves an .rrd, so that each ratio compares figures taken a few
seconds apart; the report gives the medians of the rounds and each round's figure.

From the plain run's summary (--summary-json) come the message loop's wall time (RunSummary.loop_seconds) and the time
to first frame, from the process's start to the first frame done (RunSummary.first_frame_seconds). The loop and the
whole run give what the 3x target leaves the loop a frame once the time outside it (start-up, exit) is taken off. The
share of each stage comes from one more run per log, in a child process timed by this module's StageClock
(RunConfig.clock): each stage's wall time as a part of the loop's. Read and decode run ahead on their own thread,
and stages run by parallel workers overlap, so the shares can add up to more than 100%.

Each round also times the shipped networks alone on every frame of each one-camera log (network_seconds: only the
time inside onnxruntime, one thread, as a pipeline worker runs them). With the floor they give the lowest ratio that
any pipeline running these networks on every frame could reach here, spread perfectly over the machine's cores with
no start-up (network_bound), and the same after the start-up floor (startup_floor: a process that only imports
OpenCV, numpy, mcap and onnxruntime and opens the two sessions, timed from launch to exit): where that lies above
the 3x target, only cheaper networks can meet it.

The logs: one camera at 1242x375 (KITTI's colour camera) and at 1280x720, and a six-camera 1280x720 rig like
nuScenes' (each camera its JPEG channel, its CameraInfo and its mounting on /tf_static), written with
pedlog.testing.logwriters (mcap_ros2). The frames come from the bundled sample log (real pedestrians), resized to each
size. Peak RSS is the largest resident set among the run's processes (pedlog.testing.processes).

Behind options: a log --long-factor times longer (peak memory flat in log length, the .rrd's cost split into a fixed
part and a part per frame, copying against reading), and --diagnostics (decoding inline, the detector's first stage
alone, rerun in the pipeline's own process, and the same frames stored as H.264 video).
"""

from __future__ import annotations

import contextlib
import functools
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

from pedlog.cores import available_cores
from pedlog.io import decode
from pedlog.io.images import camera_images
from pedlog.io.source import LogSource
from pedlog.io.video import VideoDecoder
from pedlog.perception import geometry
from pedlog.perception.detector import Detector
from pedlog.pipeline.clock import NoClock
from pedlog.sample import SAMPLE_LOG
from pedlog.testing.logwriters import RigCamera, write_ros2, write_ros2_rig
from pedlog.testing.processes import run_measured
from pedlog.testing.videologs import write_video_protobuf
from pedlog.types import CameraModel, Mounting, Transform

# Level cameras like a car's: KITTI's colour camera, and a 1280x720 camera with a 90 degree field of view.
SIZES = {
    "1242x375": (CameraModel(1242, 375, 707.0, 707.0, 621.0, 187.5, frame_id="cam"), 1.65),
    "1280x720": (CameraModel(1280, 720, 640.0, 640.0, 640.0, 360.0, frame_id="cam"), 1.5),
}
LEVEL_OPTICAL = (-0.5, 0.5, -0.5, 0.5)  # base_footprint -> optical frame (z forward, x right, y down)
# nuScenes' six cameras and their yaw (degrees, left of forward), here all 1280x720 at 1.5 m.
RIG = "6x1280x720"
RIG_CAMERAS = (
    ("CAM_FRONT", 0.0), ("CAM_FRONT_RIGHT", -55.0), ("CAM_BACK_RIGHT", -110.0),
    ("CAM_BACK", 180.0), ("CAM_BACK_LEFT", 110.0), ("CAM_FRONT_LEFT", 55.0),
)
RIG_HEIGHT = 1.5
QUICK = {"frames": 6, "rig_frames": 2, "repeat": 1}  # --quick: checks that every figure is computed; times nothing
# Issue 19's targets, each against its figure of the same run.
TARGETS = {"whole_over_floor": 3.0, "first_frame_s": 1.5, "rrd_extra_cost": 0.15, "peak_rss_mb": 1024.0}
STAGE_NOTE = (
    "stage shares: each stage's wall time (StageClock, one clocked run per log) as % of that run's loop wall time; "
    "read and decode run ahead on their own thread and parallel workers overlap, so the shares can add up to more "
    "than 100%"
)


class StageClock(NoClock):
    """The pipeline's Clock (pedlog.pipeline.clock) for the benchmark: wall time per stage, and the loop's time.

    The stages are read, decode, detect, geometry, track, write, rerun and rerun_close; read and decode overlap the
    rest when they run ahead. The loop's figures are its wall time and the CPU time of the process (all its threads);
    the first frame's time comes from NoClock.
    """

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


# -- the logs -------------------------------------------------------------------------------------------------------


def sample_frames() -> list[np.ndarray]:
    """Decode the bundled sample log's frames (RGB)."""
    return list(camera_images(SAMPLE_LOG))


def fit_frame(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """Scale and centre-crop to w x h so people keep their proportions."""
    s = max(w / img.shape[1], h / img.shape[0])
    big = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_LINEAR)
    y0, x0 = (big.shape[0] - h) // 2, (big.shape[1] - w) // 2
    return big[y0 : y0 + h, x0 : x0 + w]


def fitted_cycle(frames: list[np.ndarray], camera: CameraModel) -> list[np.ndarray]:
    """Return the frames fitted to the camera, forward and back (so that a long log has no jump)."""
    fitted = [fit_frame(f, camera.width, camera.height) for f in frames]
    return fitted + fitted[-2:0:-1]


def build_log(path: Path, size: str, n: int, frames: list[np.ndarray]) -> None:
    """Write a JPEG camera log of n frames of one benchmark size (frames cycle forward and back)."""
    camera, height = SIZES[size]
    cycle = fitted_cycle(frames, camera)
    tf = Transform("base_footprint", "cam", (0.0, 0.0, height), LEVEL_OPTICAL, static=True)
    write_ros2(path, (cycle[i % len(cycle)] for i in range(n)), camera, topic="/cam/image_raw/compressed",
               camera_info_topic="/cam/camera_info", encoding="jpeg", fps=10.0, frame_id="cam", tf_static=tf,
               jpeg_quality=90, compression="none")


def _yawed(q: tuple[float, float, float, float], yaw_deg: float) -> tuple[float, float, float, float]:
    """Return the rotation q turned by yaw_deg about the ground frame's vertical (quaternions x, y, z, w)."""
    s, c = math.sin(math.radians(yaw_deg) / 2), math.cos(math.radians(yaw_deg) / 2)
    x, y, z, w = q
    # (0, 0, s, c) * (x, y, z, w), Hamilton's product
    return (c * x - s * y, c * y + s * x, c * z + s * w, c * w - s * z)


def rig_cameras() -> list[RigCamera]:
    """Return the six-camera rig: nuScenes' cameras, each 1280x720, 1.5 m up, level, turned to its yaw."""
    base = SIZES["1280x720"][0]
    out = []
    for name, yaw in RIG_CAMERAS:
        cam = CameraModel(base.width, base.height, base.fx, base.fy, base.cx, base.cy, frame_id=name)
        mount = Transform("base_footprint", name, (0.0, 0.0, RIG_HEIGHT), _yawed(LEVEL_OPTICAL, yaw), static=True)
        out.append(RigCamera(name, cam, mount))
    return out


def build_rig_log(path: Path, n: int, frames: list[np.ndarray], *, compression: str = "none") -> None:
    """Write the six-camera rig's log: n frames a camera, each camera at its own place in the sample's cycle."""
    cams = rig_cameras()
    cycle = fitted_cycle(frames, cams[0].camera)
    offsets = [k * len(cycle) // len(cams) for k in range(len(cams))]
    shots = ([cycle[(i + o) % len(cycle)] for o in offsets] for i in range(n))
    write_ros2_rig(path, cams, shots, jpeg_quality=90, compression=compression)


def build_video_log(path: Path, size: str, n: int, frames: list[np.ndarray]) -> None:
    """Write the same frames as build_log's as one H.264 foxglove.CompressedVideo stream (x264's defaults, 10 fps)."""
    camera, height = SIZES[size]
    cycle = fitted_cycle(frames, camera)
    tf = Transform("base_footprint", "cam", (0.0, 0.0, height), LEVEL_OPTICAL, static=True)
    write_video_protobuf(path, (cycle[i % len(cycle)] for i in range(n)), camera, frame_id="cam", tf_static=tf,
                         fps=10.0)


# -- the floors -----------------------------------------------------------------------------------------------------


def decode_floor(path: Path) -> float:
    """Return the seconds to read every image of a log (every camera) and decode it with OpenCV, and nothing else.

    Issue 19's floor: pedlog's reader and message decoder, then cv2.imdecode and BGR -> RGB for the JPEGs (the bench's
    logs hold nothing else), as pedlog's own decoder did before it took simplejpeg.
    """
    dec = decode.MessageDecoder()
    t0 = time.perf_counter()
    with LogSource(path) as src:
        for cam in src.cameras():
            for schema, channel, message in src.topic_messages(cam.topic):
                obj = dec.decode(schema, channel, message.data)
                bgr = cv2.imdecode(np.frombuffer(obj.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
                cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return time.perf_counter() - t0


def jpeg_payloads(path: Path) -> list[bytes]:
    """Return the JPEG bytes of every camera message of a log (CompressedImage.data), in each camera's order."""
    dec = decode.MessageDecoder()
    out = []
    with LogSource(path) as src:
        for cam in src.cameras():
            for schema, channel, message in src.topic_messages(cam.topic):
                out.append(bytes(dec.decode(schema, channel, message.data).data))
    return out


def imdecode_floor(path: Path) -> float:
    """Return the seconds that cv2.imdecode alone takes on every JPEG of a log, held in memory beforehand."""
    payloads = [np.frombuffer(b, dtype=np.uint8) for b in jpeg_payloads(path)]
    t0 = time.perf_counter()
    for buf in payloads:
        cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return time.perf_counter() - t0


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


def network_seconds(path: Path, size: str) -> float:
    """Return the seconds the shipped networks spend inside onnxruntime detecting every frame of a one-camera log.

    The shipped cascade (first stage and verifier) on one onnxruntime thread, as each of the pipeline's workers runs
    it, with the bench mounting's level ground plane; the first frame is run once before counting (onnxruntime's
    first-run set-up). Only the networks' own calls count (Detector.network_seconds): not the decode, the pyramid's
    resizing or anything around them.
    """
    camera, height = SIZES[size]
    feet_rows = functools.partial(geometry.feet_rows, camera, Mounting(height))
    detector = Detector(threads=1)
    counted = 0.0
    for i, jpeg in enumerate(jpeg_payloads(path)):
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        if i == 0:
            detector.detect(rgb, feet_rows)
            counted = detector.network_seconds
        detector.detect(rgb, feet_rows)
    return detector.network_seconds - counted


# What any process that runs the shipped networks on JPEGs from an MCAP must do before its first frame: import its
# libraries and open the two onnxruntime sessions (pedlog's own imports, the log's index and the writer come on top).
_STARTUP_FLOOR_CODE = (
    "import cv2, numpy, mcap.reader, onnxruntime as ort;"
    "from pedlog.perception.contract import DEFAULT_VERIFIER_NAME, default_model_path;"
    "o = ort.SessionOptions(); o.intra_op_num_threads = 1;"
    "[ort.InferenceSession(default_model_path(n).read_bytes(), sess_options=o, providers=['CPUExecutionProvider'])"
    " for n in (default_model_path().name, DEFAULT_VERIFIER_NAME)]"
)


def startup_floor() -> float:
    """Return the wall seconds, launch to exit, of a Python process that only imports and opens the shipped networks.

    It imports OpenCV, numpy, mcap's reader and onnxruntime and opens the first stage's and the verifier's sessions:
    what no run of these networks can skip, whatever its own code does. (pedlog.perception.contract is imported for
    the models' paths; it imports nothing heavy.) Timed by run_measured, as the whole runs it is set against are.
    """
    m = run_measured([sys.executable, "-c", _STARTUP_FLOOR_CODE])
    if m.returncode != 0:
        lines = m.stderr.strip().splitlines()
        msg = f"start-up floor failed: {lines[-1] if lines else m.returncode}"
        raise RuntimeError(msg)
    return m.wall_s


def network_bound(floor_s: float, network_s: float, cores: int, startup_s: float = 0.0) -> float:
    """The lowest whole-run / floor ratio that a pipeline running these networks on every frame can reach here.

    Such a run at least decodes every frame (the floor) and runs the networks (network_s of one core's time); spread
    perfectly over `cores` cores, with no pyramid and nothing else, that takes (floor + network) / cores, after its
    start-up (startup_s: 0, or the start-up floor, which runs before any frame and so on one core's clock).
    Above the 3x target, no change around the networks meets it on this machine: only cheaper networks can.
    """
    return (startup_s + (floor_s + network_s) / max(cores, 1)) / floor_s


# -- the runs -------------------------------------------------------------------------------------------------------


def run_pedlog(log: Path, out: Path, height: float, *, rrd: bool = False) -> dict:
    """Run `python -m pedlog run LOG -o OUT --camera-height H` as a user does; return its figures.

    'wall' is from just before the launch to the process's exit; 'loop' and 'first_frame' come from its summary;
    'peak_rss_mb' and 'cpu' (user + system seconds) are those of the process and its children (the rerun process
    when it saves an .rrd), from pedlog.testing.processes. The outputs are removed first, so each run writes them anew.
    """
    summary, rrd_path = out.with_suffix(".summary.json"), out.with_suffix(".rrd")
    for old in (out, summary, rrd_path):
        old.unlink(missing_ok=True)
    argv = [sys.executable, "-m", "pedlog", "run", str(log), "-o", str(out), "--camera-height", f"{height:g}",
            "--summary-json", str(summary)]
    if rrd:
        argv += ["--rerun-save", str(rrd_path)]
    m = run_measured(argv)
    if m.returncode != 0:
        lines = m.stderr.strip().splitlines()
        msg = f"benchmark run failed ({' '.join(argv[3:])}): {lines[-1] if lines else m.returncode}"
        raise RuntimeError(msg)
    s = json.loads(summary.read_text())
    return {
        "wall": m.wall_s, "seconds": s["seconds"], "loop": s["loop_seconds"], "first_frame": s["first_frame_seconds"],
        "frames": sum(s["frames"].values()), "peak_rss_mb": m.peak_rss_kb / 1024, "cpu": m.cpu_s,
    }


def _run_child(
    log: Path,
    out: Path,
    *,
    height: float | None = None,
    rrd: bool = False,
    rrd_in_process: bool = False,
    max_frames: int | None = None,
    prefetch: int = 4,
    verifier: str | None = "auto",
) -> dict:
    """Run the pipeline in a fresh process, timed by a StageClock; return its figures (no peak memory: see run_pedlog).

    'cpu' is the CPU seconds of that process and of its children (the rerun process, when it saved an .rrd): what the
    run cost in CPU, which the hypervisor's stolen time disturbs less than the wall time.

    The options are RunConfig's: the camera height, save an .rrd beside `out` (from a child process, or from the
    pipeline's own with rrd_in_process), process at most max_frames, decode `prefetch` frames ahead (0: inline), and
    the verifier ("auto" or None: the first stage alone).
    """
    code = (
        "import json,resource,sys;from pathlib import Path;from pedlog.pipeline import RunConfig,run;"
        "from pedlog.tools.bench import StageClock;"
        "a=json.loads(sys.argv[1]);"
        "s=run(RunConfig(input=Path(a['log']),output=Path(a['out']),force=True,camera_height=a['height'],"
        "rerun_save=Path(a['rrd']) if a['rrd'] else None,rerun_in_process=a['in_process'],max_frames=a['max_frames'],"
        "prefetch=a['prefetch'],verifier=a['verifier'],clock=StageClock()));"
        "print(json.dumps({'seconds':s.seconds,'loop':s.loop_seconds,'loop_cpu':s.loop_cpu_seconds,"
        "'frames':sum(s.frames.values()),'stages':s.stage_seconds,'copied':s.messages_copied,"
        "'cpu':sum(r.ru_utime+r.ru_stime for r in map(resource.getrusage,"
        "(resource.RUSAGE_SELF,resource.RUSAGE_CHILDREN)))}))"
    )
    args = {
        "log": str(log), "out": str(out), "height": height,
        "rrd": str(out.with_suffix(".rrd")) if rrd or rrd_in_process else None, "in_process": rrd_in_process,
        "max_frames": max_frames, "prefetch": prefetch, "verifier": verifier,
    }
    res = subprocess.run([sys.executable, "-c", code, json.dumps(args)], capture_output=True, text=True, check=False)
    if res.returncode != 0:
        msg = f"benchmark run failed: {res.stderr.strip().splitlines()[-1] if res.stderr.strip() else res.returncode}"
        raise RuntimeError(msg)
    return json.loads(res.stdout.strip().splitlines()[-1])


def stage_shares(clocked: dict) -> dict[str, float]:
    """Return each stage's wall time as a percentage of the loop's wall time, from a clocked run's figures."""
    loop = clocked["loop"] or math.nan
    return {k: 100.0 * v / loop for k, v in sorted(clocked["stages"].items())}


def _median(values: list[float]) -> float:
    return float(np.median(values)) if values else math.nan


# -- one log --------------------------------------------------------------------------------------------------------


class LogBench:
    """The rounds of one benchmark log: its floors, its plain runs and its .rrd runs, one of each a round."""

    def __init__(self, name: str, log: Path, height: float, tmp: Path, *, rrd: bool = True) -> None:
        self.name, self.log, self.height, self.tmp, self.rrd = name, log, height, tmp, rrd
        self.floors: list[float] = []
        self.imdecode: list[float] = []
        self.networks: list[float] = []  # network_seconds, one-camera logs only
        self.startups: list[float] = []  # startup_floor, beside each network_seconds
        self.plain: list[dict] = []
        self.with_rrd: list[dict] = []

    def round(self) -> None:
        """Measure the floors, then run pedlog plain and (when asked) saving an .rrd."""
        self.floors.append(decode_floor(self.log))
        self.imdecode.append(imdecode_floor(self.log))
        if self.name in SIZES:
            self.networks.append(network_seconds(self.log, self.name))
            self.startups.append(startup_floor())
        self.plain.append(run_pedlog(self.log, self.tmp / f"{self.name}.out.mcap", self.height))
        if self.rrd:
            self.with_rrd.append(run_pedlog(self.log, self.tmp / f"{self.name}.rrd.mcap", self.height, rrd=True))

    def result(self) -> dict:
        """Return the medians of the rounds, each round's figure, and the ratios taken round by round."""
        plain, floors = self.plain, self.floors
        whole_ratio = [p["wall"] / f for p, f in zip(plain, floors, strict=True)]
        loop_ratio = [p["loop"] / f for p, f in zip(plain, floors, strict=True)]
        imdecode_ratio = [p["wall"] / f for p, f in zip(plain, self.imdecode, strict=True)]
        r: dict = {
            "name": self.name,
            "frames": plain[0]["frames"],
            "decode_floor_s": _median(floors), "decode_floor_runs": floors,
            "imdecode_floor_s": _median(self.imdecode), "imdecode_floor_runs": self.imdecode,
            "whole_s": _median([p["wall"] for p in plain]), "whole_runs": [p["wall"] for p in plain],
            "loop_s": _median([p["loop"] for p in plain]), "loop_runs": [p["loop"] for p in plain],
            "first_frame_s": _median([p["first_frame"] for p in plain]),
            "first_frame_runs": [p["first_frame"] for p in plain],
            "whole_over_floor": _median(whole_ratio), "whole_over_floor_runs": whole_ratio,
            "loop_over_floor": _median(loop_ratio), "loop_over_floor_runs": loop_ratio,
            "whole_over_imdecode_floor": _median(imdecode_ratio), "whole_over_imdecode_floor_runs": imdecode_ratio,
            "peak_rss_mb": max(p["peak_rss_mb"] for p in plain),
        }
        r["fps"] = r["frames"] / r["whole_s"]
        r["decode_floor_fps"] = r["frames"] / r["decode_floor_s"]
        # What the whole-run target leaves the loop a frame, once the process's time outside the loop (start-up and
        # exit) is taken from it, round by round: the gap a speed change has to close, in the loop's own units.
        n = max(r["frames"], 1)
        budget = [
            1000 * (TARGETS["whole_over_floor"] * f - (p["wall"] - p["loop"])) / n for p, f in zip(plain, floors, strict=True)
        ]
        r["target_loop_ms_per_frame"] = _median(budget)
        r["target_loop_ms_per_frame_runs"] = budget
        r["loop_ms_per_frame"] = _median([1000 * p["loop"] / n for p in plain])
        if self.networks:
            cores = available_cores()
            bound = [network_bound(f, s, cores) for f, s in zip(floors, self.networks, strict=True)]
            with_start = [
                network_bound(f, s, cores, u) for f, s, u in zip(floors, self.networks, self.startups, strict=True)
            ]
            r.update({
                "network_s": _median(self.networks), "network_s_runs": self.networks,
                "network_ms_per_frame": _median([1000 * s / n for s in self.networks]), "cores": cores,
                "network_bound_over_floor": _median(bound), "network_bound_over_floor_runs": bound,
                "startup_floor_s": _median(self.startups), "startup_floor_runs": self.startups,
                "network_startup_bound_over_floor": _median(with_start),
                "network_startup_bound_over_floor_runs": with_start,
            })
        if self.with_rrd:
            wall = [q["wall"] / p["wall"] - 1.0 for p, q in zip(plain, self.with_rrd, strict=True)]
            cpu = [q["cpu"] / p["cpu"] - 1.0 for p, q in zip(plain, self.with_rrd, strict=True)]
            r.update({
                "rrd_extra_cost": _median(wall), "rrd_extra_cost_runs": wall,
                "rrd_extra_cpu": _median(cpu), "rrd_extra_cpu_runs": cpu,
                "rrd_peak_rss_mb": max(q["peak_rss_mb"] for q in self.with_rrd),
            })
        return r

    def clocked(self) -> dict:
        """Run once more under a StageClock; return the stage shares and milliseconds a frame."""
        c = _run_child(self.log, self.tmp / f"{self.name}.clocked.mcap", height=self.height)
        frames = max(c["frames"], 1)
        return {
            "stage_share_pct": stage_shares(c),
            "ms_per_frame": {k: 1000 * v / frames for k, v in sorted(c["stages"].items())},
            "clocked_loop_s": c["loop"],
        }


def bench_video(tmp: Path, size: str, n: int, frames: list[np.ndarray], jpeg_log: Path) -> dict:
    """Measure the video copy of a benchmark log beside the JPEG one: its decode floor, the whole run, their ratio."""
    log = tmp / f"{size}.video.mcap"
    build_video_log(log, size, n, frames)
    floor = video_decode_floor(log)
    run = run_pedlog(log, tmp / f"{size}.video.out.mcap", SIZES[size][1])
    return {
        "frames": run["frames"],
        "fps": run["frames"] / run["wall"],
        "decode_floor_fps": run["frames"] / floor,
        "decode_floor_ms_per_frame": 1000 * floor / max(run["frames"], 1),
        "whole_over_floor": run["wall"] / floor,
        "log_bytes": log.stat().st_size,
        "jpeg_log_bytes": jpeg_log.stat().st_size,
        "peak_rss_mb": run["peak_rss_mb"],
    }


def diagnostics(tmp: Path, size: str, log: Path) -> dict:
    """Run the same log decoded inline, with the detector's first stage alone, and with rerun in the pipeline's process.

    Each is one clocked run in a child, beside one plain clocked run taken just before them; figures are frames/s of
    the pipeline (run() from its start, without the interpreter's start-up) and the .rrd's extra cost.
    """
    height = SIZES[size][1]
    plain = _run_child(log, tmp / f"{size}.d-plain.mcap", height=height)
    inline = _run_child(log, tmp / f"{size}.inline.mcap", height=height, prefetch=0)
    one_stage = _run_child(log, tmp / f"{size}.one.mcap", height=height, verifier=None)
    in_process = _run_child(log, tmp / f"{size}.rrd-in.mcap", height=height, rrd_in_process=True)
    return {
        "fps_pipeline": plain["frames"] / plain["seconds"],
        "fps_decoding_inline": inline["frames"] / inline["seconds"],
        "fps_first_stage_only": one_stage["frames"] / one_stage["seconds"],
        "ms_per_frame_first_stage_only": {
            k: 1000 * v / max(one_stage["frames"], 1) for k, v in sorted(one_stage["stages"].items())
        },
        "rrd_in_process_extra_cost": in_process["seconds"] / plain["seconds"] - 1.0,
    }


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


def bench_long(tmp: Path, size: str, n: int, frames: list[np.ndarray], short: LogBench, long_repeat: int) -> dict:
    """Measure a log `n` frames long (the short one times --long-factor): peak memory, .rrd cost and its split, copy."""
    height = SIZES[size][1]
    long_log = tmp / f"{size}-long.mcap"
    build_log(long_log, size, n, frames)
    lb = LogBench(f"{size}-long", long_log, height, tmp)
    for _ in range(max(1, long_repeat)):
        lb.plain.append(run_pedlog(long_log, tmp / f"{lb.name}.out.mcap", height))
        lb.with_rrd.append(run_pedlog(long_log, tmp / f"{lb.name}.rrd.mcap", height, rrd=True))
    long_pairs = [({**p, "seconds": p["wall"]}, {**q, "seconds": q["wall"]}) for p, q in zip(lb.plain, lb.with_rrd,
                                                                                            strict=True)]
    short_pairs = [({**p, "seconds": p["wall"]}, {**q, "seconds": q["wall"]}) for p, q in zip(short.plain,
                                                                                              short.with_rrd, strict=True)]
    ratios = [q["wall"] / p["wall"] - 1.0 for p, q in zip(lb.plain, lb.with_rrd, strict=True)]
    fixed, per_frame = rrd_cost_split(short_pairs, long_pairs)
    median_wall = _median([p["wall"] for p in lb.plain])
    result = {
        "long_frames": lb.plain[0]["frames"],
        "long_fps": lb.plain[0]["frames"] / median_wall,
        "long_peak_rss_mb": max(p["peak_rss_mb"] for p in lb.plain),
        "long_rrd_extra_cost": _median(ratios),
        "long_rrd_extra_cost_runs": ratios,
        "rrd_fixed_s": fixed,
        "rrd_ms_per_frame": 1000 * per_frame,
        "rrd_per_frame_share": per_frame / (median_wall / lb.plain[0]["frames"]),
    }
    # Copying without processing: every message read and written, no frame processed. Only the copying itself:
    # the message loop's wall time, without start-up (imports, model load) and finishing. Both are short (a
    # fraction of a second), so each is the fastest of three tries. Writing can wait on the disk while reading comes
    # from the page cache, so the CPU time is given too: what the copying itself costs, whatever the disk does.
    loops, cpus, reads, read_cpus = [], [], [], []
    nread = 0
    for _ in range(3):
        copy = _run_child(long_log, tmp / f"{size}-copy.mcap", height=height, max_frames=0)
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
    long_log.unlink()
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


def _runs(values: list[float], fmt: str = "{:.2f}") -> str:
    """Return each round's figure, comma-separated."""
    return ", ".join(fmt.format(v) if v is not None else "-" for v in values)


def format_report(results: list[dict], machine: str, load: tuple[list[float], list[float]] | None = None) -> str:
    """Return the readable tables of the figures: ratios to the floor, the .rrd's cost, the stage shares."""
    lines = [f"machine: {machine}"]
    if load is not None:
        lines.append(f"load average (1, 5, 15 min) at the start {_runs(load[0])}, at the end {_runs(load[1])}")
    lines += [
        "", "whole run against the decode floor (medians of the rounds; the ratios are taken round by round)", "",
    ]
    head = ["log", "frames", "decode floor s (read + decode)", "cv2.imdecode floor s", "whole run s", "loop s",
            "first frame s", "whole / floor", "loop / floor", "whole / imdecode floor", "peak RSS MB"]
    lines += [" | ".join(head), " | ".join("---" for _ in head)]
    for r in results:
        lines.append(" | ".join([
            r["name"], str(r["frames"]), f"{r['decode_floor_s']:.2f}", f"{r['imdecode_floor_s']:.2f}",
            f"{r['whole_s']:.1f}", f"{r['loop_s']:.1f}", f"{r['first_frame_s']:.2f}", f"{r['whole_over_floor']:.1f}x",
            f"{r['loop_over_floor']:.1f}x", f"{r['whole_over_imdecode_floor']:.1f}x", f"{r['peak_rss_mb']:.0f}",
        ]))
    lines.append("")
    for r in results:
        lines.append(
            f"{r['name']}, each round: whole / floor {_runs(r['whole_over_floor_runs'])}; loop / floor "
            f"{_runs(r['loop_over_floor_runs'])}; whole s {_runs(r['whole_runs'], '{:.1f}')}; loop s "
            f"{_runs(r['loop_runs'], '{:.1f}')}; first frame s {_runs(r['first_frame_runs'])}; floor s "
            f"{_runs(r['decode_floor_runs'])}; imdecode floor s {_runs(r['imdecode_floor_runs'])}"
        )
    lines.append("")
    for r in results:
        budget = r["target_loop_ms_per_frame"]
        left = (
            f"{budget:.1f} ms a frame once start-up and exit are taken from it" if budget > 0
            else "nothing: start-up and exit alone take longer"
        )
        lines.append(
            f"{r['name']}: {TARGETS['whole_over_floor']:g}x the floor leaves the loop {left}; the loop takes "
            f"{r['loop_ms_per_frame']:.1f} ms a frame"
        )
    bounded = [r for r in results if "network_bound_over_floor" in r]
    if bounded:
        lines.append("")
        for r in bounded:
            verdict = (
                "out of reach with these networks on this machine"
                if r["network_startup_bound_over_floor"] > TARGETS["whole_over_floor"]
                else "within reach of a pipeline around these networks"
            )
            lines.append(
                f"{r['name']}: the shipped networks alone take {r['network_ms_per_frame']:.1f} ms of one core a frame "
                f"(each round {_runs(r['network_s_runs'])} s); with the decode floor, spread perfectly over "
                f"{r['cores']} cores, with no start-up and nothing else, a run takes at least "
                f"{r['network_bound_over_floor']:.2f}x the floor (each round {_runs(r['network_bound_over_floor_runs'])}); "
                f"after the start-up floor (imports and the two sessions: {r['startup_floor_s']:.2f} s, each round "
                f"{_runs(r['startup_floor_runs'])}), {r['network_startup_bound_over_floor']:.2f}x (each round "
                f"{_runs(r['network_startup_bound_over_floor_runs'])}): {TARGETS['whole_over_floor']:g}x is {verdict}"
            )
    lines.append("")
    for r in results:
        lines.append(f"{r['name']}, issue 19's targets: " + "; ".join(
            f"{key} {r[key]:.2f} against at most {bound:g}: {'met' if r[key] <= bound else 'not met'}"
            for key, bound in TARGETS.items() if key in r
        ))
    with_rrd = [r for r in results if "rrd_extra_cost" in r]
    if with_rrd:
        lines += ["", "saving an .rrd as well (--rerun-save; the extra wall and CPU time of each round's pair)", ""]
        head = ["log", "whole run s", "extra wall time", "each round", "extra CPU (all processes)", "each round",
                "peak RSS MB with .rrd"]
        lines += [" | ".join(head), " | ".join("---" for _ in head)]
        for r in with_rrd:
            lines.append(" | ".join([
                r["name"], f"{r['whole_s']:.1f}", f"{100 * r['rrd_extra_cost']:+.0f}%",
                _runs([100 * x for x in r["rrd_extra_cost_runs"]], "{:+.0f}%"), f"{100 * r['rrd_extra_cpu']:+.0f}%",
                _runs([100 * x for x in r["rrd_extra_cpu_runs"]], "{:+.0f}%"), f"{r['rrd_peak_rss_mb']:.0f}",
            ]))
    stages = sorted({k for r in results for k in r.get("stage_share_pct", {})})
    if stages:
        lines += ["", STAGE_NOTE, ""]
        head = ["log", "clocked loop s", *(f"{s} %" for s in stages), *(f"{s} ms/frame" for s in stages)]
        lines += [" | ".join(head), " | ".join("---" for _ in head)]
        for r in results:
            if "stage_share_pct" not in r:
                continue
            lines.append(" | ".join([
                r["name"], f"{r['clocked_loop_s']:.1f}", *(f"{r['stage_share_pct'].get(s, 0.0):.0f}" for s in stages),
                *(f"{r['ms_per_frame'].get(s, 0.0):.2f}" for s in stages),
            ]))
    return "\n".join(lines)


def _format_extras(results: list[dict], small: tuple[float, float] | None) -> list[str]:
    """Return the lines of the long log's and --diagnostics' figures, where they were measured."""
    lines = []
    for r in results:
        if "long_frames" in r:
            long_runs = ", ".join(f"{100 * x:+.0f}%" for x in r["long_rrd_extra_cost_runs"])
            lines.append(
                f"{r['name']} on {r['long_frames']} frames: peak RSS {r['long_peak_rss_mb']:.0f} MB (against "
                f"{r['peak_rss_mb']:.0f} MB on {r['frames']}); .rrd cost per pair {long_runs}; split over the two logs: "
                f"{r['rrd_fixed_s']:.2f} s once + {r['rrd_ms_per_frame']:.2f} ms a frame "
                f"({100 * r['rrd_per_frame_share']:.0f}% of a frame); copy / read {r['copy_over_read']:.2f} "
                f"(CPU {r['copy_over_read_cpu']:.2f})"
            )
        if "diagnostics" in r:
            d = r["diagnostics"]
            lines.append(
                f"{r['name']} pipeline (no start-up): {d['fps_pipeline']:.1f} frames/s; decoding inline "
                f"{d['fps_decoding_inline']:.1f}; first stage alone {d['fps_first_stage_only']:.1f}; .rrd saved from "
                f"the pipeline's own process {100 * d['rrd_in_process_extra_cost']:+.0f}%"
            )
        if "video" in r:
            v = r["video"]
            lines.append(
                f"{r['name']} as H.264 video ({v['log_bytes'] / 1e6:.1f} MB against {v['jpeg_log_bytes'] / 1e6:.1f} MB "
                f"of JPEG): {v['fps']:.1f} frames/s whole run (JPEG {r['fps']:.1f}), decode floor "
                f"{v['decode_floor_fps']:.0f} frames/s (JPEG {r['decode_floor_fps']:.0f}), whole run "
                f"{v['whole_over_floor']:.2f}x the floor (JPEG {r['whole_over_floor']:.2f}x), reading and decoding "
                f"{v['decode_floor_ms_per_frame']:.2f} ms a frame"
            )
    if small is not None:
        lines.append(
            f"copying 100,000 small JSON messages takes {small[0]:.2f}x the time of reading them "
            f"({small[1]:.2f}x message by message)"
        )
    return lines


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
    n_frames: int, sizes: list[str], long_factor: int, repeat: int, long_repeat: int, json_path: Path | None, *,
    rig_frames: int = 50, with_diagnostics: bool = False,
) -> int:
    """Run the benchmark on generated logs, print the report (and write it as JSON); return 0.

    Each of `repeat` rounds measures every log in turn (each size, then the rig of `rig_frames` frames a camera; 0:
    no rig): floors, the plain run, the .rrd run (not on the rig). Then one clocked run per log for the stage shares,
    and the long log and the diagnostics where asked.
    """
    load_start = list(os.getloadavg())
    frames = sample_frames()
    with tempfile.TemporaryDirectory(prefix="pedlog-bench-") as tmp_name:
        tmp = Path(tmp_name)
        benches = []
        for s in sizes:
            build_log(tmp / f"{s}.mcap", s, n_frames, frames)
            benches.append(LogBench(s, tmp / f"{s}.mcap", SIZES[s][1], tmp))
        if rig_frames:
            build_rig_log(tmp / "rig.mcap", rig_frames, frames)
            benches.append(LogBench(RIG, tmp / "rig.mcap", RIG_HEIGHT, tmp, rrd=False))
        for _ in range(max(1, repeat)):
            for b in benches:
                b.round()
        results = []
        for b in benches:
            r = b.result()
            r.update(b.clocked())
            if b.name == RIG:
                r["cameras"], r["frames_per_camera"] = len(RIG_CAMERAS), rig_frames
            results.append(r)
        small = None
        for b, r in zip(benches, results, strict=True):
            if b.name == RIG:
                continue
            if long_factor > 1:
                r.update(bench_long(tmp, b.name, n_frames * long_factor, frames, b, long_repeat))
            if with_diagnostics:
                r["diagnostics"] = diagnostics(tmp, b.name, b.log)
                r["video"] = bench_video(tmp, b.name, n_frames, frames, b.log)
        if long_factor > 1:
            small = small_message_copy(tmp)
    load = (load_start, list(os.getloadavg()))
    print(format_report(results, machine_description(), load))
    extras = _format_extras(results, small)
    if extras:
        print("\n" + "\n".join(extras))
    if json_path is not None:
        figures: dict = {"machine": machine_description(), "load_average": {"start": load[0], "end": load[1]},
                         "frames": n_frames, "repeat": repeat, "results": results}
        if small is not None:
            figures["small_copy_over_read"], figures["small_copy_over_read_per_message"] = small
        json_path.write_text(json.dumps(figures, indent=2))
    return 0
