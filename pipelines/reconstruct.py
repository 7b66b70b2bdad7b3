"""``recon run``: a frame stream -> depth + poses -> scale -> TSDF -> mesh, cloud, trajectory.

    from pipelines.reconstruct import RunConfig, reconstruct
    summary = reconstruct(RunConfig(sequence="clip.mp4", intrinsics="K.txt"))
    summary.mesh.vertices, summary.scale["mode"], summary.to_dict()

A chain of small stages, each testable alone:

1. ``pipelines.run_plan.make_plan``: a frozen ``RunPlan`` (input, weights, sources, working size and
   K, timestamps, scale mode, units and factor), decided once;
2. ``pipelines.run_stream.estimate_frames``: the stream of per-frame ``FrameEstimate``s (it owns
   batching and pose chaining);
3. ``pipelines.run_sinks``: sinks consuming the stream (depth writer, TSDF fusion + point cloud,
   trajectory, rerun recording, evaluation against GT when there is GT), all writing into a
   ``StagedOutput`` that is published atomically at the end;
4. a typed ``RunSummary`` returned to Python callers (with the mesh in memory) and written as
   ``summary.json``.

Outputs in ``out`` (default ``outputs/<sequence name>``): ``mesh.ply``, ``points.ply``,
``trajectory.txt`` (TUM: camera-to-world, metres, seconds; relative units in relative mode),
``depth/%06d.png`` (uint16 in steps of ``summary.units.depth_png_unit``: 0.01 mm, or 1e-4
relative units; 0 = unknown), ``depth.npz`` (``depth`` (M, H, W) float32 in the run's units,
``frames`` (M,)), ``config.yaml`` (the settings; ``recon run --config`` re-runs them),
``summary.json``, ``mask.png`` (the field of view at the working size: 255 = valid, 0 = masked,
no depth there) and ``recording.rrd``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.run_config import DEMO_SEQUENCE, RunConfig
from pipelines.run_plan import DEMO_WEIGHTS, RunPlan, make_plan
from pipelines.run_quality import ConsistencySink, run_heldout, run_quality
from pipelines.run_sinks import (DepthSink, EvaluationSink, FusionSink, RecordingSink, SinkThread, StagedOutput,
                                 TrajectorySink)
from pipelines.run_stream import estimate_frames
from recon.config import save_config, to_dict
from recon.errors import ReconError
from recon.fov import write_mask_png
from recon.io import write_json_atomic
from recon.pointcloud import write_ply
from recon.progress import progress_bar
from recon.provenance import display_path, provenance
from recon.quality import Quality

__all__ = ["RunConfig", "RunSummary", "reconstruct", "ensure_demo_sequence", "DEMO_SEQUENCE", "DEMO_WEIGHTS"]


class StageTimer:
    """Wall time per named stage (``start`` / ``lap``)."""

    # With the sinks on their own thread (``RunPlan.sink_queue``), fusion / writing / recording /
    # evaluation are that thread's time, overlapping the others; ``sink_wait`` is the time the
    # stream waited for it (a full queue, and the end of the run).
    STAGES = ("setup", "adaptation", "read", "depth", "pose", "fusion", "writing", "recording", "evaluation",
              "sink_wait")

    def __init__(self):
        self.seconds = {k: 0.0 for k in self.STAGES}

    @staticmethod
    def start() -> float:
        return time.perf_counter()

    def lap(self, stage: str, t0: float) -> float:
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - t0
        return now


@dataclass
class RunSummary:
    """What a run did and produced (``summary.json`` is ``to_dict()``; ``mesh`` stays in memory)."""

    sequence: str
    name: str
    frames: int
    keyframes: int
    depth_maps: int
    size: list[int]
    K: list[list[float]]
    units: dict
    scale: dict
    depth_source: str
    pose_source: str
    input: dict
    fusion: dict
    mesh_stats: dict
    points: int
    timestamps: str
    timings_s: dict
    total_s: float
    frames_per_s: float
    evaluation: dict
    provenance: dict
    settings: dict
    notices: list[str] = field(default_factory=list)
    tracking: dict = field(default_factory=dict)  # recon.tracking.ModelTracker.summary(); {"method": "none"} off
    compile: dict = field(default_factory=dict)  # --compile: {"seconds": compiling (inside depth/pose), "error"}
    fov: dict = field(default_factory=dict)  # the field of view (--mask): mode, source, shape, masked shares
    view: dict = field(default_factory=dict)  # native frame -> working size: fit, crop box, size, K_working
    outputs: dict[str, str] = field(default_factory=dict)  # name -> path relative to the working folder
    quality: Quality | None = None  # recon.quality.Quality: held-out photometric error, depth consistency, ...
    adaptation: dict = field(default_factory=dict)  # --adapt: pipelines.adapt.AdaptOutcome.to_dict(); {} off
    mesh: Any = None  # recon.fusion.Mesh (vertices, faces, colors), not serialised

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "mesh"}
        d["mesh"] = d.pop("mesh_stats")
        d["quality"] = self.quality.to_dict() if self.quality is not None else None
        return d


def ensure_demo_sequence(data_root: str | None = None, verbose: bool = True) -> Path:
    """The demo's synthetic sequence folder, generated first if missing or made by another
    version of the generator (the demo model is trained on the current one)."""
    from recon.data import resolve_data_root
    from recon.synth import SynthConfig, generate, sequence_is_current

    folder = resolve_data_root(data_root) / "synthetic" / "demo"
    if not sequence_is_current(folder):
        if verbose:
            why = "made by an older generator" if (folder / "sequence.json").is_file() else "first run only"
            print(f"Generating the synthetic demo sequence in {folder} ({why}) ...", flush=True)
        generate(SynthConfig(), folder, progress=verbose, overwrite=True)
    return folder


def output_folder(cfg: RunConfig, plan: RunPlan) -> Path:
    return Path(cfg.out) if cfg.out else Path("outputs") / plan.name.replace("/", "_").replace("\\", "_")


def reconstruct(cfg: RunConfig) -> RunSummary:
    """Run the whole reconstruction (see the module docstring); returns the ``RunSummary``.

    Notices go to stderr at the end of the run; a run that fails with a ``ReconError`` carries them
    as ``exc.notices`` so that the CLI prints them after the one-line error, not before it."""

    notices: list[str] = []

    def say(msg: str) -> None:
        if msg.startswith("NOTICE"):
            notices.append(msg)
        else:
            _say(cfg, msg)

    try:
        t_start = time.perf_counter()
        timer = StageTimer()
        plan = make_plan(cfg)
        for n in plan.notices:
            say("NOTICE: " + n)
        import open3d  # noqa: F401  (imported here so its start-up cost counts as setup, not fusion)

        with StagedOutput(output_folder(cfg, plan)) as staged:
            if staged.lock.notice():
                say("NOTICE: " + staged.lock.notice())
            from pipelines.adapt import adapt_plan

            t = timer.lap("setup", t_start)
            plan = adapt_plan(plan, staged, say=say)  # --adapt (or a notice suggesting it)
            timer.lap("adaptation", t)
            summary = _run_stages(plan, staged, timer, t_start)
            published = staged.publish()
    except ReconError as exc:
        exc.notices = notices
        raise
    for n in notices:
        _say(cfg, n)
    out = staged.out
    summary.outputs = {name: (out / name).as_posix() for name in published}
    return summary


def _say(cfg: RunConfig, msg: str) -> None:
    """A line for the user: notices (``NOTICE: ...``) on stderr, the rest on stdout."""
    if cfg.verbose:
        print(msg, file=sys.stderr if msg.startswith("NOTICE") else sys.stdout, flush=True)


@dataclass
class _Sinks:
    """The sinks of one run (``pipelines.run_sinks``); evaluation / recording may be off (None)."""

    depth: DepthSink
    fusion: FusionSink
    trajectory: TrajectorySink
    evaluation: EvaluationSink | None
    recording: RecordingSink | None
    consistency: ConsistencySink | None = None


def _open_sinks(plan: RunPlan, staged) -> _Sinks:
    cfg = plan.cfg
    evaluate = cfg.evaluation.enabled and (plan.seq.has_depth or plan.seq.has_poses)
    return _Sinks(DepthSink(plan, staged), FusionSink(plan), TrajectorySink(plan),
                  EvaluationSink(plan) if evaluate else None,
                  RecordingSink(plan, staged.path("recording.rrd")) if cfg.recording.enabled else None,
                  ConsistencySink(plan))


def _run_stages(plan: RunPlan, staged, timer: StageTimer, t_start: float) -> RunSummary:
    """Stream the estimates through the sinks, then write the outputs into ``staged``."""

    sinks = _open_sinks(plan, staged)
    factor_log: list[float] = []
    try:
        stream, tracker = _tracked(plan, estimate_frames(plan, timer, factor_log), sinks.fusion, timer)
        _consume(plan, stream, tracker, sinks, timer)
        quality = _quality(plan, sinks, tracker, timer)
        mesh, cloud, metrics = _finish(plan, staged, sinks, timer)
    finally:
        sinks.depth.close()
        if sinks.recording is not None:
            sinks.recording.close()
    summary = _summary(plan, sinks.fusion, sinks.depth, mesh, cloud, metrics, timer, t_start)
    if factor_log:
        f = np.asarray(factor_log)
        summary.scale.update(per_frame_median=float(np.median(f)), per_frame_min=float(f.min()),
                             per_frame_max=float(f.max()), per_frame_count=int(len(f)))
    summary.tracking = tracker.summary() if tracker is not None else {"method": "none"}
    summary.quality = quality
    if plan.adaptation is not None:
        summary.adaptation = plan.adaptation.to_dict()
    _write_settings(plan, staged, summary)
    return summary


def _quality(plan: RunPlan, sinks: _Sinks, tracker, timer: StageTimer) -> Quality:
    """The run's GT-free quality (``pipelines.run_quality``), also logged to the recording."""

    t = timer.start()
    quality = run_quality(plan, sinks.consistency.result(), run_heldout(plan),
                          tracker.summary() if tracker is not None else None)
    t = timer.lap("evaluation", t)
    if sinks.recording is not None and sinks.recording.rec is not None:
        from recon import viz

        viz.log_quality(sinks.recording.rec, quality)
        timer.lap("recording", t)
    return quality


def _consume(plan: RunPlan, stream, tracker, sinks: _Sinks, timer: StageTimer) -> None:
    """Every frame estimate through every sink, in order, with a progress bar; on a background
    thread (``SinkThread``) ``plan.sink_queue`` frames behind the stream unless that is 0."""

    with progress_bar(total=plan.frames, enabled=plan.cfg.progress, desc=f"recon run {plan.name}", unit="frame") as bar:
        def feed(item) -> None:
            _feed_sinks(sinks, *item, timer)
            bar.update(1)

        # The tracker's last diagnostics are copied with the frame: the stream refines the next
        # frames while the sinks are still behind.
        items = ((est, dict(tracker.last) if tracker is not None else None) for est in stream)
        if plan.sink_queue == 0:
            for item in items:
                feed(item)
            return
        worker = SinkThread(feed, plan.sink_queue)
        try:
            for item in items:
                worker.put(item)
            worker.close()
        except BaseException:
            worker.abort()
            raise
        finally:
            timer.seconds["sink_wait"] += worker.waited_s


def _feed_sinks(sinks: _Sinks, est, tracking: dict | None, timer: StageTimer) -> None:
    """One frame estimate through every sink (``tracking``: the tracker's diagnostics of it)."""
    t = timer.start()
    sinks.depth.consume(est)
    sinks.trajectory.consume(est)
    t = timer.lap("writing", t)
    cloud = sinks.fusion.consume(est)
    t = timer.lap("fusion", t)
    if sinks.consistency is not None:
        sinks.consistency.consume(est)
        t = timer.lap("evaluation", t)
    if sinks.evaluation is not None:
        sinks.evaluation.consume(est, sinks.fusion)
        t = timer.lap("evaluation", t)
    if sinks.recording is not None:
        sinks.recording.consume(est, cloud, sinks.fusion, sinks.trajectory)
        if tracking is not None:
            sinks.recording.log_tracking(est, tracking, sinks.fusion, sinks.trajectory)
        timer.lap("recording", t)


def _finish(plan: RunPlan, staged, sinks: _Sinks, timer: StageTimer):
    """Extract the surface and write the outputs into ``staged``: (mesh, cloud, metrics)."""

    t = timer.start()
    mesh, cloud = sinks.fusion.finish()
    t = timer.lap("fusion", t)
    comments, units = _ply_comments(plan), plan.scale.units.name
    write_ply(staged.path("mesh.ply"), mesh.vertices, mesh.colors, mesh.faces, units=units, comments=comments)
    write_ply(staged.path("points.ply"), cloud.points, cloud.colors, units=units, comments=comments)
    sinks.trajectory.finish(staged.path("trajectory.txt"), plan.scale.units.metric)
    sinks.depth.finish(staged.path("depth.npz"))
    write_mask_png(staged.path("mask.png"), plan.mask if plan.mask is not None else np.ones(plan.size[::-1], bool))
    t = timer.lap("writing", t)
    metrics = sinks.evaluation.finish(mesh, sinks.trajectory) if sinks.evaluation is not None else {}
    t = timer.lap("evaluation", t)
    if sinks.recording is not None:
        sinks.recording.finish(mesh, sinks.trajectory)
        timer.lap("recording", t)
    return mesh, cloud, metrics


def _tracked(plan: RunPlan, stream, fusion, timer: StageTimer):
    """(stream, tracker): the estimate stream with each pose refined against the fused model
    (``recon.tracking``), or unchanged (tracker None) with ``--tracking none`` or GT poses."""
    if plan.cfg.tracking.method == "none" or plan.pose_source == "gt":
        return stream, None
    from recon.tracking import ModelTracker, track_frames

    posenet = None
    if plan.posenet_on_demand:
        from pipelines.run_stream import posenet_motion

        def posenet(est, factor):
            return posenet_motion(plan, est.index, est.image, est.source_image, factor)
    tracker = ModelTracker(plan.cfg.tracking, plan.K, plan.size, fusion, plan.cfg.device, posenet, mask=plan.mask)
    return track_frames(stream, tracker, timer), tracker


def _ply_comments(plan: RunPlan) -> tuple[str, ...]:
    return (f"scale mode {plan.scale.mode}", plan.scale.units.description,
            f"sequence {plan.name}, {plan.frames} frames, camera-to-world of frame 0 = world")


def _summary(plan: RunPlan, fusion, depth_sink, mesh, cloud, metrics: dict, timer: StageTimer,
             t_start: float) -> RunSummary:

    elapsed = time.perf_counter() - t_start
    units = plan.scale.units
    scale = {"mode": plan.scale.mode, "units": units.name, "factor": plan.scale.factor, **plan.scale.details}
    seq_info = plan.seq.summary()
    input_info = {k: seq_info[k] for k in ("layout", "frames", "size", "fps", "frame_numbers", "missing_frames",
                                           "intrinsics", "intrinsics_source", "undistorted", "distortion",
                                           "gt_depth", "gt_poses") if k in seq_info}
    input_info["K_working"] = plan.K.tolist()
    return RunSummary(
        sequence=_relative_paths({"sequence": plan.cfg.sequence})["sequence"], name=plan.name, frames=plan.frames, keyframes=len(fusion.keyframes),
        depth_maps=len(depth_sink.frames), size=list(plan.size), K=plan.K.tolist(),
        units={"name": units.name, "description": units.description, "depth_png_unit": units.depth_png_unit},
        scale=scale, depth_source=plan.depth_source, pose_source=plan.pose_source, input=input_info,
        fusion=fusion.summary(), mesh_stats={"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces))},
        points=int(len(cloud)), timestamps=plan.timestamps_source,
        timings_s={k: round(v, 4) for k, v in timer.seconds.items()}, total_s=round(elapsed, 4),
        frames_per_s=round(plan.frames / elapsed, 3), evaluation=metrics,
        provenance=_provenance(plan),
        settings=_relative_paths(to_dict(plan.cfg)), notices=list(plan.notices), mesh=mesh,
        compile=_compile_info(plan.predictor), fov=_fov_info(plan), view=_view_info(plan))


def _fov_info(plan: RunPlan) -> dict:
    """``summary.json["fov"]``: --mask mode, how the field of view was found, and the share of the
    view masked at the native size and at the working size (``mask.png``)."""
    if plan.fov is None:
        return {}
    working = 0.0 if plan.mask is None else float(1.0 - plan.mask.mean())
    return {"mode": plan.cfg.mask if plan.cfg.mask in ("auto", "none") else "file", **plan.fov.summary(),
            "masked_share_working": round(working, 6), "mask_png": "mask.png"}


def _view_info(plan: RunPlan) -> dict:
    """``summary.json["view"]``: how native frames became the working images, and K_working."""
    if plan.view is None:
        return {}
    kept = plan.view.kept(plan.fov.mask) if plan.fov is not None else None
    return {**plan.view.summary(), "view_kept": None if kept is None else round(kept, 6), "K_working": plan.K.tolist()}


def _provenance(plan: RunPlan) -> dict:
    """The provenance block: the weights used (with --adapt: ``adapted.ckpt`` in the out folder and
    the weights it was adapted from)."""

    weights = plan.weights
    if weights is None:
        return provenance()
    out = provenance(weights.path, weights.sha256())
    ad = plan.adaptation
    if ad is not None and ad.accepted:
        out.update(weights="adapted.ckpt", adapted_from=ad.provenance.get("source_weights"),
                   adapted_from_sha256=ad.provenance.get("source_sha256"))
    return out


def _compile_info(predictor) -> dict:
    if predictor is None or not predictor.compile:
        return {}
    return {"seconds": round(predictor.compile_seconds, 3), "error": predictor.compile_error}


def _relative_paths(settings: dict) -> dict:
    """The settings with path values made relative (no absolute machine paths in outputs)."""

    out = dict(settings)
    for key in ("sequence", "intrinsics", "data_root", "weights", "out"):
        if isinstance(out.get(key), str) and Path(out[key]).is_absolute():
            out[key] = display_path(out[key])
    return out


def _write_settings(plan: RunPlan, staged, summary: RunSummary) -> None:
    save_config(summary.settings, staged.path("config.yaml"))
    write_json_atomic(staged.path("summary.json"), _json_safe(summary.to_dict()))


def _json_safe(obj: Any) -> Any:
    """NaN / inf -> None (JSON has no such numbers); numpy scalars -> Python."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
