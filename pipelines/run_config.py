"""Settings of ``recon run`` as nested dataclasses: loaded from YAML (``--config``), overridable
from the command line (the flags are generated from these fields by ``recon.cliargs``), saved
with every result (``config.yaml`` and ``summary.json["settings"]``).

``None`` means "derived from the data or the weights"; the help text says how.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from pipelines.adapt_config import AdaptConfig
from pipelines.engine_option import EngineName, engine_option
from pipelines.view_options import (FitChoice, StereoInputConfig, data_root_option, fit_option, mask_option,
                                    undistort_option)
from recon.cliargs import option
from recon.config import parse_size
from recon.lock import overwrite_option
from recon.data.badframes import BadFrameConfig

DEMO_SEQUENCE = "synthetic/demo"

ScaleMode = Literal["auto", "gt", "stereo", "fixed", "relative"]


@dataclass
class ScaleConfig:
    """How network depth (up to scale) becomes metric depth, or stays relative."""

    mode: ScaleMode = option(
        "auto", "scale mode: gt = per-frame median ratio to GT depth (the paper's protocol; needs GT); "
        "stereo = one metric factor from stereo matching on a few frames (needs a right view and a baseline); "
        "fixed = --scale; relative = no metric scale, depth normalised to the first frame's median = 1 "
        "relative unit; auto = gt with GT depth, else stereo where possible, else relative",
        flag="scale-mode")
    factor: float | None = option(None, "fixed mode: one factor, network units -> mm (implies --scale-mode fixed)",
                                  flag="scale", metavar="F")
    stereo_frames: int = option(5, "stereo mode: frames (spread over the sequence) the factor is estimated on")


@dataclass
class FusionConfig:
    """TSDF fusion and the fused point cloud (lengths in the run's units: mm, or relative units)."""

    max_depth: float | None = option(None, "depth cap for back-projection and fusion, in the run's units",
                                     default_text="150 mm; no cap beyond the network's range in relative units")
    stride: int = option(1, "fuse (and record) every N-th frame (keyframes)")
    voxel_size: float | None = option(None, "TSDF voxel edge", default_text="median depth / 80, clamped to "
                                      "0.25-4 mm in metric units")
    truncation: float | None = option(None, "TSDF truncation distance", default_text="5 voxels")
    block_count: int = option(20000, "TSDF memory budget in voxel blocks of 16^3 voxels (80 kB each: 1.6 GB at "
                                     "the default); the TSDF never allocates more, and a budget larger than the "
                                     "machine's memory is refused up front")
    on_full: Literal["stop", "evict"] = option(
        "stop", "when a frame's blocks do not fit in --block-count: stop = end the run with an error that says "
                "the room needed (nothing is written); evict = first drop the blocks integrated longest ago, so a "
                "long video runs in bounded memory (mesh.ply and points.ply then hold the recently seen part of "
                "the scene; summary.json counts the evicted blocks)", flag="tsdf-full")
    min_weight: float | None = option(None, "marching-cubes weight threshold (frames that saw a voxel)",
                                      default_text="min(3, keyframes)")
    points_voxel: float | None = option(None, "points.ply voxel size", default_text="the TSDF voxel")


@dataclass
class OutputConfig:
    """What the output files hold, beyond the run's own units."""

    mesh_units: Literal["mm", "m"] = option(
        "mm", "length unit of mesh.ply and points.ply (their header says it): mm = the run's unit; m = metres, "
              "for tools that assume them (relative-scale runs stay in relative units)")


@dataclass
class RecordingConfig:
    """The rerun recording."""

    enabled: bool = option(True, "write recording.rrd (open with: rerun recording.rrd)", flag="recording")
    spawn: bool = option(False, "also stream to a spawned rerun viewer (needs a display)")
    appearance: bool = option(True, "log AFNet/OFNet outputs (appearance flow, optical flow, visibility, "
                                    "refined frame) when the weights have them")
    appearance_every: int = option(10, "... on every N-th keyframe (three extra network passes each)")
    jpeg_quality: int = option(90, "JPEG quality of the frames stored in the recording (1-100)")


@dataclass
class EvaluationConfig:
    """Metrics against ground truth, when the sequence has it (never needed to run)."""

    enabled: bool = option(True, "depth / pose / mesh metrics against GT when the sequence has GT", flag="eval")
    samples: int = option(20000, "mesh-metric sample count", flag="eval-samples")


@dataclass
class TrackingConfig:
    """Refining each frame's pose against the model fused so far (``recon.tracking``), starting from
    PoseNet's motion; a frame whose alignment is poor keeps the PoseNet motion (a counted fallback)."""

    method: Literal["none", "icp", "icp-prior", "photo"] = option(
        "photo", "none = PoseNet's motions chained (no refinement); icp = frame-to-model point-to-plane ICP "
        "against the ray-cast TSDF, PoseNet's motion as the initial guess; icp-prior = the same with a prior "
        "pulling towards PoseNet's motion (--track-prior-*: network depth biases ICP); photo = direct "
        "(photometric) alignment of each frame to the last keyframe with its depth, brightness gain/offset "
        "and a depth-contrast correction estimated (best in benchmarks/tracking.py)",
        flag="tracking")
    init: Literal["posenet", "motion"] = option(
        "motion", "photo (other methods start from PoseNet): each frame's initial guess: motion = the last tracked motion repeated, PoseNet run "
        "only for the second frame and where the alignment falls back (the default: as accurate on the "
        "held-out sequences of benchmarks/tracking.py, without PoseNet's time on most frames); posenet = "
        "PoseNet's motion (PoseNet runs on every pair)", flag="track-init")
    iterations: int = option(10, "Gauss-Newton iterations per frame", flag="track-iterations")
    pixel_step: int | None = option(None, "use every N-th pixel of the frame's depth", flag="track-step",
                                    default_text="about 3,000 points a frame")
    min_points: int = option(200, "fall back when the frame has fewer valid depth points",
                             flag="track-min-points")
    max_distance: float = option(3.0, "pairs farther apart than this many voxels are outliers",
                                 flag="track-max-distance")
    min_fitness: float = option(0.3, "fall back when fewer than this fraction of the points are inliers",
                                flag="track-min-fitness")
    max_residual: float = option(3.0, "fall back when the inliers' RMS point-to-plane residual exceeds this "
                                      "many voxels", flag="track-max-residual")
    max_correction: float | None = option(None, "fall back when the alignment moves the camera by more than "
                                                "this fraction of the median scene depth",
                                          flag="track-max-correction", default_text="0.05 (icp), 0.2 (photo)")
    max_rotation: float = option(3.0, "fall back when ICP rotates the camera by more than this (degrees)",
                                 flag="track-max-rotation")
    prior_rotation: float = option(0.2, "icp-prior: 1-sigma of PoseNet's per-frame rotation error (degrees)",
                                   flag="track-prior-rotation")
    prior_translation: float = option(0.005, "icp-prior: 1-sigma of PoseNet's per-frame translation error, as "
                                             "a fraction of the median scene depth",
                                      flag="track-prior-translation")
    keyframe_distance: float = option(0.05, "photo: a new reference keyframe once the camera is this fraction of "
                                            "the median depth away from the last one", flag="track-keyframe-distance")
    keyframe_rotation: float = option(5.0, "photo: ... or has turned this much from it (degrees)",
                                      flag="track-keyframe-rotation")
    photo_points: int = option(1500, "photo: textured pixels per pyramid level of a keyframe",
                               flag="track-photo-points")


@dataclass
class RunConfig:
    """Settings of ``recon run``."""

    sequence: str = option(DEMO_SEQUENCE, "a video file (mp4, avi, mov, mkv), an image folder, or a spec: "
                                          "scared/d1k1, hamlyn/NAME, synthetic/NAME, a SCARED download folder")
    intrinsics: str | None = option(None, "camera intrinsics: a 3x3 text file, an OpenCV calibration YAML/XML, a "
                                          "JSON {fx, fy, cx, cy[, dist], width, height} or fx,fy,cx,cy inline; "
                                          "overrides the sequence's own calibration", metavar="SPEC")
    data_root: str | None = data_root_option()
    weights: str | None = option(None, "recon checkpoint, reference (AF-SfMLearner/Monodepth2) weights folder, "
                                 "or demo (the shipped demo model)", default_text="demo")
    out: str | None = option(None, "output folder", default_text="outputs/<sequence name>")
    overwrite: bool = overwrite_option()
    device: Literal["auto", "cpu", "cuda"] = option("auto", "device for the networks and the TSDF")
    precision: Literal["auto", "fp32", "bf16", "fp16"] = option("auto", "network inference precision "
                                                                        "(auto: bf16 where fast)")
    engine: EngineName = engine_option()
    depth_source: Literal["net", "gt"] = option("net", "depth from DepthNet, or the sequence's GT (a check of the pipeline)")
    pose_source: Literal["net", "gt"] = option("net", "poses from PoseNet, or the sequence's GT (a check of the pipeline)")
    undistort: bool = undistort_option()
    size: tuple[int, int] | None = option(None, "working resolution WxH", parse=parse_size, metavar="WxH",
                                          default_text="the size the weights were trained at; native in "
                                                       "GT-input mode")
    mask: str = mask_option()
    fit: FitChoice = fit_option()
    max_frames: int | None = option(None, "use only the first N frames", flag="frames", metavar="N")
    fps: float | None = option(None, "frame rate for timestamps when the sequence has none",
                               default_text="the video's, else recon.trajectory.NOMINAL_FPS")
    batch_size: int = option(8, "frames per network batch")
    compile: bool = option(False, "torch.compile the networks for full batches (measured on a 2-core bf16 CPU: "
                                  "1.4x DepthNet, 1.5x PoseNet, same depth; 15-35 s of compiling first, so it "
                                  "pays off over a few thousand frames)")
    read_ahead: int | None = option(None, "batches of frames read ahead in a background thread (0: read in turn)",
                                    default_text="2 when the networks run on a GPU or do not run, else 0: on "
                                                 "a CPU the reader takes cores from the networks")
    sink_queue: int | None = option(None, "frames the sinks (fusion, writing, recording, evaluation) may run "
                                          "behind the networks on a background thread (0: in turn)",
                                    default_text="2 x --batch-size when the networks run on a GPU or do "
                                                 "not run, else 0 (on a CPU the thread takes the networks' "
                                                 "cores: measured no faster); always 0 with --tracking icp / "
                                                 "icp-prior, which align each frame to the model fused so far")
    depth_on_keyframes_only: bool = option(False, "fast path: run DepthNet on keyframes only")
    progress: bool = option(True, "show a progress bar")
    adapt: bool = option(False, "fine-tune the networks on this video first (self-supervised, no GT; "
                                "pipelines.adapt): used only if the held-out photometric error drops and the "
                                "depth consistency does not worsen; the adapted weights go to adapted.ckpt")
    verbose: bool = option(True, "print what the run does", cli=False)
    stereo: StereoInputConfig = option(default_factory=StereoInputConfig)
    scale: ScaleConfig = option(default_factory=ScaleConfig)
    fusion: FusionConfig = option(default_factory=FusionConfig)
    output: OutputConfig = option(default_factory=OutputConfig)
    recording: RecordingConfig = option(default_factory=RecordingConfig)
    evaluation: EvaluationConfig = option(default_factory=EvaluationConfig)
    tracking: TrackingConfig = option(default_factory=TrackingConfig)
    adaptation: AdaptConfig = option(default_factory=AdaptConfig)
    bad_frames: BadFrameConfig = option(default_factory=BadFrameConfig)


GROUP_TITLES = {"bad_frames": "broken frames", "stereo": "stereo input (for --scale-mode stereo)", "scale": "scale",
                "fusion": "fusion", "output": "output files", "recording": "recording", "evaluation": "evaluation",
                "tracking": "tracking", "adaptation": "adaptation (--adapt)"}


PATH_FIELDS = ("sequence", "intrinsics", "data_root", "weights", "out")


def resolve_config_paths(cfg: RunConfig, folder: str | Path) -> RunConfig:
    """``cfg`` as read from a file in ``folder``: its relative paths are relative to that folder
    (as ``config.yaml`` writes them: ``pipelines.run_summary.paths_for_file``). ``out`` always;
    the others where they name a file or folder there (a sequence name the data root resolves,
    such as ``synthetic/demo``, inline intrinsics and ``demo`` weights stay as they are)."""
    folder = Path(folder)

    def resolved(value: str, always: bool = False) -> str:
        if Path(value).expanduser().is_absolute():
            return value
        candidate = folder / value
        return os.path.normpath(candidate) if always or candidate.exists() else value

    changes = {key: resolved(getattr(cfg, key), key == "out") for key in PATH_FIELDS
               if isinstance(getattr(cfg, key), str)}
    st = cfg.stereo
    stereo = dataclasses.replace(
        st, right=resolved(st.right) if st.right else st.right,
        calibration=",".join(resolved(p) for p in st.calibration.split(",")) if st.calibration else st.calibration)
    return dataclasses.replace(cfg, stereo=stereo, **changes)
