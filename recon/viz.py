"""The rerun bridge: the only module of recon that imports rerun.

Entity layout of a reconstruction recording (world = the first camera's frame, OpenCV axes
RDF, the run's units: millimetres, or relative units), on the ``frame`` timeline:

* ``world/trajectory``             LineStrips3D, camera centres so far
* ``world/camera``                 Transform3D (camera-to-world, rotation as a 3x3 matrix) + Pinhole (K, RDF; static)
* ``world/camera/image``           EncodedImage (JPEG), the current frame
* ``world/camera/mask``            SegmentationImage (static), the field of view at the working size: 1 = valid
* ``world/camera/depth``           DepthImage, uint16 steps of the run's depth unit (``meter`` set to match): the depth PNG's pixels
* ``world/points/kf_NNNNNN``       Points3D, each keyframe's downsampled cloud (so the cloud grows)
* ``world/mesh``                   Mesh3D, the final TSDF surface with vertex colours
* ``metrics/scale_factor``         Scalars, the depth scale factor of each keyframe
* ``metrics/tracking/*``          Scalars, per-frame tracking fitness, residual and fallbacks so far
* ``world/keyframes``             Arrows3D, the fused keyframes' poses (centre + optical axis)
* ``flow/appearance``, ``flow/optical``, ``flow/visibility``, ``flow/refined``: AFNet/OFNet outputs

Time series and small per-frame data (scalars, camera poses, the growing trajectory, the keyframe
poses) go out in batches (``send_*``: ``rr.send_columns``, one chunk per entity and batch) rather
than one ``log`` call per frame, which made one chunk each; images, depth and clouds are logged
per frame. A long run's trajectory and keyframe snapshots are ``thinned`` (at most a few thousand
points each; the last trajectory has them all).
"""

from __future__ import annotations

import contextlib
import os
import threading
import uuid
from datetime import timedelta
from io import BytesIO
from pathlib import Path

import numpy as np
import rerun as rr

TRAJECTORY_COLOR = [255, 200, 0]
KEYFRAME_COLOR = [80, 160, 255]


# A recording written to a file alone needs no low latency: rows are gathered into chunks for up
# to FILE_FLUSH_S seconds (or 2 MiB, rerun's default size), not rerun's 0.2 s, so that frames
# logged a few a second share chunks instead of making one each.
FILE_FLUSH_S = 10.0
FILE_FLUSH_BYTES = 2 << 20


class _FilePump:
    """rerun's file sink writes into a pipe and this thread copies the bytes into the file.

    rerun's own file writer fails in its own thread: it logs the error, and a flush or disconnect
    that meets it can wait forever (rerun 0.41 on a disk that fills up). Through the pipe the
    writer never fails; the file's write error is kept here, as the OSError with its errno, the
    rest of the stream is drained unwritten, and ``close`` raises it."""

    def __init__(self, path: str | Path):
        self.file = open(path, "wb")  # a refused file raises here, in the caller's thread
        self.read_fd, self.write_fd = os.pipe()
        self.sink_path = f"/dev/fd/{self.write_fd}"  # rerun opens its own handle on the pipe
        self.error: OSError | None = None
        self.thread = threading.Thread(target=self._pump, name="recon-rrd-writer", daemon=True)
        self.thread.start()

    def _pump(self) -> None:
        with open(self.read_fd, "rb", buffering=0) as src:
            while True:
                data = src.read(1 << 20)
                if not data:
                    break
                if self.error is None:
                    try:
                        self.file.write(data)
                    except OSError as exc:
                        self.error = exc

    def close(self, timeout_s: float = 60.0) -> None:
        """After rerun closed its handle: wait for the last bytes, close the file, raise the
        write error if there was one."""
        os.close(self.write_fd)
        self.thread.join(timeout_s)
        try:
            if self.thread.is_alive():
                raise RuntimeError("rerun kept the recording open after disconnect")
            if self.error is None:
                self.file.flush()
        except OSError as exc:
            self.error = exc
        finally:
            with contextlib.suppress(OSError):
                self.file.close()
        if self.error is not None:
            raise self.error


_PUMPS: dict[str, _FilePump] = {}  # recording id -> the file pump of its recording


def open_recording(path: str | Path | None, spawn: bool = False, application_id: str = "recon") -> rr.RecordingStream:
    """A recording stream saving to ``path`` (and to a spawned viewer with ``spawn``, at rerun's
    default latency; a file alone is written in larger chunks, ``FILE_FLUSH_S``). A write error of
    the file (a full disk) is an OSError of ``close_recording`` (``_FilePump``)."""
    batcher = None if spawn else rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=FILE_FLUSH_S),
                                                        flush_num_bytes=FILE_FLUSH_BYTES)
    rec = rr.RecordingStream(application_id, recording_id=str(uuid.uuid4()), batcher_config=batcher)
    sinks = []
    if spawn:
        rec.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    if path is not None:
        pump = _PUMPS[rec.get_recording_id()] = _FilePump(path)
        sinks.append(rr.FileSink(pump.sink_path))
    if sinks:
        rec.set_sinks(*sinks)
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    return rec


def close_recording(rec: rr.RecordingStream) -> None:
    """Flush and disconnect, which writes the file footer (a bare flush leaves the file
    incomplete), then finish the file: raises its write error (OSError: ENOSPC, EIO, ...)."""
    pump = _PUMPS.pop(rec.get_recording_id(), None)
    try:
        rec.flush()
    finally:
        rec.disconnect()
        if pump is not None:
            pump.close()


def drain(rec: rr.RecordingStream) -> None:
    """Wait until everything logged so far is written to the sinks: rerun encodes and writes on its
    own threads, and what they have not written yet waits in memory (a long run that logs faster
    than the file sink writes grew by ~200 MB over 20,000 frames). The file stays open."""
    rec.flush()


def set_frame(rec: rr.RecordingStream, index: int) -> None:
    rec.set_time("frame", sequence=int(index))


def _rgb8(image: np.ndarray) -> np.ndarray:
    """(..., C) float [0, 1] -> uint8 (rounded half to even, clipped). In place in one float32
    buffer: the values of ``clip(rint(x * 255), 0, 255)``, in a fifth of its CPU time."""
    buf = np.multiply(np.asarray(image, np.float32), np.float32(255.0))
    np.rint(buf, out=buf)
    np.clip(buf, 0, 255, out=buf)
    return buf.astype(np.uint8)


def _image(rgb8: np.ndarray, jpeg_quality: int | None):
    """(H, W, 3) or (H, W) uint8 -> rerun image: JPEG-encoded with ``jpeg_quality`` (None: raw).

    Encoded with Pillow as rerun's ``Image.compress`` does (same call, same bytes), without first
    building the raw rerun image that ``compress`` converts back (half its CPU time)."""
    if not jpeg_quality:
        return rr.Image(rgb8)
    from PIL import Image

    out = BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb8)).save(out, format="JPEG", quality=int(jpeg_quality))
    return rr.EncodedImage(contents=out.getvalue(), media_type="image/jpeg")


def log_pinhole(rec: rr.RecordingStream, K: np.ndarray, size: tuple[int, int]) -> None:
    """The camera model at ``world/camera``, static (a run's K and size do not change): K (3, 3)
    at the working size, size (W, H), OpenCV axes (RDF)."""
    rec.log("world/camera", rr.Pinhole(image_from_camera=np.asarray(K, np.float64)[:3, :3],
                                       resolution=[int(size[0]), int(size[1])], camera_xyz=rr.ViewCoordinates.RDF),
            static=True)


def log_mask(rec: rr.RecordingStream, mask: np.ndarray) -> None:
    """The run's field of view at ``world/camera/mask``, static: (H, W) bool at the working size,
    True = valid, as a segmentation image (1 = field of view, 0 = masked)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {mask.shape}")
    rec.log("world/camera/mask", rr.SegmentationImage(mask.astype(np.uint8)), static=True)
    rec.log("world/camera/mask", rr.AnnotationContext([(0, "masked", (0, 0, 0, 160)),
                                                        (1, "field of view", (0, 0, 0, 0))]), static=True)


def log_camera(rec: rr.RecordingStream, T_world_cam: np.ndarray | None, image: np.ndarray | None = None,
               depth_steps: np.ndarray | None = None, jpeg_quality: int | None = None, depth_unit: float = 1.0,
               units_per_metre: float = 1000.0) -> None:
    """One frame's camera: pose (4, 4) camera-to-world (run units), image (H, W, 3) [0, 1], depth_steps
    (H, W) uint16 in steps of ``depth_unit`` (0 = unknown: the depth PNG's pixels, converted by the
    caller once per frame). The camera model is logged once, by ``log_pinhole``.

    jpeg_quality: store the image JPEG-encoded (None: raw RGB). The depth image's ``meter`` is set
    so the viewer shows lengths in the run's units (``units_per_metre``: 1000 for mm). T_world_cam
    None: the pose is sent apart (``send_camera_poses``, in one batch).
    """
    if T_world_cam is not None:
        T = np.asarray(T_world_cam, np.float64)
        # the rotation as a matrix: rerun takes it as is (a quaternion cost a torch round trip a frame)
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
    if image is not None:
        rec.log("world/camera/image", _image(_rgb8(image), jpeg_quality))
    if depth_steps is not None:
        if depth_steps.dtype != np.uint16 or depth_steps.ndim != 2:
            raise ValueError(f"depth_steps must be (H, W) uint16, got {depth_steps.shape} {depth_steps.dtype}")
        rec.log("world/camera/depth", rr.DepthImage(depth_steps, meter=float(units_per_metre / depth_unit)))


def log_scalar(rec: rr.RecordingStream, name: str, value: float) -> None:
    """One value on a time series at ``metrics/<name>`` (e.g. the per-frame scale factor)."""
    rec.log(f"metrics/{name}", rr.Scalars([float(value)]))


def thinned(items: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` (>= 2) of ``items`` (n, ...), evenly spaced, the first and the last always
    kept: every ``ceil((n - 1) / (limit - 1))``-th from the first, and the last. ``items`` itself
    when there are no more than ``limit``."""
    items = np.asarray(items)
    n, limit = len(items), max(2, int(limit))
    if n <= limit:
        return items
    step = -(-(n - 1) // (limit - 1))
    keep = np.arange(0, n, step)
    return items[np.append(keep, n - 1) if keep[-1] != n - 1 else keep]


def _frames(frames) -> list:
    return [rr.TimeColumn("frame", sequence=np.asarray(frames, np.int64).ravel())]


def send_scalars(rec: rr.RecordingStream, name: str, frames, values) -> None:
    """A whole time series at ``metrics/<name>`` in one batch (``rr.send_columns``): frames (N,)
    indices on the ``frame`` timeline, values (N,). Nothing is sent for an empty series."""
    values = np.asarray(values, np.float64).ravel()
    if len(values):
        rr.send_columns(f"metrics/{name}", indexes=_frames(frames), columns=rr.Scalars.columns(scalars=values),
                        recording=rec)


def send_camera_poses(rec: rr.RecordingStream, frames, T_world_cam: np.ndarray) -> None:
    """The camera pose of many frames at ``world/camera`` in one batch: frames (N,), T_world_cam
    (N, 4, 4) camera-to-world (run units); what ``log_camera`` logs frame by frame."""
    T = np.asarray(T_world_cam, np.float64).reshape(-1, 4, 4)
    if len(T):
        rr.send_columns("world/camera", indexes=_frames(frames),
                        columns=rr.Transform3D.columns(translation=T[:, :3, 3], mat3x3=T[:, :3, :3]), recording=rec)


def send_trajectory(rec: rr.RecordingStream, frames, paths: list[np.ndarray]) -> None:
    """The trajectory as it grew, in one batch at ``world/trajectory``: at frame ``frames[k]`` the
    line through the camera centres ``paths[k]`` ((n_k, 3), run units)."""
    if len(paths):
        strips = [np.asarray(p, np.float32).reshape(-1, 3) for p in paths]
        rr.send_columns("world/trajectory", indexes=_frames(frames),
                        columns=rr.LineStrips3D.columns(strips=strips, colors=[TRAJECTORY_COLOR] * len(strips)),
                        recording=rec)


def send_keyframe_poses(rec: rr.RecordingStream, frames, poses: list[np.ndarray], length: float) -> None:
    """The fused keyframes' poses as they accumulated, in one batch at ``world/keyframes``: at frame
    ``frames[k]`` the poses ``poses[k]`` ((K_k, 4, 4) camera-to-world) as ``log_keyframe_poses``
    draws them (arrows of ``length`` along the optical axes)."""
    if not len(poses):
        return
    T = [np.asarray(t, np.float64).reshape(-1, 4, 4) for t in poses]
    allT = np.concatenate(T)
    cols = rr.Arrows3D.columns(origins=allT[:, :3, 3].astype(np.float32),
                               vectors=(allT[:, :3, 2] * float(length)).astype(np.float32),
                               colors=[KEYFRAME_COLOR] * len(allT))
    rr.send_columns("world/keyframes", indexes=_frames(frames), columns=cols.partition([len(t) for t in T]),
                    recording=rec)


def log_trajectory(rec: rr.RecordingStream, positions: np.ndarray) -> None:
    """positions: (N, 3) camera centres in mm."""
    rec.log("world/trajectory", rr.LineStrips3D([np.asarray(positions, np.float32)], colors=[TRAJECTORY_COLOR]))


def log_keyframe_poses(rec: rr.RecordingStream, T_world_cam: np.ndarray, length: float) -> None:
    """Past keyframe poses (K, 4, 4) camera-to-world at ``world/keyframes``: a point at each centre
    and an arrow of ``length`` (run units) along each optical axis."""
    T = np.asarray(T_world_cam, np.float64).reshape(-1, 4, 4)
    rec.log("world/keyframes", rr.Arrows3D(origins=T[:, :3, 3].astype(np.float32),
                                           vectors=(T[:, :3, 2] * float(length)).astype(np.float32),
                                           colors=[KEYFRAME_COLOR]))


def log_points(rec: rr.RecordingStream, name: str, points: np.ndarray, colors: np.ndarray, radius: float = 0.3) -> None:
    """points: (M, 3) mm; colors: (M, 3) [0, 1]; logged at ``world/points/<name>``."""
    rec.log(f"world/points/{name}", rr.Points3D(np.asarray(points, np.float32), colors=_rgb8(colors), radii=radius))


def log_mesh(rec: rr.RecordingStream, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> None:
    """vertices: (V, 3) mm; faces: (F, 3); colors: (V, 3) [0, 1]."""
    rec.log("world/mesh", rr.Mesh3D(vertex_positions=np.asarray(vertices, np.float32),
                                    triangle_indices=np.asarray(faces, np.uint32),
                                    vertex_colors=_rgb8(colors)))


def flow_to_rgb(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """Optical flow (H, W, 2) pixels -> (H, W, 3) uint8, hue = direction, value = magnitude."""
    import cv2

    flow = np.asarray(flow, np.float32)
    mag, ang = cv2.cartToPolar(flow[..., 0], flow[..., 1], angleInDegrees=True)
    top = float(max_magnitude or max(np.percentile(mag, 99), 1e-6))
    hsv = np.zeros((*flow.shape[:2], 3), np.uint8)
    hsv[..., 0] = (ang / 2).astype(np.uint8)
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(mag / top * 255, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def log_appearance(rec: rr.RecordingStream, appearance_flow: np.ndarray | None = None,
                   optical_flow: np.ndarray | None = None, visibility: np.ndarray | None = None,
                   refined: np.ndarray | None = None, jpeg_quality: int | None = None) -> None:
    """AFNet/OFNet outputs of one keyframe pair (all (H, W, C) numpy).

    appearance_flow: (H, W, 3) in [-1, 1] (shown as 0.5 + 0.5 C); optical_flow: (H, W, 2) pixels;
    visibility: (H, W) in [0, 1]; refined: (H, W, 3) [0, 1], the brightness-calibrated target.
    jpeg_quality: store the colour images JPEG-encoded (None: raw).
    """

    def image(rgb8: np.ndarray):
        return _image(rgb8, jpeg_quality)

    if appearance_flow is not None:
        rec.log("flow/appearance", image(_rgb8(0.5 + 0.5 * np.asarray(appearance_flow))))
    if optical_flow is not None:
        rec.log("flow/optical", image(flow_to_rgb(optical_flow)))
    if visibility is not None:  # binary: kept lossless (8-bit, one channel)
        rec.log("flow/visibility", rr.Image(_rgb8(np.asarray(visibility, np.float32))))
    if refined is not None:
        rec.log("flow/refined", image(_rgb8(refined)))


def log_quality(rec: rr.RecordingStream, quality) -> None:
    """A run's GT-free quality (``recon.quality.Quality``) on the timeline: per keyframe the depth
    consistency's median relative error and consistent share (``metrics/quality/consistency_*``),
    per held-out frame its photometric error (``metrics/quality/heldout_photometric``), and the
    run's aggregates as a text document at ``quality``."""
    c = quality.consistency
    for name, values in (("consistency_error", c.per_frame_median), ("consistent_share", c.per_frame_share)):
        kept = [(f, v) for f, v in zip(c.frames, values) if v is not None]
        send_scalars(rec, f"quality/{name}", [f for f, _ in kept], [v for _, v in kept])
    h = quality.heldout
    if h is not None:
        kept = [(f, v) for f, v in zip(h.frames, h.per_frame) if np.isfinite(v)]
        send_scalars(rec, "quality/heldout_photometric", [f for f, _ in kept], [v for _, v in kept])

    def fmt(x):
        return "n/a" if x is None or not np.isfinite(x) else f"{x:.4f}"

    lines = [f"held-out photometric error: {fmt(h.mean) if h is not None else 'n/a'}",
             f"depth consistency: median relative error {fmt(c.median)}, share within "
             f"{100 * c.threshold:.0f} %: {fmt(c.share)}",
             f"frames tracked: {fmt(quality.tracked_share)}", f"view masked: {fmt(quality.masked_share)}",
             f"doubtful frames: {', '.join(map(str, quality.doubtful_frames)) or 'none'}"]
    rec.log("quality", rr.TextDocument("\n".join(lines)), static=True)
