"""Stage 3 of ``recon run``: sinks that consume the stream of ``FrameEstimate``s.

Every sink is a ``Sink``: ``consume(est)`` once per frame, in order; ``finish(surface)`` once at
the end, with the fused ``Surface``; ``close()`` to release files after an error. A sink that
needs another's state (the recording draws the fused cloud and the trajectory) is given that
sink when it is made. Sinks write only into the run's staging folder (``StagedOutput``), which
is published atomically at the end, so a killed or failing run leaves no partial file under a
final name.

* ``DepthSink``      depth/%06d.png (uint16, ``units.depth_png_unit`` per step, said in a tEXt chunk) + depth.npz
* ``TrajectorySink`` camera-to-world poses -> trajectory.txt (TUM: metres, seconds)
* ``FusionSink``     TSDF (Open3D VoxelBlockGrid) -> the ``Surface``: mesh + voxel-merged point cloud
* ``SurfaceSink``    the surface -> mesh.ply, points.ply
* ``EvaluationSink`` depth / pose / mesh metrics against GT, when the sequence has GT
* ``RecordingSink``  recording.rrd (rerun), JPEG-compressed frames
(``pipelines.run_quality.ConsistencySink``: the GT-free multi-view depth consistency.)

``SinkThread`` runs the sinks on a background thread, a bounded number of frames behind the
stream, so that fusion, writing and recording overlap the networks and the tracking.
"""

from __future__ import annotations

import contextlib
import os
import queue
import shutil
import threading
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from pipelines.run_plan import RunPlan
from pipelines.run_stream import FrameEstimate, depth_to_png  # noqa: F401  (depth_to_png: re-exported)
from pipelines.run_summary import FusionInfo, MeshEvaluation, RunEvaluation
from recon.errors import ReconError
from recon.evaluation import DepthEvaluator, DepthProtocol
from recon.fusion import BLOCK_RESOLUTION, Mesh, TSDFBudgetError, TSDFVolume, budget_bytes, default_voxel_size
from recon.geometry import vertex_normals_np
from recon.io import replace_together, writing
from recon.lock import MARKER, FolderLock, claim_output
from recon.pngtext import add_png_text
from recon.pointcloud import (
    PixelRays,  # noqa: F401  (re-exported; the fusion sink's back-projection)
    PointCloud,
    VoxelCloudAccumulator,
    depth_to_world_points,
    pixel_step,
    point_normals,
    voxel_downsample,
    write_ply,
)
from recon.trajectory import write_tum
from recon.validate import output_folder
from recon import viz
from recon import evaluation as ev

STAGING_PREFIX = ".recon-partial-"
# Everything a run may publish: a re-run into the same folder removes what it does not write again.
OUTPUT_NAMES = ("depth.npz", "points.ply", "trajectory.txt", "recording.rrd", "mesh.ply", "config.yaml",
                "summary.json", "mask.png", "adapted.ckpt")
OUTPUT_DIRS = ("depth",)


# --------------------------------------------------------------------------- the protocol
@dataclass(frozen=True)
class Surface:
    """What the fusion made of the run: the mesh and the fused point cloud (run units)."""
    mesh: Mesh
    cloud: PointCloud


class Sink(Protocol):
    """A consumer of the frame stream (see the module docstring)."""
    stage: str  # the ``StageTimer`` stage its time counts to

    def consume(self, est: FrameEstimate) -> None: ...

    def finish(self, surface: Surface) -> None: ...

    def close(self) -> None: ...


# --------------------------------------------------------------------------- overlap
class SinkThread:
    """``feed(item)`` for every ``put`` item, in order, on one background thread at most
    ``depth`` items behind the producer (``put`` blocks while the queue is full).

    The sinks release the GIL in their heavy parts (Open3D's integration, zlib, JPEG, rerun), so
    on a CPU they run while the main thread computes the networks and the tracking. The first
    error raised by ``feed`` stops the thread and is re-raised in the producer by the next
    ``put`` or by ``close``; ``abort`` stops it without finishing the queue (the producer failed).
    ``waited_s``: how long ``put`` and ``close`` blocked the producer.
    """

    _STOP = object()

    def __init__(self, feed, depth: int):
        if depth < 1:
            raise ValueError(f"SinkThread depth must be >= 1, got {depth}")
        self._feed, self._queue = feed, queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._abort = threading.Event()
        self.waited_s = 0.0
        self._thread = threading.Thread(target=self._work, name="recon-sinks", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is self._STOP or self._abort.is_set():
                return
            try:
                self._feed(item)
            except BaseException as exc:  # handed to the producer
                self._error = exc
                self._abort.set()
                self._drain()
                return

    def _drain(self) -> None:
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                return

    def _raise_error(self) -> None:
        if self._error is not None:
            raise self._error

    def put(self, item) -> None:
        t0 = time.perf_counter()
        while True:
            self._raise_error()
            try:
                self._queue.put(item, timeout=0.05)
                break
            except queue.Full:
                continue
        self.waited_s += time.perf_counter() - t0

    def close(self) -> None:
        """Wait until every item is fed; re-raise the thread's error."""
        t0 = time.perf_counter()
        if not self._abort.is_set():
            self._queue.put(self._STOP)
        self._thread.join()
        self.waited_s += time.perf_counter() - t0
        self._raise_error()

    def abort(self) -> None:
        """Stop after the item being fed, dropping the rest (the producer failed)."""
        self._abort.set()
        self._drain()
        try:
            self._queue.put_nowait(self._STOP)
        except queue.Full:
            pass
        self._thread.join()


# --------------------------------------------------------------------------- staging
class StagedOutput:
    """A hidden staging folder inside ``out``; ``publish`` renames its files into place.

    Use as a context manager: on exit the staging folder is removed (after ``publish`` it is
    empty). Staging folders of killed runs (their pid is gone) are removed on entry. ``out`` is
    claimed by the overwrite policy (``recon.lock.claim_output``): refused, untouched, unless
    empty, an earlier run's or ``overwrite``.
    """

    def __init__(self, out: Path, overwrite: bool = False):
        self.created = not Path(out).exists()
        claim_output(out, "recon run", overwrite, legacy=("summary.json",))  # refused before anything is made
        self.out = output_folder("--out", out)  # a file, under a file, unwritable: one-line errors
        self.lock = FolderLock(self.out, "recon run").acquire()  # one writer per --out
        try:
            self.claim = claim_output(out, "recon run", overwrite, legacy=("summary.json",))  # again, locked
        except ReconError:
            self.lock.release()
            raise
        self._clean_stale()
        self.dir = self.out / f"{STAGING_PREFIX}{os.getpid()}-{int(time.time() * 1000) % 10**9}"
        try:
            with writing(self.dir, "the staging folder"):
                self.dir.mkdir()
        except BaseException:
            self.lock.release()
            if self.created:
                with contextlib.suppress(OSError):
                    self.out.rmdir()
            raise

    def _clean_stale(self) -> None:
        for p in self.out.glob(STAGING_PREFIX + "*"):
            try:
                os.kill(int(p.name[len(STAGING_PREFIX):].split("-")[0]), 0)
            except ProcessLookupError:
                shutil.rmtree(p, ignore_errors=True)
            except (ValueError, PermissionError):
                pass

    def path(self, name: str) -> Path:
        return self.dir / name

    def publish(self) -> list[str]:
        """Move every staged output into ``out`` (replacing the previous run's) and remove the
        previous run's outputs that this run did not produce (with ``overwrite``, everything else
        the folder held), and mark the folder as this run's, all or none
        (``recon.io.replace_together``: a failed rename leaves ``out`` as it was). Returns the
        published names."""
        names = OUTPUT_DIRS + OUTPUT_NAMES
        published = [name for name in names if (self.dir / name).exists()]
        with writing(self.dir / MARKER, "the output marker"):
            self.claim.mark(published, into=self.dir)
        with writing(self.out, "moving the outputs into place"):
            replace_together([(self.dir / n, self.out / n) for n in (*published, MARKER)],
                             [self.out / n for n in (*names, *self.claim.replaced) if n not in published],
                             backup_dir=self.dir / ".previous")
        return published

    def __enter__(self) -> "StagedOutput":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
        self.lock.release()
        if exc_type is not None and self.created:  # a failed run leaves no folder it made itself
            try:
                self.out.rmdir()
            except OSError:  # not empty (something else wrote there): keep it
                pass


# --------------------------------------------------------------------------- depth
def write_depth_png(path: Path, steps: np.ndarray, text: dict[str, str] | None = None) -> None:
    """Write (H, W) uint16 ``steps`` as a 16-bit PNG: the SUB filter and Huffman-only deflate, which
    keep the pixels (PNG is lossless) in about half the CPU time of zlib level 1 with libpng's
    adaptive filters, and 2-7 % smaller files on 320x256 network depth (benchmarks/run_profile.py).
    ``text``: tEXt chunks (keyword -> text, ``recon.pngtext``), e.g. the unit of a step."""
    import cv2

    ok, buf = cv2.imencode(".png", steps, [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER,
                                           cv2.IMWRITE_PNG_FILTER_SUB, cv2.IMWRITE_PNG_STRATEGY,
                                           cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY])
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode a depth PNG of shape {steps.shape}")
    with writing(path, "a depth map"):
        path.write_bytes(add_png_text(buf, text) if text else buf)


def expected_depth_maps(plan: RunPlan) -> int:
    """How many frames of the plan will carry depth: every frame with GT depth, else the frames
    DepthNet runs on."""
    if plan.depth_source == "gt":
        return plan.frames
    return sum(1 for i in range(plan.frames) if plan.runs_depth_on(i))


class DepthSink:
    """Per-frame depth to ``depth/%06d.png`` and ``depth.npz`` (``depth``: (M, H, W) float32 in run
    units, ``frames``: (M,) frame indices).

    The maps are written once, straight into the ``depth.npy`` entry of the (uncompressed) npz,
    whose header states the count ``expected_depth_maps`` predicts; were it wrong, ``finish``
    rewrites the entry with the count seen (one extra copy, never a wrong file)."""

    stage = "writing"

    def __init__(self, plan: RunPlan, staged: StagedOutput, expected: int | None = None):
        self.unit = plan.scale.units.depth_png_unit
        self.png_text = plan.scale.units.png_text  # each PNG says its unit
        self.dir = staged.path("depth")
        self.frames: list[int] = []
        self.size = plan.size
        self.expected = expected_depth_maps(plan) if expected is None else int(expected)
        self.npz_path = staged.path("depth.npz")
        with writing(self.dir, "the depth map folder"):
            self.dir.mkdir()
        with writing(self.npz_path, "the depth maps"):
            self._zip = zipfile.ZipFile(self.npz_path, "w", compression=zipfile.ZIP_STORED, allowZip64=True)
            try:
                self._entry = self._zip.open("depth.npy", "w", force_zip64=True)
                self._write_header(self._entry, self.expected)
            except BaseException:
                self.close()
                raise

    def _write_header(self, f, count: int) -> None:
        W, H = self.size
        np.lib.format.write_array_header_2_0(f, {"descr": "<f4", "fortran_order": False, "shape": (count, H, W)})

    def consume(self, est: FrameEstimate) -> None:
        if est.depth is None:
            return
        write_depth_png(self.dir / f"{est.index:06d}.png", est.depth_steps(self.unit), self.png_text)
        W, H = self.size
        d = np.ascontiguousarray(est.depth, "<f4")
        if d.shape != (H, W):
            raise ValueError(f"depth map {d.shape} for a run of {W}x{H}")
        with writing(self.npz_path, "the depth maps"):
            self._entry.write(d.tobytes())
        self.frames.append(est.index)

    def finish(self, surface: Surface | None = None) -> None:
        """Complete ``depth.npz``."""
        with writing(self.npz_path, "the depth maps"):
            self._entry.close()
            if len(self.frames) != self.expected:
                self._zip.close()
                self._recount()
                self._zip = zipfile.ZipFile(self.npz_path, "a", compression=zipfile.ZIP_STORED, allowZip64=True)
            with self._zip.open("frames.npy", "w") as f:
                np.lib.format.write_array(f, np.asarray(self.frames, np.int64))
            self._zip.close()

    def _recount(self) -> None:
        """Rewrite ``depth.npy`` with the header of the maps actually written."""
        fixed = self.npz_path.with_name(self.npz_path.name + ".recount")
        with zipfile.ZipFile(self.npz_path) as old, old.open("depth.npy") as src, \
                zipfile.ZipFile(fixed, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf, \
                zf.open("depth.npy", "w", force_zip64=True) as f:
            np.lib.format.read_magic(src)
            np.lib.format.read_array_header_2_0(src)
            self._write_header(f, len(self.frames))
            shutil.copyfileobj(src, f, 16 << 20)
        os.replace(fixed, self.npz_path)

    def close(self) -> None:
        """Release the file after an error (the staging folder, and this partial npz, is removed):
        its handle is closed without completing the zip, which a full disk would refuse again and
        which is not the error to report. After ``finish`` there is nothing to do."""
        if self._zip.fp is None:
            return
        fp, self._zip.fp = self._zip.fp, None  # nothing more goes into the partial npz
        with contextlib.suppress(OSError):
            fp.close()


# --------------------------------------------------------------------------- fusion
def budget_error(plan: RunPlan, index: int, fused: int, exc: TSDFBudgetError) -> ReconError:
    """The one-line error of a TSDF over its budget (``--tsdf-full stop``): where the run stopped,
    and what the scene would need at the rate it grew so far."""
    rate = f"; at the rate so far the {plan.frames} frames would need about " \
           f"{int(exc.needed * plan.frames / max(1, index + 1))}" if index + 1 < plan.frames else ""
    return ReconError(f"{plan.name} frame {index} of {plan.frames} ({fused} keyframes fused): {exc}{rate}; "
                      "nothing was written")


class FusionSink:
    """Integrates keyframes into a TSDF sized from the first keyframe with depth, and keeps a
    voxel-merged point cloud (one point per voxel: bounded by the scene, not the frame count; with
    ``--tsdf-full evict`` by the TSDF's budget: the cloud keeps the voxels of the blocks held)."""

    POINTS_MERGE_EVERY = 200_000
    stage = "fusion"

    def __init__(self, plan: RunPlan):
        self.plan = plan
        self.last_cloud: tuple[int, PointCloud] | None = None  # (frame, its world cloud): the latest fused
        self.tsdf = None
        self.voxel: float | None = None
        self.step = 1
        self.points = None
        self.rays: PixelRays | None = None
        self.keyframes: list[int] = []  # 36 bytes a keyframe
        self.median_depth: float | None = None
        self._evicted = 0

    def _start(self, depth: np.ndarray) -> bool:
        cfg, plan = self.plan.cfg.fusion, self.plan
        valid = depth[np.isfinite(depth) & (depth > 0) & (depth <= plan.max_depth)]
        if not valid.size:
            return False  # nothing to size the voxels from yet: wait for a keyframe with depth
        self.median_depth = float(np.median(valid))
        self.voxel = cfg.voxel_size or default_voxel_size(self.median_depth, metric=plan.scale.units.metric)
        depth_max = plan.max_depth if np.isfinite(plan.max_depth) else 1e3 * self.median_depth
        self.tsdf = TSDFVolume(self.voxel, cfg.truncation, cfg.block_count, depth_max, plan.cfg.device, cfg.on_full)
        # Back-project every step-th pixel: the cloud keeps one point per voxel anyway.
        points_voxel = cfg.points_voxel or self.voxel
        self.step = pixel_step(points_voxel, self.median_depth, float(max(plan.K[0, 0], plan.K[1, 1])))
        self.points = VoxelCloudAccumulator(points_voxel, merge_every=self.POINTS_MERGE_EVERY)
        self.rays = PixelRays(plan.K, plan.size, self.step)
        return True

    def fuse_depth(self, depth: np.ndarray) -> np.ndarray:
        """The depth that is fused: unknown and beyond the cap set to 0."""
        return np.where(np.isfinite(depth) & (depth <= self.plan.max_depth), depth, 0.0).astype(np.float32)

    def consume(self, est: FrameEstimate) -> None:
        """Fuse a keyframe; its world cloud is ``last_cloud`` (for the recording)."""
        if not est.is_keyframe or est.depth is None:
            return
        if self.tsdf is None and not self._start(est.depth):
            return
        d = self.fuse_depth(est.depth)
        try:
            fused = self.tsdf.integrate(d, est.image, self.plan.K, est.T_world_cam)
        except TSDFBudgetError as exc:
            raise budget_error(self.plan, est.index, len(self.keyframes), exc) from None
        if fused:
            self.keyframes.append(est.index)
        if self.tsdf.evicted != self._evicted:  # --tsdf-full evict: the cloud follows the blocks held
            self._evicted = self.tsdf.evicted
            self.points.keep_within(self.tsdf.resident_blocks(), BLOCK_RESOLUTION * self.tsdf.voxel_size)
        cloud = self.rays.world_points(d, est.image, est.T_world_cam, self.plan.max_depth)
        self.points.add(cloud)
        self.last_cloud = (est.index, cloud)

    def cloud_of(self, index: int) -> PointCloud | None:
        """The world cloud fused from frame ``index``, if it was the latest fused."""
        return self.last_cloud[1] if self.last_cloud is not None and self.last_cloud[0] == index else None

    def finish(self, surface: Surface) -> None:
        pass

    def close(self) -> None:
        pass

    def surface(self) -> Surface:
        """The mesh and the fused cloud (``recon.fusion.Mesh``, ``recon.pointcloud.PointCloud``)."""
        if self.tsdf is None:
            raise ReconError(f"{self.plan.cfg.sequence}: no keyframe has depth within the depth cap "
                             f"({self.plan.max_depth:g} {self.plan.scale.units.name}); check --max-depth, "
                             "--stride and the depth source")
        try:
            mesh = self.tsdf.extract_mesh(self.plan.cfg.fusion.min_weight)
        except ReconError:
            raise ReconError(self._empty_surface_advice()) from None
        return Surface(mesh, self.points.cloud())

    def _empty_surface_advice(self) -> str:
        """Why a TSDF can come out empty, with the numbers that tell which cause it is."""
        plan, cfg = self.plan, self.plan.cfg.fusion
        u = plan.scale.units.name
        what = (f"{plan.cfg.sequence}: the fused surface is empty ({len(self.keyframes)} keyframes fused, median "
                f"depth {self.median_depth:.3g} {u}, voxels of {self.voxel:.3g} {u})")
        if plan.scale.units.metric and self.voxel > self.median_depth / 20:
            return what + ("; the voxels are coarse for this depth: is the scale right (--scale is network units "
                           "-> mm; leave it out for relative units)? else pass a smaller --voxel-size")
        if len(self.keyframes) < 3 and cfg.min_weight is None:
            return what + "; fuse more keyframes (a lower --stride or more --frames)"
        return what + "; lower --min-weight, or raise --truncation"

    def summary(self) -> FusionInfo:
        fcfg = self.plan.cfg.fusion
        return FusionInfo(units=self.plan.scale.units.name, voxel_size=self.voxel, truncation=self.tsdf.truncation,
                          median_depth_first_keyframe=self.median_depth, block_count=fcfg.block_count,
                          active_blocks=self.tsdf.active_blocks, allocated_blocks=self.tsdf.capacity,
                          budget_mib=round(budget_bytes(fcfg.block_count) / 2**20, 1), on_full=fcfg.on_full,
                          evicted_blocks=self.tsdf.evicted, device=str(self.tsdf.device), stride=fcfg.stride,
                          max_depth=self.plan.max_depth if np.isfinite(self.plan.max_depth) else None,
                          keyframes_fused=len(self.keyframes),
                          min_weight=fcfg.min_weight if fcfg.min_weight is not None else float(min(3, self.tsdf.frames)),
                          points_pixel_step=self.step)


class SurfaceSink:
    """The fused surface -> ``mesh.ply`` and ``points.ply`` (run units, or metres with
    ``--mesh-units m``: ``RunPlan.ply_units``, stated in the header), with normals towards the
    cameras: the mesh's from its triangles, the cloud's turned towards the nearest fused keyframe
    (``trajectory`` and ``fusion`` give the keyframes' camera centres)."""

    stage = "writing"

    def __init__(self, plan: RunPlan, staged: StagedOutput, trajectory: "TrajectorySink | None" = None,
                 fusion: FusionSink | None = None):
        self.plan, self.staged, self.trajectory, self.fusion = plan, staged, trajectory, fusion

    def consume(self, est: FrameEstimate) -> None:
        pass

    def finish(self, surface: Surface) -> None:
        plan = self.plan
        units, s, description = plan.ply_units
        comments = (f"scale mode {plan.scale.mode}", description,
                    f"sequence {plan.name}, {plan.frames} frames, camera-to-world of frame 0 = world")
        mesh, cloud = surface.mesh, surface.cloud
        cameras = (self.trajectory.T_world[self.fusion.keyframes, :3, 3] if self.trajectory is not None
                   and self.fusion is not None else np.zeros((0, 3)))
        with writing(self.staged.path("mesh.ply"), "the mesh"):
            write_ply(self.staged.path("mesh.ply"), mesh.vertices * s, mesh.colors, mesh.faces, units=units,
                      comments=comments, normals=vertex_normals_np(mesh.vertices, mesh.faces))
        with writing(self.staged.path("points.ply"), "the point cloud"):
            write_ply(self.staged.path("points.ply"), cloud.points * s, cloud.colors, units=units, comments=comments,
                      normals=point_normals(cloud.points, cameras) if len(cameras) else None)

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------- trajectory
class TrajectorySink:
    """Collects the camera-to-world poses ((N, 4, 4), 128 bytes a frame) for the trajectory file
    (``trajectory.txt``) and the pose metrics. ``present``: (N,) bool, the frames the stream
    delivered (a frame skipped as bad, ``--on-bad-frame skip``, has no pose: the identity stands in
    its row of ``T_world``, and it is left out of the file and the metrics)."""

    stage = "writing"

    def __init__(self, plan: RunPlan, staged: StagedOutput | None = None):
        self.T_world = np.tile(np.eye(4), (plan.frames, 1, 1))
        self.present = np.zeros(plan.frames, bool)
        self.timestamps = plan.timestamps
        self.metric = plan.scale.units.metric
        self.path = staged.path("trajectory.txt") if staged is not None else None

    def consume(self, est: FrameEstimate) -> None:
        self.T_world[est.index] = est.T_world_cam
        self.present[est.index] = True

    def finish(self, surface: Surface | None = None) -> None:
        """TUM file of the delivered frames, with their own timestamps: metres when the run is
        metric; in relative mode the relative units are written as they are; its header line says which."""
        if self.path is not None:
            with writing(self.path, "the trajectory"):
                write_tum(self.path, self.T_world[self.present], self.timestamps[self.present],
                          "m" if self.metric else "relative")

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------- recording
def _to_hwc(x) -> np.ndarray:
    """Tensor (C, H, W) / (1, C, H, W) -> numpy (H, W, C) (or (H, W) for C = 1)."""
    a = x.detach().float().cpu().numpy()
    if a.ndim == 4:
        a = a[0]
    a = np.moveaxis(a, 0, -1)
    return a[..., 0] if a.shape[-1] == 1 else a


class RecordingSink:
    """The rerun recording of the keyframes: camera, JPEG frame, depth, the keyframe's cloud,
    the trajectory so far, the scale factor, and (every N-th keyframe) AFNet/OFNet outputs.

    Images, depth and clouds are logged per frame; the small per-frame data (camera poses, the
    trajectory and keyframe-pose snapshots, the scalars) is kept and sent in batches
    (``recon.viz.send_*``, a chunk per entity each) every ``FLUSH_EVERY`` frames and at the end,
    which spares rerun a chunk per frame and keeps what waits bounded (~60 bytes a value). A
    snapshot of the trajectory (or of the keyframe poses) holds at most ``PATH_POINTS`` (or
    ``KEYFRAME_ARROWS``) of them, evenly thinned (``recon.viz.thinned``): each one drawing the
    whole path made a 20,000-frame recording quadratic in the frame count; the path at the last
    frame holds every camera centre."""

    TRAJECTORY_EVERY = 10  # keyframes between trajectory snapshots (each draws the path so far)
    FLUSH_EVERY = 500  # frames between sends of the batched data
    PATH_POINTS = 2000  # camera centres in a trajectory snapshot, at most (all in the last one)
    KEYFRAME_ARROWS = 500  # keyframe poses in a keyframe snapshot, at most
    stage = "recording"

    def __init__(self, plan: RunPlan, path: Path, fusion: FusionSink, trajectory: TrajectorySink):
        self.viz, self.plan, self.cfg, self.path = viz, plan, plan.cfg.recording, Path(path)
        self.fusion, self.trajectory = fusion, trajectory
        with writing(self.path, "the rerun recording"):
            self.rec = viz.open_recording(path, spawn=self.cfg.spawn, application_id="recon")
        viz.log_pinhole(self.rec, plan.K, plan.size)
        if plan.mask is not None:
            viz.log_mask(self.rec, plan.mask)
        self.units_per_metre = 1000.0 if plan.scale.units.metric else 1.0
        self.logged = 0
        self.consumed = 0
        # sent every FLUSH_EVERY frames: (frame, T_world_cam) of logged cameras, frames of trajectory
        # snapshots, (frame, keyframes fused by then) of keyframe-pose snapshots, and name -> (frames,
        # values) of every scalar series
        self._poses: list[tuple[int, np.ndarray]] = []
        self._path_frames: list[int] = []
        self._keyframe_rows: list[tuple[int, int]] = []
        self._scalars: dict[str, tuple[list[int], list[float]]] = {}
        self.appearance = (self.cfg.appearance and plan.weights is not None and plan.weights.has_flow_nets)

    def consume(self, est: FrameEstimate) -> None:
        self._log_keyframe(est)
        if est.tracking is not None:
            self._log_tracking(est, est.tracking)
        self.consumed += 1
        if self.consumed % self.FLUSH_EVERY == 0:
            self._send_batches()
            self.viz.drain(self.rec)  # and nothing waits in rerun's queues past the bound either

    def _log_keyframe(self, est: FrameEstimate) -> None:
        cloud = self.fusion.cloud_of(est.index)
        if cloud is None:
            return
        fusion = self.fusion
        viz, rec, i = self.viz, self.rec, est.index
        viz.set_frame(rec, i)
        unit = self.plan.scale.units.depth_png_unit
        viz.log_camera(rec, None, est.image, est.depth_steps(unit), jpeg_quality=self.cfg.jpeg_quality,
                       depth_unit=unit, units_per_metre=self.units_per_metre)
        self._poses.append((i, np.array(est.T_world_cam, np.float64)))
        if self.logged % self.TRAJECTORY_EVERY == 0:
            self._path_frames.append(i)
        small = voxel_downsample(cloud, 2.0 * fusion.voxel)
        viz.log_points(rec, f"kf_{i:06d}", small.points, small.colors, radius=0.5 * fusion.voxel)
        if est.factor is not None:
            self._scalar("scale_factor", i, est.factor)
        if self.appearance and est.source_image is not None and self.logged >= 1 and \
                (self.logged - 1) % self.cfg.appearance_every == 0:
            self._log_appearance(est)
        self.logged += 1

    def _log_tracking(self, est: FrameEstimate, diag: dict) -> None:
        """Per-frame tracking scalars (``recon.tracking``: fitness, residual, fallbacks so far) on the
        timeline, and the fused keyframes' poses (every ``TRAJECTORY_EVERY`` keyframes)."""
        if diag.get("index") != est.index:
            return
        fusion = self.fusion
        for name in ("fitness", "residual", "fallbacks"):
            if np.isfinite(diag[name]):
                self._scalar(f"tracking/{name}", est.index, diag[name])
        if fusion.keyframes and fusion.keyframes[-1] == est.index and self.logged % self.TRAJECTORY_EVERY == 1:
            self._keyframe_rows.append((est.index, len(fusion.keyframes)))

    def _scalar(self, name: str, frame: int, value: float) -> None:
        frames, values = self._scalars.setdefault(name, ([], []))
        frames.append(int(frame))
        values.append(float(value))

    def _send_batches(self, last: bool = False) -> None:
        """What was kept since the last send, one ``recon.viz.send_*`` call per entity; ``last``:
        the end of the run, which adds the whole path at the last frame."""
        viz, rec, trajectory = self.viz, self.rec, self.trajectory
        T, kept = trajectory.T_world, trajectory.present  # frames skipped as bad have no pose
        if self._poses:
            viz.send_camera_poses(rec, [f for f, _ in self._poses], np.stack([t for _, t in self._poses]))
        paths = [viz.thinned(T[: f + 1][kept[: f + 1], :3, 3], self.PATH_POINTS) for f in self._path_frames]
        frames = list(self._path_frames)
        if last:
            frames.append(self.plan.frames - 1)
            paths.append(T[kept, :3, 3])
        viz.send_trajectory(rec, frames, paths)
        if self._keyframe_rows:
            keyframes = self.fusion.keyframes
            viz.send_keyframe_poses(rec, [f for f, _ in self._keyframe_rows],
                                    [viz.thinned(T[keyframes[:n]], self.KEYFRAME_ARROWS) for _, n in self._keyframe_rows],
                                    2.0 * self.fusion.voxel)  # one arrow length: 2 voxels
        for name, (frames, values) in self._scalars.items():
            viz.send_scalars(rec, name, frames, values)
        self._poses, self._path_frames, self._keyframe_rows, self._scalars = [], [], [], {}

    def _log_appearance(self, est: FrameEstimate) -> None:
        import torch

        as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None]  # noqa: E731
        app = self.plan.predictor.appearance(as_t(est.source_image), as_t(est.image))
        self.viz.log_appearance(self.rec, _to_hwc(app.af), _to_hwc(app.of), _to_hwc(app.visibility),
                                _to_hwc(app.refined), jpeg_quality=self.cfg.jpeg_quality)

    def finish(self, surface: Surface) -> None:
        mesh = surface.mesh
        self._send_batches(last=True)
        self.viz.set_frame(self.rec, self.plan.frames - 1)
        self.viz.log_mesh(self.rec, mesh.vertices, mesh.faces, mesh.colors)
        rec, self.rec = self.rec, None
        with writing(self.path, "the rerun recording"):
            self.viz.close_recording(rec)

    def close(self) -> None:
        """Close without reporting (after an error elsewhere: the staging folder is removed)."""
        if self.rec is not None:
            rec, self.rec = self.rec, None
            with contextlib.suppress(RuntimeError, OSError):
                self.viz.close_recording(rec)


# --------------------------------------------------------------------------- evaluation
class EvaluationSink:
    """Metrics against the sequence's GT (only when it has GT; never needed to run), through
    ``recon.evaluation`` so that they equal ``recon eval-depth`` / ``eval-pose`` /
    ``eval-pointcloud`` on the run's output files:

    * depth: every frame with network depth, against its GT at the GT's native size (the
      reference's protocol: per-frame median scaling, whatever the run's scale mode);
    * pose: the trajectory against the GT poses (Sim(3) ATE and the reference's snippet ATE);
    * mesh: the fused mesh against the sequence's GT mesh (or cloud), and, as
      ``completeness_seen``, against the GT depth of the fused keyframes back-projected with the
      GT poses (the part of the GT the cameras saw).
    """

    stage = "evaluation"

    def __init__(self, plan: RunPlan, fusion: FusionSink, trajectory: TrajectorySink):
        self.plan, self.fusion, self.trajectory = plan, fusion, trajectory
        self.result = RunEvaluation()
        self.depth = DepthEvaluator(DepthProtocol(), label=plan.name)
        self.gt_T: np.ndarray | None = np.zeros((plan.frames, 4, 4)) if plan.seq.has_poses else None
        self.seen = None

    def consume(self, est: FrameEstimate) -> None:
        fusion = self.fusion
        if est.net_depth is not None and self.plan.seq.has_depth:
            native = self.plan.gt_depth_native(est.index)  # the GT at its own size (working box, field of view)
            self.depth.add(est.index, est.net_depth, native)
        if self.gt_T is not None:
            self.gt_T[est.index] = est.gt_T_world_cam
        just_fused = bool(fusion.keyframes) and fusion.keyframes[-1] == est.index
        if just_fused and est.gt_depth is not None and est.gt_T_world_cam is not None:
            if self.seen is None:
                self.seen = VoxelCloudAccumulator(fusion.voxel, merge_every=FusionSink.POINTS_MERGE_EVERY)
            self.seen.add(depth_to_world_points(est.gt_depth, est.image, self.plan.K, est.gt_T_world_cam,
                                                self.depth.protocol.max_depth, step=fusion.step))

    def close(self) -> None:
        pass

    def finish(self, surface: Surface) -> None:
        """The metrics, in ``result``."""
        self.result = self._metrics(surface.mesh, self.trajectory)

    def _metrics(self, mesh, trajectory: TrajectorySink) -> RunEvaluation:
        plan, cfg = self.plan, self.plan.cfg.evaluation
        depth = self.depth.result() if self.depth.n_frames else None
        pose = None
        kept = trajectory.present  # frames skipped as bad have no estimate
        if plan.pose_source == "net" and self.gt_T is not None and int(kept.sum()) >= 3:
            pose = ev.pose_metrics(trajectory.T_world[kept], self.gt_T[kept])
        gt_path = getattr(plan.seq, "gt_mesh_path", None)
        mesh_eval = None
        if gt_path is not None and Path(gt_path).is_file() and plan.scale.units.metric:
            surface = ev.surface_metrics((mesh.vertices, mesh.faces), gt_path, n_samples=cfg.samples)
            seen_points = self.seen.cloud().points if self.seen is not None else np.zeros((0, 3))
            seen = None
            if len(seen_points):
                seen = ev.surface_metrics((mesh.vertices, mesh.faces), seen_points,
                                          n_samples=cfg.samples, crop_margin=None)
            frame = ("GT world (first camera)" if plan.pose_source == "gt"
                     else "estimated trajectory, anchored at frame 0, not aligned to GT")
            mesh_eval = MeshEvaluation(surface, frame, seen.completeness if seen is not None else None,
                                       seen.recall if seen is not None else None)
        return RunEvaluation(depth, pose, mesh_eval)
