"""What ``recon run`` did and produced, as typed records: ``RunSummary`` and its blocks.

``summary.json`` is ``RunSummary.to_dict()``; each block has its own ``to_dict`` and the JSON
keys are the field names (a few blocks flatten their details into their own level, as said).
Python callers get the records (``summary.scale.mode``, ``summary.evaluation.depth.abs_rel``)
and the mesh in memory.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipelines.adapt_outcome import AdaptOutcome
from pipelines.run_config import RunConfig
from pipelines.run_plan import RunPlan, Units
from pipelines.view_info import FovInfo, ViewInfo, fov_info, view_info  # noqa: F401  (re-exported)
from recon.config import to_dict
from recon.data.badframes import BadFrameReport
from recon.data.rig import StereoInfo
from recon.data.types import Intrinsics
from recon.engines import EngineDecision
from recon.evaluation import DepthEvalResult, PoseEvalResult, SurfaceEvalResult
from recon.fusion import Mesh
from recon.metrics import metric_units
from recon.checkpoints import weights_label
from recon.provenance import Provenance, path_from
from recon.quality import Quality
from recon.tracking import NO_TRACKING, TrackingSummary

PATH_SETTINGS = ("sequence", "intrinsics", "data_root", "weights", "out")
PATHS_NOTE = "relative to the folder of this file (recon run --config resolves them so, from any folder)"


@dataclass(frozen=True)
class PerFrameFactors:
    """Scale mode ``gt``: the per-frame factors (network units -> mm) the run used."""

    median: float
    min: float
    max: float
    count: int

    @classmethod
    def of(cls, factors: list[float]) -> PerFrameFactors | None:
        if not factors:
            return None
        f = np.asarray(factors, np.float64)
        return cls(float(np.median(f)), float(f.min()), float(f.max()), int(len(f)))


@dataclass(frozen=True)
class ScaleInfo:
    """``summary.json["scale"]``: the mode, the units, the global factor (None per frame) and how
    it was found (``ScalePlan.details``' fields at the same level), plus the per-frame factors."""

    mode: str
    units: str
    factor: float | None
    details: dict[str, object] = field(default_factory=dict)  # mode-specific: see pipelines.run_plan.ScalePlan
    per_frame: PerFrameFactors | None = None

    def to_dict(self) -> dict:
        d = {"mode": self.mode, "units": self.units, "factor": self.factor, **self.details}
        if self.per_frame is not None:
            d.update({f"per_frame_{k}": v for k, v in dataclasses.asdict(self.per_frame).items()})
        return d


@dataclass(frozen=True)
class InputInfo:
    """``summary.json["input"]``: what the input sequence holds (``recon.data.types.Sequence.summary``)
    and the intrinsics of the working images."""

    frames: int
    frame_numbers: list[int] | None
    missing_frames: int
    intrinsics: Intrinsics | None
    intrinsics_source: str | None
    undistorted: bool
    distortion: list[float] | None
    gt_depth: bool
    gt_poses: bool
    K_working: list[list[float]]
    layout: str | None = None
    size: list[int] | None = None
    fps: float | None = None
    stereo: StereoInfo | None = None  # the stereo rig, when the sequence has one
    clock: str | None = None  # a video's: constant frame rate or each frame's own time (recon.data.video)
    frames_stated: int | None = None  # a video's frame count as its container states it
    frames_undecodable: int | None = None  # a video's frames missing from the file
    bad_frames: BadFrameReport | None = None  # --on-bad-frame: the frames skipped (recon.data.badframes)

    KEYS = ("layout", "frames", "size", "fps", "clock", "frames_stated", "frames_undecodable", "frame_numbers",
            "missing_frames", "intrinsics", "intrinsics_source", "undistorted", "distortion", "gt_depth", "gt_poses",
            "K_working", "stereo", "bad_frames")
    OPTIONAL = ("layout", "size", "fps", "stereo", "clock", "frames_stated", "frames_undecodable",
                "bad_frames")  # not every sequence type knows them: left out when unknown

    @classmethod
    def of(cls, plan: RunPlan) -> InputInfo:
        seq = plan.seq.summary()
        kwargs = {k: seq.get(k) for k in cls.KEYS if k not in ("K_working", "bad_frames")}
        kwargs["intrinsics"] = plan.seq.intrinsics
        kwargs["stereo"] = plan.seq.stereo_info()
        bad = plan.seq.bad_frames
        return cls(**kwargs, K_working=plan.K.tolist(), bad_frames=bad.report() if bad is not None else None)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.KEYS if not (k in self.OPTIONAL and getattr(self, k) is None)}
        d["intrinsics"] = self.intrinsics.to_dict() if self.intrinsics is not None else None
        if self.stereo is not None:
            d["stereo"] = self.stereo.to_dict()
        if self.bad_frames is not None:
            d["bad_frames"] = self.bad_frames.to_dict()
        return d


@dataclass(frozen=True)
class FusionInfo:
    """``summary.json["fusion"]``: the TSDF's settings and state (lengths in the run's units)."""

    units: str
    voxel_size: float
    truncation: float
    median_depth_first_keyframe: float | None
    block_count: int
    active_blocks: int
    allocated_blocks: int  # the hash map's capacity (<= block_count): the TSDF's memory, 80 kB a block
    budget_mib: float  # block_count x 80 kB
    on_full: str  # --tsdf-full: stop | evict
    evicted_blocks: int
    device: str
    stride: int
    max_depth: float | None
    keyframes_fused: int
    min_weight: float
    points_pixel_step: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class MeshStats:
    vertices: int
    faces: int

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class MeshEvaluation:
    """The fused mesh against the GT surface, and against the part of it the cameras saw."""

    surface: SurfaceEvalResult
    frame: str  # which world the mesh is in
    completeness_seen: float | None = None
    recall_seen: float | None = None

    def to_dict(self) -> dict:
        d = self.surface.to_dict()
        if self.completeness_seen is not None:
            d.update(completeness_seen=self.completeness_seen, recall_seen=self.recall_seen)
            d["units"].update(metric_units(("completeness_seen", "recall_seen")))
        d["frame"] = self.frame
        return d


@dataclass(frozen=True)
class RunEvaluation:
    """``summary.json["evaluation"]``: metrics against GT, only those the sequence's GT allows."""

    depth: DepthEvalResult | None = None
    pose: PoseEvalResult | None = None
    mesh: MeshEvaluation | None = None

    def to_dict(self) -> dict:
        d = {}
        if self.depth is not None:
            d["depth"] = self.depth.to_dict(per_frame=False)
        if self.pose is not None:
            d["pose"] = self.pose.to_dict(per_snippet=False)
        if self.mesh is not None:
            d["mesh"] = self.mesh.to_dict()
        return d


@dataclass(frozen=True)
class CompileInfo:
    """``--compile``: seconds spent compiling (inside the depth / pose stages) and the error, if any."""

    seconds: float
    error: str | None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class EngineInfo:
    """``--engine``: what was asked for and what runs each network (``recon.engines.EngineDecision``:
    the variant, why, and with ``auto`` what was measured); a network that never ran is absent."""

    requested: str
    depth: EngineDecision | None = None
    pose: EngineDecision | None = None

    @classmethod
    def of(cls, predictor) -> EngineInfo | None:
        if predictor is None:
            return None
        decisions = predictor.engine_decisions
        return cls(predictor.engine, decisions.get("depth"), decisions.get("pose"))

    def to_dict(self) -> dict:
        d = {"requested": self.requested}
        for name in ("depth", "pose"):
            decision = getattr(self, name)
            if decision is not None:
                d[name] = decision.to_dict()
        return d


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
    units: Units
    scale: ScaleInfo
    depth_source: str
    pose_source: str
    input: InputInfo
    fusion: FusionInfo
    mesh_stats: MeshStats
    points: int
    timestamps: str
    timings_s: dict[str, float]  # stage (pipelines.reconstruct.StageTimer.STAGES) -> seconds
    total_s: float
    frames_per_s: float
    evaluation: RunEvaluation
    provenance: Provenance
    settings: RunConfig
    notices: list[str] = field(default_factory=list)
    tracking: TrackingSummary = NO_TRACKING
    compile: CompileInfo | None = None
    engine: EngineInfo | None = None
    fov: FovInfo | None = None
    view: ViewInfo | None = None
    outputs: dict[str, str] = field(default_factory=dict)  # output name -> path
    quality: Quality | None = None
    adaptation: AdaptOutcome | None = None
    folder: Path = Path(".")  # the output folder: paths in the files are relative to it; not serialised
    mesh: Mesh | None = None  # not serialised

    def settings_dict(self) -> dict:
        """The settings as ``config.yaml`` and ``summary.json`` store them (``paths_for_file``)."""
        settings = paths_for_file(to_dict(self.settings), self.folder)
        settings.pop("overwrite", None)  # a permission for that run, not a setting to replay with --config
        return settings

    def to_dict(self) -> dict:
        block = {"units": {"name": self.units.name, "description": self.units.description,
                           "depth_png_unit": self.units.depth_png_unit},
                 "scale": self.scale.to_dict(), "input": self.input.to_dict(), "fusion": self.fusion.to_dict(),
                 "evaluation": self.evaluation.to_dict(), "provenance": self.provenance.to_dict(),
                 "settings": self.settings_dict(), "tracking": self.tracking.to_dict(),
                 "compile": self.compile.to_dict() if self.compile is not None else {},
                 "engine": self.engine.to_dict() if self.engine is not None else {},
                 "fov": self.fov.to_dict() if self.fov is not None else {},
                 "view": self.view.to_dict() if self.view is not None else {},
                 "quality": self.quality.to_dict() if self.quality is not None else None,
                 "adaptation": self.adaptation.to_dict() if self.adaptation is not None else {}}
        d = {}
        for f in dataclasses.fields(self):
            if f.name not in ("mesh", "mesh_stats", "folder"):
                d[f.name] = block[f.name] if f.name in block else getattr(self, f.name)
        d["mesh"] = self.mesh_stats.to_dict()
        d["paths"] = PATHS_NOTE
        return d


def paths_for_file(settings: dict, folder: Path) -> dict:
    """The settings as a file in ``folder`` stores them: every path setting that names an existing
    file or folder (or, for ``out``, ``folder`` itself) relative to ``folder``, so that the file
    resolves them from any working directory (``pipelines.run_config.resolve_config_paths``);
    the demo weights as ``demo``; names resolved by the data root (``synthetic/demo``) and inline
    intrinsics as given. No absolute machine paths."""

    out = dict(settings)
    for key in PATH_SETTINGS:
        value = out.get(key)
        if key == "out":
            out[key] = "."
        elif key == "weights" and isinstance(value, str):
            out[key] = weights_label(value, folder)
        elif isinstance(value, str):
            out[key] = _path_for_file(value, folder)
    stereo = dict(out.get("stereo") or {})
    if isinstance(stereo.get("right"), str):
        stereo["right"] = _path_for_file(stereo["right"], folder)
    if isinstance(stereo.get("calibration"), str):  # FILE or FILE1,FILE2
        stereo["calibration"] = ",".join(_path_for_file(p, folder) for p in stereo["calibration"].split(","))
    if stereo:
        out["stereo"] = stereo
    return out


def _path_for_file(value: str, folder: Path) -> str:
    """An existing file or folder relative to ``folder``; anything else (a name, numbers) as given."""
    return path_from(Path(value).expanduser(), folder) if Path(value).expanduser().exists() else value
