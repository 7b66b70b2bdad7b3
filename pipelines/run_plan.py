"""Stage 1 of ``recon run``: decide everything once, before the first frame is processed.

``make_plan(cfg)`` opens the sequence, loads the weights, picks the sources, the working size
and K, the frame timestamps, and resolves the scale: which mode, which units, and (for the
global modes) the factor. The result is a frozen ``RunPlan`` that the later stages only read.

Scale modes (``ScaleConfig.mode``):

* ``gt``: each frame's network depth times its median ratio ``median(gt) / median(pred)`` over
  the evaluated pixels (the paper's protocol); units mm. A pair's translation takes the factor of
  its target frame (the frame whose depth PoseNet's translation is consistent with in training).
* ``stereo``: one metric factor, the median of per-frame median ratios of stereo-matched depth
  (``recon.stereo``) to network depth on ``stereo_frames`` frames; units mm.
* ``fixed``: ``--scale F``; units mm.
* ``relative``: no metric information. Depth and translations are multiplied by one factor that
  makes the median network depth of the first frame 1 *relative unit*; every output says so.
* ``auto``: ``gt`` when the sequence has GT depth, else ``stereo`` when it has a stereo rig (falling
  back to ``relative``, with a notice, when stereo matching finds too little), else ``relative``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipelines.adapt_config import check_adaptation
from pipelines.adapt_outcome import AdaptOutcome
from pipelines.run_config import RunConfig
from recon.checkpoints import DEMO_WEIGHTS, LoadedWeights
from recon.data.badframes import SkippedFrame, guard_frames, parse_bad_frame_limit
from recon.data.intrinsics import WorkingView, working_view
from recon.data.rig import StereoInfo
from recon.data.stereo_input import check_stereo_options
from recon.data.types import Sequence
from recon.errors import ReconError
from recon.fov import FieldOfView, resolve_fov
from recon.fusion import check_budget
from recon.geometry import DEPTH_CAP_MM
from recon.inference import Predictor
from recon.stereo import estimate_stereo_scale
from recon.trajectory import MM_PER_M, sequence_timestamps
from recon import validate as V
from recon.data import open_sequence

METRIC_MAX_DEPTH_MM = DEPTH_CAP_MM


@dataclass(frozen=True)
class Units:
    """Length unit of every output of a run."""
    name: str  # "mm" | "relative"
    depth_png_unit: float  # depth/%06d.png stores depth / depth_png_unit as uint16
    description: str

    @property
    def metric(self) -> bool:
        return self.name == "mm"

    @property
    def png_text(self) -> dict[str, str]:
        """The text chunks of the depth PNGs (``recon.pngtext``): what one step of a pixel is."""
        step = f"{self.depth_png_unit:g} {'mm' if self.metric else 'relative units'}"
        return {"depth unit": step, "Description": f"recon depth map: uint16, depth = pixel value x {step}; "
                                                   f"0 = no depth; {self.description}"}


MM = Units("mm", 0.01, "millimetres")
RELATIVE = Units("relative", 1e-4, "relative units: 1 = the median network depth of the first frame "
                                   "(no metric scale information)")


@dataclass(frozen=True)
class ScalePlan:
    """The resolved scale: mode, units and (global modes) the factor network units -> run units."""
    mode: str  # "gt" | "stereo" | "fixed" | "relative" | "gt-input" (GT depth and poses: no network)
    units: Units
    factor: float | None  # None in per-frame mode "gt"
    details: dict = field(default_factory=dict)

    @property
    def per_frame(self) -> bool:
        return self.mode == "gt"


@dataclass(frozen=True, eq=False)
class RunPlan:
    """Everything decided before the frame stream starts."""
    cfg: RunConfig
    seq: Sequence
    name: str
    frames: int
    size: tuple[int, int]  # working (W, H)
    K: np.ndarray  # (3, 3) at the working size
    timestamps: np.ndarray  # (frames,) seconds
    timestamps_source: str
    depth_source: str
    pose_source: str
    weights: LoadedWeights | None  # None: GT depth and poses, no networks
    predictor: Predictor | None
    scale: ScalePlan
    max_depth: float  # run units
    notices: tuple[str, ...] = ()
    fov: FieldOfView | None = None  # at the frames' native size (--mask)
    view: WorkingView | None = None  # native frame -> working size
    mask: np.ndarray | None = None  # (H, W) bool at the working size, True = valid; None: every pixel valid

    def frame(self, i: int, with_depth: bool = True):
        """Frame ``i`` at the working size (``recon.data.types.Frame``): cut to the working view's box
        and resized, GT depth set to 0 (unknown) outside the field of view."""
        if self.view is None or self.view.is_whole_frame:
            f = self.seq.frame(i, size=self.size, with_depth=with_depth)
        else:
            f = self.seq.frame(i, with_depth=with_depth)
            K = self.view.intrinsics(f.intrinsics) if f.intrinsics is not None else None
            f = dataclasses.replace(f, image=self.view.image(f.image), intrinsics=K,
                                    depth=self.view.depth(f.depth) if f.depth is not None else None)
        if self.mask is not None and f.depth is not None:
            f = dataclasses.replace(f, depth=masked(f.depth, self.mask))
        return f

    def gt_depth_native(self, i: int) -> np.ndarray | None:
        """GT depth (h, w) mm of frame ``i`` at its native resolution inside the working view's box
        (the GT the depth metrics use), 0 outside the field of view; None without GT."""
        d = self.seq.gt_depth(i)
        if d is None or self.view is None or (self.view.is_whole_frame and self.mask is None):
            return d
        if (d.shape[1], d.shape[0]) != tuple(self.view.frame_size):  # GT at another size than the frames
            from recon.data.images import resize_depth

            d = resize_depth(d, self.view.frame_size)
        d = self.view.cut(d, 0)
        if self.fov is not None and not self.fov.all_valid:
            d = masked(d, self.view.cut(self.fov.mask, False))
        return d
    adaptation: AdaptOutcome | None = None  # when --adapt ran (pipelines.adapt.adapt_plan)

    @property
    def uses_net(self) -> bool:
        return self.weights is not None

    @property
    def ply_units(self) -> tuple[str, float, str]:
        """(unit name, factor run units -> file units, description) of mesh.ply / points.ply:
        ``--mesh-units m`` writes a metric run in metres; otherwise the run's units."""
        if self.cfg.output.mesh_units == "m" and self.scale.units.metric:
            return "m", 1.0 / MM_PER_M, "metres"
        return self.scale.units.name, 1.0, self.scale.units.description

    @property
    def need_net_depth(self) -> bool:
        """DepthNet runs for depth, or for the per-frame scale of PoseNet's translations."""
        return self.depth_source == "net" or (self.pose_source == "net" and self.scale.per_frame)

    @property
    def need_gt_depth(self) -> bool:
        return self.seq.has_depth and (self.depth_source == "gt" or self.scale.per_frame
                                       or self.cfg.evaluation.enabled)

    @property
    def read_ahead(self) -> int:
        """Batches read ahead in a thread (``RunConfig.read_ahead``; None: see its help). Measured
        on 2 CPU cores (benchmarks/reconstruct.py): GT input 78 -> 99 frames/s with it, network mode
        20.6 -> 18.1 (the reader competes with the networks' threads)."""
        if self.cfg.read_ahead is not None:
            return int(self.cfg.read_ahead)
        on_gpu = self.predictor is not None and self.predictor.device.type == "cuda"
        return 2 if (self.predictor is None or on_gpu) else 0

    @property
    def sink_queue(self) -> int:
        """Frames the sinks may lag the stream on their thread (``RunConfig.sink_queue``; None: two
        batches when the networks run on a GPU, else 0, and always 0 where the tracking reads the
        fused model: ICP aligns frame i to the TSDF of the frames before it, so fusion must keep
        step). Measured on 2 CPU cores (benchmarks/results/reconstruct_overlap.json, 400 frames,
        320x256, twice in turn): network mode 19.0 / 20.2 frames/s with the thread against 20.5 /
        20.4 without, fast path 38.0 / 37.7 against 39.4 / 39.7 (the thread takes the cores the
        networks' threads use), GT input 108.6 / 117.3 against 89.5 / 93.2."""
        if self.cfg.sink_queue is not None:
            return int(self.cfg.sink_queue)
        if self.reads_fused_model:
            return 0
        on_gpu = self.predictor is not None and self.predictor.device.type == "cuda"
        return 2 * self.cfg.batch_size if (self.predictor is None or on_gpu) else 0

    @property
    def posenet_on_demand(self) -> bool:
        """PoseNet runs only where the tracker asks for it (``--tracking photo --track-init motion``):
        the stream then carries no chained poses (``FrameEstimate.T_world_cam`` None)."""
        t = self.cfg.tracking
        return self.pose_source == "net" and t.method == "photo" and t.init == "motion"

    @property
    def reads_fused_model(self) -> bool:
        """The tracking aligns to the fused TSDF (ICP), which the sinks build frame by frame."""
        return self.cfg.tracking.method.startswith("icp") and self.pose_source != "gt"

    def is_keyframe(self, i: int) -> bool:
        return i % self.cfg.fusion.stride == 0

    def runs_depth_on(self, i: int) -> bool:
        return self.need_net_depth and (self.is_keyframe(i) or not self.cfg.depth_on_keyframes_only)


def masked(depth: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """(H, W) depth with 0 (unknown) where the (H, W) bool ``mask`` is False; a new array (the
    input itself when ``mask`` is None)."""
    if mask is None:
        return depth
    return np.where(mask, depth, np.zeros((), depth.dtype))


def validate(cfg: RunConfig) -> None:
    """One-line errors for settings that no data could make valid (``recon.validate``), and an
    unusable ``--out``, before anything is opened or written."""

    for flag, value, minimum in (("--stride", cfg.fusion.stride, 1), ("--batch-size", cfg.batch_size, 1),
                                 ("--frames", cfg.max_frames, 1), ("--block-count", cfg.fusion.block_count, 1),
                                 ("--appearance-every", cfg.recording.appearance_every, 1),
                                 ("--stereo-frames", cfg.scale.stereo_frames, 1),
                                 ("--eval-samples", cfg.evaluation.samples, 1),
                                 ("--read-ahead", cfg.read_ahead, 0), ("--sink-queue", cfg.sink_queue, 0)):
        V.at_least(flag, value, minimum)
    icp = cfg.tracking.method.startswith("icp") and cfg.pose_source != "gt"
    check_budget(cfg.fusion.block_count, 2 if icp else 1)  # a budget the machine cannot hold: refused now
    if cfg.sink_queue and cfg.tracking.method.startswith("icp") and cfg.pose_source != "gt":
        raise ReconError(f"--sink-queue {cfg.sink_queue} with --tracking {cfg.tracking.method}: ICP aligns each "
                         "frame to the model fused so far, so the sinks cannot run behind; leave --sink-queue "
                         "out (or 0), or use --tracking photo")
    V.in_range("--jpeg-quality", cfg.recording.jpeg_quality, 1, 100)
    for flag, value in (("--scale", cfg.scale.factor), ("--max-depth", cfg.fusion.max_depth),
                        ("--voxel-size", cfg.fusion.voxel_size), ("--truncation", cfg.fusion.truncation),
                        ("--points-voxel", cfg.fusion.points_voxel), ("--fps", cfg.fps)):
        V.positive(flag, value)
    V.non_negative("--min-weight", cfg.fusion.min_weight)
    parse_bad_frame_limit(cfg.bad_frames.max_bad_frames)  # also when it came from a YAML file
    if cfg.adapt:
        check_adaptation(cfg.adaptation)
    if cfg.size is not None:
        w, h = cfg.size
        if not (w >= 32 and h >= 32 and w % 32 == 0 and h % 32 == 0):
            raise ReconError(f"--size {w}x{h}: width and height must be positive multiples of 32 (e.g. 320x256)")
    check_stereo_options(cfg.stereo.right, cfg.stereo.layout, cfg.stereo.calibration)
    if cfg.out is not None:
        V.output_folder("--out", cfg.out, create=False)


def open_input(cfg: RunConfig):
    """The sequence of ``cfg.sequence`` (intrinsics override and undistortion as configured)."""
    kwargs: dict[str, Any] = {}
    if cfg.intrinsics is not None:
        kwargs["intrinsics"] = cfg.intrinsics
    if not cfg.undistort:
        kwargs["undistort"] = False
    seq = open_sequence(cfg.sequence, cfg.data_root, **kwargs, **cfg.stereo.kwargs())
    return seq


def _sources(cfg: RunConfig, seq) -> tuple[str, str, str | None, list[str]]:
    """(depth source, pose source, weights path or None, notices)."""
    depth_source, pose_source, weights = cfg.depth_source, cfg.pose_source, cfg.weights
    notices: list[str] = []
    if (depth_source == "net" or pose_source == "net") and weights is None:
        if DEMO_WEIGHTS.is_file():
            weights = str(DEMO_WEIGHTS)
        elif seq.has_depth and seq.has_poses:
            depth_source, pose_source = "gt", "gt"
            notices.append("no --weights given and the demo weights recon/assets/demo.ckpt are missing; "
                           "reconstructing from the sequence's GT depth and poses (GT-input mode) instead")
        else:
            raise ReconError(f"{cfg.sequence}: no --weights given and the demo weights recon/assets/demo.ckpt "
                             "are missing; pass --weights CHECKPOINT_OR_FOLDER")
    if depth_source == "gt" and not seq.has_depth:
        raise ReconError(f"{cfg.sequence}: --depth-source gt but the sequence has no GT depth; use --depth-source net")
    if pose_source == "gt" and not seq.has_poses:
        raise ReconError(f"{cfg.sequence}: --pose-source gt but the sequence has no GT poses; use --pose-source net")
    if depth_source == "gt" and pose_source == "gt":
        weights = None
    return depth_source, pose_source, weights, notices


def _timestamps(cfg: RunConfig, seq, n: int) -> tuple[np.ndarray, str]:
    return sequence_timestamps(seq, n, cfg.fps)


def _gap_notices(seq, n: int, pose_source: str) -> list[str]:
    """Missing frame numbers among the first ``n`` frames: the stream still pairs the two frames
    present across each gap (``run_stream``), which is then a motion of more than one frame."""
    gaps = seq.gaps(n)
    if not gaps or pose_source != "net":
        return []
    missing = sum(b - a - 1 for a, b in gaps)
    return [f"{len(gaps)} gap(s) in the frame numbers ({missing} frame(s) missing, e.g. frame {gaps[0][0]} is followed "
            f"by {gaps[0][1]}): PoseNet estimates each motion across a gap from the two frames present, a step of "
            "more than one frame; the trajectory is less reliable there"]


def make_plan(cfg: RunConfig) -> RunPlan:
    """Open the input, load the weights and resolve sources, size, K, timestamps and scale."""
    validate(cfg)
    seq = open_input(cfg)
    n = len(seq) if cfg.max_frames is None else min(len(seq), int(cfg.max_frames))
    if n < 1:
        raise ReconError(f"{cfg.sequence}: the sequence has no frames")
    guard_frames(seq, cfg.bad_frames, n)  # --on-bad-frame: skip (up to --max-bad-frames) or fail
    depth_source, pose_source, weights_path, notices = _sources(cfg, seq)
    notices += _gap_notices(seq, n, pose_source)
    weights = predictor = None
    if weights_path is not None:
        from recon.checkpoints import load_weights
        from recon.inference import Predictor, resolve_device

        device = resolve_device(cfg.device)  # "cuda" without a GPU -> a one-line error
        weights = load_weights(weights_path, device=device)
        predictor = Predictor(weights.networks, device=device, precision=cfg.precision, batch_size=cfg.batch_size,
                              compile=cfg.compile, engine=cfg.engine)
    if cfg.size is not None:
        size = (int(cfg.size[0]), int(cfg.size[1]))
    elif weights is not None:
        size = weights.input_size
    else:
        size = tuple(seq.intrinsics.size)
    fov, view, K, mask = working_camera(cfg, seq, n, size)
    notices += view_notices(fov, view)
    timestamps, ts_source = _timestamps(cfg, seq, n)
    plan = RunPlan(cfg=cfg, seq=seq, name=str(seq.name), frames=n, size=tuple(view.size), K=K,
                   timestamps=timestamps, timestamps_source=ts_source, depth_source=depth_source,
                   pose_source=pose_source, weights=weights, predictor=predictor, scale=ScalePlan("gt-input", MM, 1.0),
                   max_depth=METRIC_MAX_DEPTH_MM, notices=tuple(notices), fov=fov, view=view, mask=mask)
    scale, more = resolve_scale(plan)
    max_depth = cfg.fusion.max_depth
    if max_depth is None:
        max_depth = METRIC_MAX_DEPTH_MM if scale.units.metric else float("inf")
    if cfg.output.mesh_units == "m" and not scale.units.metric:
        more = [*more, "--mesh-units m: the run has no metric scale, so mesh.ply and points.ply stay in relative "
                       "units (their header says so)"]
    return dataclasses.replace(plan, scale=scale, max_depth=float(max_depth), notices=plan.notices + tuple(more))


# --------------------------------------------------------------------------- field of view, working view
def working_camera(cfg: RunConfig, seq, n: int, size: tuple[int, int]):
    """(field of view at the native size, working view, K_working (3, 3), working mask or None):
    the one place a run decides which pixels it uses and its working camera.

    ``--mask`` gives the field of view (``recon.fov.resolve_fov``); ``working_view`` the box of the
    frame that becomes the ``size`` working image (crop to the working aspect, centred on the field
    of view, or ``--fit pad``); ``WorkingView.intrinsics`` the camera. The mask is None when every
    working pixel is valid (no border, no overlay, no padding)."""

    fov = resolve_fov(cfg.mask, seq, n)
    native = seq.intrinsics
    view = working_view(tuple(native.size), size, fov.box, fit=cfg.fit)
    if view.is_whole_frame and tuple(size) == tuple(native.size):
        K = native.K
    else:
        K = view.intrinsics(native).K
    mask = view.mask(fov.mask)
    return fov, view, K, (None if mask.all() else mask)


def view_notices(fov, view) -> list[str]:
    """What the run states about its field of view and working view (CLI notices, summary)."""
    out = [f"field of view (--mask): {fov.describe()}"] if not fov.all_valid or fov.shape == "file" else []
    if not view.is_whole_frame:
        out.append(view.describe() + f" ({100 * view.kept(fov.mask):.1f}% of the field of view kept): the "
                   "frame's aspect differs from the working size's, so it is "
                   f"{'cropped' if view.fit == 'crop' else 'padded'} instead of squashed")
    return out


# --------------------------------------------------------------------------- scale
def _requested_mode(plan: RunPlan) -> str:
    cfg, seq = plan.cfg, plan.seq
    mode = cfg.scale.mode
    if cfg.scale.factor is not None:
        if mode not in ("auto", "fixed"):
            raise ReconError(f"--scale {cfg.scale.factor} with --scale-mode {mode}: --scale sets a fixed factor; "
                             "drop one of them")
        return "fixed"
    if mode == "fixed":
        raise ReconError("--scale-mode fixed needs --scale F (network units -> mm)")
    if mode == "auto":
        if seq.has_depth:
            return "gt"
        return "stereo" if _stereo_rig(seq) is not None else "relative"
    if mode == "gt" and not seq.has_depth:
        raise ReconError(f"{cfg.sequence}: --scale-mode gt needs GT depth, which this sequence has not; use "
                         "--scale-mode stereo, relative or --scale F")
    if mode == "stereo" and _stereo_rig(seq) is None:
        raise ReconError(f"{cfg.sequence}: --scale-mode stereo needs a right view and a stereo calibration, which "
                         "this sequence has not; use --scale-mode relative or --scale F")
    return mode


def _stereo_rig(seq):
    rig = getattr(seq, "stereo_rig", None)
    return rig() if callable(rig) else None


def resolve_scale(plan: RunPlan) -> tuple[ScalePlan, list[str]]:
    """The ``ScalePlan`` of a run (see the module docstring), and notices to print."""
    if not plan.uses_net:
        return ScalePlan("gt-input", MM, 1.0, {"note": "GT depth and poses: already in mm"}), []
    mode = _requested_mode(plan)
    if mode in ("relative",) and (plan.depth_source == "gt" or plan.pose_source == "gt"):
        raise ReconError("relative scale with GT depth or GT poses (in mm) would mix units; use --scale-mode gt "
                         "or --scale F")
    if mode == "gt":
        return ScalePlan("gt", MM, None, {"method": "per-frame median ratio median(gt) / median(pred)",
                                          "translation": "the factor of the pair's target frame (the latest "
                                                         "available one when it has no depth)"}), []
    if mode == "fixed":
        return ScalePlan("fixed", MM, float(plan.cfg.scale.factor), {"method": "--scale"}), []
    if mode == "stereo":
        try:
            return _stereo_scale(plan), [_rig_notice(plan.seq.stereo_info())]
        except ReconError as exc:
            if plan.cfg.scale.mode != "auto":
                raise
            notice = f"stereo scale failed ({exc}); falling back to relative units"
            return _relative_scale(plan), [notice]
    return _relative_scale(plan), ["no metric scale information (no GT depth, no stereo, no --scale): outputs are "
                                   "in relative units, 1 = the median depth of the first frame"]


def _rig_notice(rig: StereoInfo) -> str:
    """What a stereo-scaled run states about its rig (the unit of T may have been assumed)."""
    return (f"stereo scale: right view {rig.right_view}, calibration {rig.calibration}, baseline "
            f"{rig.baseline_mm:.4g} mm ({rig.T_unit})")


def _net_depth(plan: RunPlan, index: int) -> np.ndarray:
    import torch

    frame = plan.frame(index, with_depth=False)
    images = torch.from_numpy(frame.image).permute(2, 0, 1)[None].contiguous()
    return plan.predictor.depth(images)[0, 0].cpu().numpy()


def first_readable(plan: RunPlan, start: int = 0) -> int:
    """Position of the first frame at or after ``start`` that is not skipped as bad
    (``recon.data.badframes``); reading it is left to the caller."""
    for i in range(start, plan.frames):
        try:
            plan.frame(i, with_depth=False)
            return i
        except SkippedFrame:
            continue
    raise ReconError(f"{plan.name}: no readable frame (every frame was skipped as bad)")


def _relative_scale(plan: RunPlan) -> ScalePlan:
    ref = first_readable(plan)
    d = _net_depth(plan, ref)
    inside = plan.mask if plan.mask is not None else True
    valid = d[np.isfinite(d) & (d > 0) & inside]
    if not valid.size:
        raise ReconError(f"{plan.name} frame {ref}: the network predicted no valid depth; check the weights")
    median = float(np.median(valid))
    return ScalePlan("relative", RELATIVE, 1.0 / median,
                     {"reference": f"median network depth of frame {ref} = 1 relative unit",
                      "reference_network_depth": median})


def _stereo_scale(plan: RunPlan) -> ScalePlan:
    import torch


    def depth_fn(image: np.ndarray) -> np.ndarray:
        images = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].contiguous()
        return masked(plan.predictor.depth(images)[0, 0].cpu().numpy(), plan.mask)  # 0: not compared

    n = plan.frames
    k = min(plan.cfg.scale.stereo_frames, n)
    frames = sorted({int(round(x)) for x in np.linspace(0, n - 1, k)})
    res = estimate_stereo_scale(plan.seq, depth_fn, plan.size, frames=frames, max_frames=k,
                                frame_fn=lambda i: plan.frame(i, with_depth=False))
    details = {"method": "median over frames of median(stereo depth / network depth)", "frames": list(res.frames),
               "per_frame": [float(f) for f in res.per_frame], "spread": float(res.spread),
               "rig": plan.seq.stereo_info().to_dict()}
    return ScalePlan("stereo", MM, float(res.factor), details)
