"""``recon run``: a frame stream -> depth + poses -> scale -> TSDF -> mesh, cloud, trajectory.

    from pipelines.reconstruct import RunConfig, reconstruct
    summary = reconstruct(RunConfig(sequence="clip.mp4", intrinsics="K.txt"))
    summary.mesh.vertices, summary.scale.mode, summary.to_dict()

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.run_config import DEMO_SEQUENCE, RunConfig
from pipelines.run_plan import DEMO_WEIGHTS, RunPlan, make_plan
from pipelines.run_quality import ConsistencySink, HeldOutSink, run_heldout, run_quality
from pipelines.run_summary import (PATHS_NOTE, CompileInfo, EngineInfo, InputInfo, MeshStats, PerFrameFactors, RunEvaluation,
                                   RunSummary, ScaleInfo, fov_info, paths_for_file, view_info)
from pipelines.run_sinks import (DepthSink, EvaluationSink, FusionSink, RecordingSink, Sink, SinkThread, StagedOutput,
                                 Surface, SurfaceSink, TrajectorySink)
from pipelines.run_stream import FrameEstimate, estimate_frames
from recon.config import save_config
from recon.checkpoints import weights_label
from recon.errors import ReconError
from recon.fov import write_mask_png
from recon.io import write_json_atomic, writing
from recon.progress import progress_bar
from recon.provenance import Provenance
from recon.quality import Quality
from recon.data import resolve_data_root
from recon.synth import SynthConfig, generate, sequence_is_current
from recon.tracking import ModelTracker, track_frames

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


def ensure_demo_sequence(data_root: str | None = None, verbose: bool = True, progress: bool = True) -> Path:
    """The demo's synthetic sequence folder, generated first if missing or made by another
    version of the generator (the demo model is trained on the current one); ``progress``: the
    generator's bar (``recon run --no-progress`` hides it)."""

    folder = resolve_data_root(data_root) / "synthetic" / "demo"
    if not sequence_is_current(folder):
        if verbose:
            why = "made by an older generator" if (folder / "sequence.json").is_file() else "first run only"
            print(f"Generating the synthetic demo sequence in {folder} ({why}) ...", flush=True)
        generate(SynthConfig(), folder, progress=verbose and progress, overwrite=True)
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

        with StagedOutput(output_folder(cfg, plan), cfg.overwrite) as staged:
            if staged.lock.notice():
                say("NOTICE: " + staged.lock.notice())
            from pipelines.adapt import adapt_plan

            t = timer.lap("setup", t_start)
            plan = adapt_plan(plan, staged, say=say)  # --adapt (or a notice suggesting it)
            timer.lap("adaptation", t)
            summary = _run_stages(plan, staged, timer, t_start)
            if plan.seq.bad_frames is not None and plan.seq.bad_frames.notice():
                say("NOTICE: " + plan.seq.bad_frames.notice())
            for n in engine_notices(plan.predictor):
                say("NOTICE: " + n)
            published = staged.publish()
            if staged.claim.notice():
                say("NOTICE: " + staged.claim.notice())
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
    trajectory: TrajectorySink
    fusion: FusionSink
    surface: SurfaceSink
    consistency: ConsistencySink
    heldout: HeldOutSink | None
    evaluation: EvaluationSink | None
    recording: RecordingSink | None

    def all(self) -> list[Sink]:
        """Every sink that is on, in the order each frame and the end reach them (the recording
        and the evaluation read the fusion's and the trajectory's state of the same frame)."""
        return [s for s in (self.depth, self.trajectory, self.fusion, self.surface, self.consistency,
                            self.heldout, self.evaluation, self.recording) if s is not None]


def _open_sinks(plan: RunPlan, staged) -> _Sinks:
    cfg = plan.cfg
    evaluate = cfg.evaluation.enabled and (plan.seq.has_depth or plan.seq.has_poses)
    depth, trajectory, fusion = DepthSink(plan, staged), TrajectorySink(plan, staged), FusionSink(plan)
    # the held-out check of the run's weights (an adaptation brings its own measurement)
    heldout = HeldOutSink(plan) if plan.weights is not None and plan.adaptation is None else None
    return _Sinks(depth, trajectory, fusion, SurfaceSink(plan, staged, trajectory, fusion), ConsistencySink(plan), heldout,
                  EvaluationSink(plan, fusion, trajectory) if evaluate else None,
                  RecordingSink(plan, staged.path("recording.rrd"), fusion, trajectory)
                  if cfg.recording.enabled else None)


def _run_stages(plan: RunPlan, staged, timer: StageTimer, t_start: float) -> RunSummary:
    """Stream the estimates through the sinks, then write the outputs into ``staged``."""
    sinks = _open_sinks(plan, staged)
    factor_log: list[float] = []
    try:
        stream, tracker = _tracked(plan, estimate_frames(plan, timer, factor_log), sinks.fusion, timer)
        _consume(plan, stream, tracker, sinks.all(), timer)
        quality = _quality(plan, sinks, tracker, timer)
        surface = _finish(plan, staged, sinks, timer)
    finally:
        for sink in sinks.all():
            sink.close()
    metrics = sinks.evaluation.result if sinks.evaluation is not None else RunEvaluation()
    summary = _summary(plan, staged.out, sinks.fusion, sinks.depth, surface, metrics, timer, t_start,
                       PerFrameFactors.of(factor_log))
    if tracker is not None:
        summary.tracking = tracker.summary()
    summary.quality = quality
    summary.adaptation = plan.adaptation
    _write_settings(staged, summary)
    return summary


def _quality(plan: RunPlan, sinks: _Sinks, tracker, timer: StageTimer) -> Quality:
    """The run's GT-free quality (``pipelines.run_quality``), also logged to the recording."""
    t = timer.start()
    quality = run_quality(plan, sinks.consistency.result(), run_heldout(plan, sinks.heldout),
                          tracker.summary() if tracker is not None else None)
    t = timer.lap("evaluation", t)
    if sinks.recording is not None and sinks.recording.rec is not None:
        from recon import viz

        viz.log_quality(sinks.recording.rec, quality)
        timer.lap("recording", t)
    return quality


def _consume(plan: RunPlan, stream, tracker, sinks: list[Sink], timer: StageTimer) -> None:
    """Every frame estimate through every sink, in order, with a progress bar; on a background
    thread (``SinkThread``) ``plan.sink_queue`` frames behind the stream unless that is 0."""

    with progress_bar(total=plan.frames, enabled=plan.cfg.progress, desc=f"recon run {plan.name}", unit="frame") as bar:
        def feed(est: FrameEstimate) -> None:
            t = timer.start()
            for sink in sinks:
                sink.consume(est)
                t = timer.lap(sink.stage, t)
            bar.update(1)

        # The tracker's last diagnostics are copied with the frame: the stream refines the next
        # frames while the sinks are still behind.
        items = (dataclasses.replace(est, tracking=dict(tracker.last)) if tracker is not None else est
                 for est in stream)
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


def _finish(plan: RunPlan, staged, sinks: _Sinks, timer: StageTimer) -> Surface:
    """Extract the surface, and let every sink finish with it (the files go into ``staged``)."""
    t = timer.start()
    surface = sinks.fusion.surface()
    t = timer.lap("fusion", t)
    with writing(staged.path("mask.png"), "the field-of-view mask"):
        write_mask_png(staged.path("mask.png"), plan.mask if plan.mask is not None else np.ones(plan.size[::-1], bool))
    t = timer.lap("writing", t)
    for sink in sinks.all():
        sink.finish(surface)
        t = timer.lap(sink.stage, t)
    return surface


def _tracked(plan: RunPlan, stream, fusion, timer: StageTimer):
    """(stream, tracker): the estimate stream with each pose refined against the fused model
    (``recon.tracking``), or unchanged (tracker None) with ``--tracking none`` or GT poses."""
    if plan.cfg.tracking.method == "none" or plan.pose_source == "gt":
        return stream, None

    posenet = None
    if plan.posenet_on_demand:
        from pipelines.run_stream import posenet_motion

        def posenet(est, factor):
            return posenet_motion(plan, est.index, est.image, est.source_image, factor)
    tracker = ModelTracker(plan.cfg.tracking, plan.K, plan.size, fusion, plan.cfg.device, posenet, mask=plan.mask)
    return track_frames(stream, tracker, timer), tracker


def _summary(plan: RunPlan, folder: Path, fusion: FusionSink, depth_sink: DepthSink, surface: Surface, metrics: RunEvaluation,
             timer: StageTimer, t_start: float, per_frame: PerFrameFactors | None) -> RunSummary:

    elapsed = time.perf_counter() - t_start
    scale = ScaleInfo(plan.scale.mode, plan.scale.units.name, plan.scale.factor, dict(plan.scale.details), per_frame)
    bad = plan.seq.bad_frames  # --on-bad-frame: the frames left out (recon.data.badframes; InputInfo lists them)
    notices = list(plan.notices) + ([bad.notice()] if bad is not None and bad.notice() else [])
    notices += engine_notices(plan.predictor)
    return RunSummary(
        sequence=paths_for_file({"sequence": plan.cfg.sequence}, folder)["sequence"], name=plan.name, frames=plan.frames,
        keyframes=len(fusion.keyframes), depth_maps=len(depth_sink.frames), size=list(plan.size), K=plan.K.tolist(),
        units=plan.scale.units, scale=scale, depth_source=plan.depth_source, pose_source=plan.pose_source,
        input=InputInfo.of(plan), fusion=fusion.summary(),
        mesh_stats=MeshStats(int(len(surface.mesh.vertices)), int(len(surface.mesh.faces))),
        points=int(len(surface.cloud)), timestamps=plan.timestamps_source,
        timings_s={k: round(v, 4) for k, v in timer.seconds.items()}, total_s=round(elapsed, 4),
        frames_per_s=round(plan.frames / elapsed, 3), evaluation=metrics,
        provenance=_provenance(plan, folder), settings=plan.cfg, folder=folder, notices=notices, mesh=surface.mesh,
        compile=_compile_info(plan.predictor),
        engine=EngineInfo.of(plan.predictor),
        fov=fov_info(plan.cfg.mask, plan.fov, plan.mask) if plan.fov is not None else None,
        view=view_info(plan.view, plan.fov, plan.K) if plan.view is not None else None)


def _provenance(plan: RunPlan, folder: Path) -> Provenance:
    """The provenance block: the weights used (with --adapt: ``adapted.ckpt`` in the out folder and
    the weights it was adapted from)."""

    weights = plan.weights
    if weights is None:
        return Provenance.now()
    out = Provenance.now(weights.path, weights.sha256(), weights_label(weights.path, folder))
    ad = plan.adaptation
    if ad is not None and ad.accepted:
        out = dataclasses.replace(out, weights="adapted.ckpt", adapted=True,
                                  adapted_from=ad.provenance.get("source_weights"),
                                  adapted_from_sha256=ad.provenance.get("source_sha256"))
    return out


def engine_notices(predictor) -> list[str]:
    """The engine decisions of the run's networks, one line each (``Predictor.notices``)."""
    return list(predictor.notices) if predictor is not None else []


def _compile_info(predictor) -> CompileInfo | None:
    if predictor is None or not predictor.compile:
        return None
    return CompileInfo(round(predictor.compile_seconds, 3), predictor.compile_error)


def _write_settings(staged, summary: RunSummary) -> None:
    with writing(staged.path("config.yaml"), "the settings"):
        save_config(summary.settings_dict(), staged.path("config.yaml"),
                    header=f"recon run settings; paths are {PATHS_NOTE}")
    with writing(staged.path("summary.json"), "the summary"):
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
