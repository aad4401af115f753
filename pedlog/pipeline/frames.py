"""One camera frame through the stages (detect, range, track, smooth, events) and into the output log and rerun."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from pedlog.io.limits import MAX_PIXELS
from pedlog.io.sink import OutputLog
from pedlog.perception import geometry
from pedlog.perception.detector import Detector
from pedlog.pipeline.cameras import CameraRun
from pedlog.pipeline.clock import Clock
from pedlog.pipeline.detecting import Ahead, DetectorPool, Started
from pedlog.pipeline.outputs import Viz
from pedlog.pipeline.stream import CameraFrame
from pedlog.review import annotate
from pedlog.types import Detections, Frame

DEFAULT_MIN_HEIGHT_PX = 50.0  # RunConfig's: the frame bound (pedlog.io.limits.MAX_PIXELS) is set for it


def _too_big_to_search(frame: Frame, min_height_px: float) -> str | None:
    """Say why a frame is skipped when searching it from min_height_px up would take the detector past its bound.

    The detector's first pyramid level is the frame scaled by about (50 / min_height_px)^2 in area, and its memory
    grows with that level's pixels: a smaller --min-height is held to the same bound as the default's frame bound.
    """
    h, w = frame.image.shape[:2]
    scale = max(1.0, DEFAULT_MIN_HEIGHT_PX / min_height_px) ** 2
    if w * h * scale <= MAX_PIXELS:
        return None
    return (f"{frame.topic}: a {w}x{h} frame searched from --min-height {min_height_px:g} px up is "
            f"{w * h * scale / 1e6:.1f} megapixels to the detector, over pedlog's limit of {MAX_PIXELS / 1e6:.1f}; "
            f"raise --min-height")


@dataclass
class FrameStages:
    """What every frame of a run goes through: the detector, then its camera's own state, then the outputs."""

    detector: Detector
    out: OutputLog
    events_id: int  # the output's events channel, shared by the cameras
    viz: Viz | None
    clock: Clock
    say: Callable[[str], None]
    pool: DetectorPool | None = None  # detect frames ahead on worker threads (pedlog.pipeline.detecting)

    def start(self, cr: CameraRun, item: CameraFrame) -> Ahead:
        """Begin detecting one frame of camera `cr` on the pool; return its future, or why it is not searched.

        Called in the stream's order, before the frames before it are through the later stages: the camera's fit to
        the image size (which the ground-plane rows depend on) happens here, as it would at the frame's turn.
        """
        assert self.pool is not None
        frame = item.frame
        too_big = self._admit(cr, frame)
        if too_big is not None:
            return too_big
        return Started(self.pool.submit(frame.image, cr.feet_rows), cr.camera)

    def _admit(self, cr: CameraRun, frame: Frame) -> str | None:
        """Return why the frame is not searched, or fit camera `cr` to the frame's size and return None."""
        too_big = _too_big_to_search(frame, self.detector.min_height_px)
        if too_big is None:
            cr.fit_camera(frame.image.shape[1], frame.image.shape[0], self.say)
        return too_big

    def __call__(self, cr: CameraRun, item: CameraFrame, ahead: Ahead | None = None) -> None:
        """Process one frame of camera `cr` (detected already when `ahead` is given) and write what came of it."""
        frame, t = item.frame, item.time_ns
        if ahead is None:  # not started ahead: admitted here (None, or why it is not searched)
            ahead = self._admit(cr, frame)
        if isinstance(ahead, str):
            cr.skipped[ahead] += 1
            return
        dets = self._perceive(frame, cr, t, ahead)
        cr.frames += 1
        cr.detections += len(dets)
        # The outputs carry the image message's own log and publish times, and its header stamp, whatever the time
        # source (which is the tracker's clock): viewers pair annotations with their image by either.
        lt, pt, stamp = frame.log_time, frame.publish_time, annotate.image_stamp(frame)
        out, clock = self.out, self.clock
        with clock("write"):
            out.write(cr.out_ids["pedestrians"], lt, pt, annotate.encode_json(annotate.pedestrian_array(frame, dets, stamp)))
            out.write(cr.out_ids["annotations"], lt, pt, annotate.image_annotations(frame, dets, stamp))
            out.write(cr.out_ids["ranges"], lt, pt, annotate.range_series(frame, dets, stamp))
            events = cr.events.update(frame, dets, t)
            for ev in events:
                out.write(self.events_id, lt, pt, annotate.encode_json(ev))
        if self.viz is not None:
            with clock("rerun"):
                self.viz.log_frame(frame, dets, t, events)

    def _perceive(self, frame: Frame, cr: CameraRun, t: int, ahead: Ahead | None) -> Detections:
        """Run detection (or wait for the pool's), range, tracking and smoothing on one frame."""
        clock = self.clock
        if ahead is None:
            camera = cr.camera
            with clock("detect"):
                dets = self.detector.detect(frame.image, cr.feet_rows)
        else:
            assert not isinstance(ahead, str)
            camera = ahead.camera  # as fitted to this frame's size when it was started
            with clock("detect_wait"):  # the main thread's wait: what the workers did not hide
                dets, seconds = ahead.detections.result()
            clock.add("detect", seconds)  # the worker's own time (workers overlap: stages add up to more than the wall)
        with clock("geometry"):
            if camera is not None and cr.mounting is not None:
                dets = geometry.estimate_range(dets, camera, cr.mounting, (frame.image.shape[1], frame.image.shape[0]))
        with clock("track"):
            dets = cr.tracker.update(dets, t)
            cr.smoother.drop(cr.tracker.removed_ids)  # keep the filters in step with the tracks
            dets = cr.smoother.update(dets, t)
        return dets
