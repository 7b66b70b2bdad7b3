"""``ModelTracker``: each frame's pose refined against the last keyframe or the fused model
(see ``recon.tracking``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from recon.errors import ReconError
from recon.fov import fill_outside
from recon.fusion import TSDFVolume
from recon.geometry import invert_transform_np, rotation_angle_np
from recon.tracking.icp import ICPResult, icp_point_to_plane, sample_points, vertex_normal_maps
from recon.tracking.photometric import PhotoReference, gray_pyramid, mask_pyramid, photo_reference, photometric_align
from recon.tracking.se3 import nearest_rigid

TRACK_MEDIAN_DEPTH = 0.075  # scene median depth in tracking units (metre-like: Open3D's ray cast works there)

# Why a frame kept the PoseNet prediction (0 = tracked). 1-2 are skips (nothing to align: frame 0, a frame
# without depth, e.g. non-keyframes of the fast path); 3-7 are fallbacks (the alignment was judged poor).
STATUS = ("tracked", "no_model", "no_depth", "few_points", "low_fitness", "high_residual", "large_correction",
          "singular")
SKIPS = (1, 2)


def max_correction(cfg) -> float:
    """The largest plausible correction of PoseNet's motion, as a fraction of the median depth:
    ``--track-max-correction``, else 0.05 for ICP and 0.2 for photo (PoseNet's per-frame error alone
    reached 5 % of the median depth on colon sequences, where 0.05 rejected correct alignments)."""
    if cfg.max_correction is not None:
        return float(cfg.max_correction)
    return 0.2 if cfg.method == "photo" else 0.05


def validate(cfg) -> None:
    """One-line ``ReconError`` for tracking settings no data could make valid."""

    checks = [(cfg.iterations >= 1, f"--track-iterations {cfg.iterations}: must be >= 1"),
              (cfg.pixel_step is None or cfg.pixel_step >= 1, f"--track-step {cfg.pixel_step}: must be >= 1"),
              (cfg.min_points >= 6, f"--track-min-points {cfg.min_points}: must be >= 6 (six unknowns)"),
              (0.0 <= cfg.min_fitness <= 1.0, f"--track-min-fitness {cfg.min_fitness}: must be in 0-1"),
              (cfg.photo_points >= 50, f"--track-photo-points {cfg.photo_points}: must be >= 50")]
    for name, value in (("--track-max-distance", cfg.max_distance), ("--track-max-residual", cfg.max_residual),
                        ("--track-max-correction", max_correction(cfg)), ("--track-max-rotation", cfg.max_rotation),
                        ("--track-keyframe-distance", cfg.keyframe_distance),
                        ("--track-keyframe-rotation", cfg.keyframe_rotation),
                        ("--track-prior-rotation", cfg.prior_rotation),
                        ("--track-prior-translation", cfg.prior_translation)):
        checks.append((np.isfinite(value) and value > 0, f"{name} {value}: must be a positive number"))
    for ok, msg in checks:
        if not ok:
            raise ReconError(msg)


@dataclass(frozen=True)
class PriorSigma:
    """``icp-prior``: how far PoseNet's motion is trusted."""

    rotation_deg: float
    translation_of_median_depth: float


@dataclass(frozen=True)
class TrackingThresholds:
    """When an alignment is judged poor (lengths in fusion voxels or fractions of the median depth)."""

    min_fitness: float
    max_residual_voxels: float
    max_distance_voxels: float
    max_correction_of_median_depth: float
    max_rotation_deg: float


@dataclass(frozen=True)
class TrackingSummary:
    """What the tracker did (``summary.json["tracking"]``): counts, medians over the tracked
    frames, the thresholds, and per-frame fitness / residual (run units) / status (into ``STATUS``)."""

    method: str
    init: str | None = None
    posenet_pairs: int | None = None
    frames: int = 0
    tracked: int = 0
    fallbacks: int = 0
    skipped: int = 0
    status_counts: dict[str, int] = field(default_factory=dict)  # status name -> frames
    fitness_median: float | None = None
    residual_median: float | None = None
    prior_sigma: PriorSigma | None = None
    thresholds: TrackingThresholds | None = None
    fitness: list[float] = field(default_factory=list)
    residual: list[float | None] = field(default_factory=list)
    status: list[int] = field(default_factory=list)

    @property
    def tracked_share(self) -> float | None:
        return self.tracked / self.frames if self.frames else None

    def to_dict(self) -> dict:
        if self.thresholds is None:  # no tracker ran (--tracking none, or GT poses)
            return {"method": self.method}
        d = {k: getattr(self, k) for k in ("method", "init", "posenet_pairs", "frames", "tracked", "fallbacks",
                                             "skipped", "status_counts", "fitness_median", "residual_median")}
        d["prior_sigma"] = dataclasses.asdict(self.prior_sigma) if self.prior_sigma is not None else None
        d["thresholds"] = dataclasses.asdict(self.thresholds)
        d["per_frame"] = {"fitness": self.fitness, "residual": self.residual, "status": self.status,
                          "status_names": list(STATUS)}
        return d


NO_TRACKING = TrackingSummary("none")


@dataclass
class TrackingLog:
    """Per-frame scalars (fitness, residual in run units, status code into ``STATUS``)."""

    fitness: list[float] = field(default_factory=list)
    residual: list[float] = field(default_factory=list)
    status: list[int] = field(default_factory=list)

    def add(self, fitness: float, residual: float, status: int) -> None:
        self.fitness.append(float(fitness))
        self.residual.append(float(residual))
        self.status.append(int(status))


class ModelTracker:
    """Refines ``FrameEstimate.T_world_cam`` frame to model (see the module docstring).

    cfg: ``pipelines.run_config.TrackingConfig``; K: (3, 3) at the working size; size: (W, H);
    fusion: the run's ``FusionSink`` (its voxel size and first median depth size the model);
    device: the TSDF device.
    """

    def __init__(self, cfg, K: np.ndarray, size: tuple[int, int], fusion, device: str = "cpu",
                 posenet=None, mask: np.ndarray | None = None):
        validate(cfg)
        # posenet: None (each estimate's T_world_cam chains PoseNet's motions), or, with ``init``
        # "motion", a callable (est, factor) -> PoseNet's motion (4, 4) camera i -> camera i-1, run
        # units, called for the second frame and on fallbacks only
        self.posenet = posenet
        self.posenet_pairs = 0
        self.factor: float | None = None  # the latest depth factor seen (PoseNet translations -> run units)
        self.prev_prev_refined: np.ndarray | None = None
        self._posenet_last: tuple[int, np.ndarray | None] = (-1, None)
        self.cfg, self.K, self.size, self.fusion, self.device = cfg, np.asarray(K, np.float64), size, fusion, device
        self.model = None  # recon.fusion.TSDFVolume in tracking units
        self.to_track = 1.0  # run units -> tracking units
        self.prev_raw: np.ndarray | None = None
        self.prev_refined: np.ndarray | None = None
        self.log = TrackingLog()
        self.n_fallbacks = 0
        self.last: dict = {}
        self.photo = cfg.method.startswith("photo")
        self.ref: PhotoReference | None = None  # photo: the reference keyframe (points in run units)
        self.ref_T: np.ndarray | None = None  # its refined T_world_cam, run units
        self.ref_index = -1
        self.ref_median = 1.0  # its median depth, run units
        self.last_fitness = 1.0
        self.contrast = 0.0  # photo: the depth-contrast correction (``photometric_align``), carried on
        w = int(size[0])
        self.photo_levels = max(1, int(np.floor(np.log2(max(w, 40) / 40.0))) + 1)  # coarsest level >= 40 px wide
        self.photo_min_level = 0 if w <= 200 else 1  # above ~200 px wide, the finest level is half size
        self._last_pyramid: tuple[int, list | None] = (-1, None)
        # (H, W) bool field of view at the working size (None: all valid): the frames' depth is already 0
        # outside it (no reference points there); photo alignment also drops points landing outside
        self.mask = mask
        self._valid: list[np.ndarray] | None = None

    # -- model --------------------------------------------------------------------------
    def integrate(self, est) -> None:
        """Fuse ``est`` into the tracking model if the FusionSink has just fused it (same
        keyframes, same depth, same refined pose)."""
        if self.photo:
            self._update_reference(est)
            return
        fusion = self.fusion
        if not fusion.keyframes or fusion.keyframes[-1] != est.index:
            return
        if self.model is None:
            self.start_model(fusion.voxel, fusion.tsdf.truncation, fusion.tsdf.max_depth, fusion.median_depth,
                             fusion.tsdf.block_count, fusion.tsdf.on_full)
        self.fuse(fusion.fuse_depth(est.depth), est.image, est.T_world_cam)

    def start_model(self, voxel: float, truncation: float, max_depth: float, median_depth: float,
                    block_count: int = 20000, on_full: str = "stop") -> None:
        """Create the model TSDF: lengths in run units, scaled by TRACK_MEDIAN_DEPTH / median_depth;
        the fusion's budget and its policy when full (``recon.fusion.TSDFVolume``)."""

        self.to_track = TRACK_MEDIAN_DEPTH / median_depth
        s = self.to_track
        self.model = TSDFVolume(voxel * s, truncation * s, block_count, max_depth * s, self.device, on_full)

    def fuse(self, depth: np.ndarray, image: np.ndarray, T_world_cam: np.ndarray) -> None:
        """depth: (H, W) run units (0 = unknown); image: (H, W, 3) [0, 1]; T_world_cam: (4, 4) run units."""
        self.model.integrate(np.asarray(depth, np.float32) * np.float32(self.to_track), image, self.K,
                             self._scaled(T_world_cam))

    def _scaled(self, T: np.ndarray) -> np.ndarray:
        T = np.array(T, np.float64)
        T[:3, 3] *= self.to_track
        return T

    # -- tracking -------------------------------------------------------------------------
    def refine(self, est):
        """The estimate with its pose refined (or predicted from PoseNet's motion on fallback)."""
        if self.posenet is None:
            raw = np.asarray(est.T_world_cam, np.float64)
            pred = raw if self.prev_raw is None else self.prev_refined @ invert_transform_np(self.prev_raw) @ raw
        else:
            raw, pred = None, self._predict_motion(est)
        T, fitness, residual, status = self._align(est, pred)
        fell_back = status not in SKIPS and status != 0
        if fell_back and self.posenet is not None and self.prev_refined is not None:
            T = self.prev_refined @ self._posenet(est)
        self.prev_prev_refined = self.prev_refined
        self.prev_raw, self.prev_refined = raw, T
        if est.factor is not None:
            self.factor = est.factor
        self.log.add(fitness, residual, status)
        if fell_back:
            self.n_fallbacks += 1
        self.last = {"index": est.index, "fitness": fitness, "residual": residual, "status": STATUS[status],
                     "fallbacks": self.n_fallbacks}
        return dataclasses.replace(est, T_world_cam=T)

    def _predict_motion(self, est) -> np.ndarray:
        """init "motion": frame 0 at the origin; frame 1 from PoseNet's motion; then the last tracked
        motion repeated (a constant-velocity guess)."""
        if self.prev_refined is None:
            return np.eye(4)
        if self.prev_prev_refined is None:
            return self.prev_refined @ self._posenet(est)
        return self.prev_refined @ (invert_transform_np(self.prev_prev_refined) @ self.prev_refined)

    def _posenet(self, est) -> np.ndarray:
        """PoseNet's motion for ``est`` (asked once per frame: a second frame that falls back reuses it)."""
        if self._posenet_last[0] != est.index:
            self.posenet_pairs += 1
            factor = self.factor if self.factor is not None else est.factor
            self._posenet_last = (est.index, np.asarray(self.posenet(est, factor), np.float64))
        return self._posenet_last[1]

    def _update_reference(self, est) -> None:
        """photo: make ``est`` (refined, with depth) the reference keyframe when there is none, or the
        camera has moved more than ``--track-keyframe-distance`` (fraction of the median depth) or
        ``--track-keyframe-rotation`` from it, or too little of the reference is in view."""
        cfg = self.cfg
        if est.depth is None or not np.any(np.isfinite(est.depth) & (est.depth > 0)):
            return
        if self.ref is not None:
            T_rel = invert_transform_np(self.ref_T) @ np.asarray(est.T_world_cam, np.float64)
            far = np.linalg.norm(T_rel[:3, 3]) > cfg.keyframe_distance * self.ref_median
            turned = np.degrees(rotation_angle_np(T_rel[:3, :3])) > cfg.keyframe_rotation
            if not (far or turned or self.last_fitness < 0.7):
                return
        d = np.where(np.isfinite(est.depth), est.depth, 0.0)
        self.ref = photo_reference(est.image, d, self.K, self.photo_levels, self.cfg.photo_points,
                                   self.photo_min_level, self._pyramid(est))
        self.ref_T, self.ref_index = np.array(est.T_world_cam, np.float64), est.index
        self.ref_median = float(np.median(d[d > 0]))

    def _pyramid(self, est) -> list:
        """photo: the frame's ``gray_pyramid``, kept for its index: a frame that becomes the next
        reference right after its alignment needs it again."""
        if self._last_pyramid[0] != est.index:
            image = est.image
            if self.mask is not None:  # no static edge at the field of view's border to lock on to
                image = fill_outside(image, self.mask)
            self._last_pyramid = (est.index, gray_pyramid(image, self.photo_levels, self.photo_min_level))
        return self._last_pyramid[1]

    def _align_photo(self, est, pred: np.ndarray) -> tuple[np.ndarray, float, float, int]:
        """photo: (pose, fitness, residual in grey levels, status index)."""
        cfg = self.cfg
        if self.ref is None:
            return pred, 0.0, float("nan"), 1
        T_init = invert_transform_np(pred) @ self.ref_T  # reference camera -> current camera
        pyramid = self._pyramid(est)
        if self.mask is not None and self._valid is None:
            self._valid = mask_pyramid(self.mask, [None if g is None else g.shape for g in pyramid])
        res = photometric_align(self.ref, est.image, self.K, T_init, cfg.iterations, self.photo_min_level,
                                self.contrast, pyramid, self._valid)
        self.last_fitness = res.fitness
        if res.singular:
            return pred, res.fitness, res.residual, 7
        if res.fitness < cfg.min_fitness:
            return pred, res.fitness, res.residual, 4
        if not res.residual <= res.residual_init:  # the alignment made the frames less alike: diverged
            return pred, res.fitness, res.residual, 5
        T = nearest_rigid(self.ref_T @ invert_transform_np(res.T))
        corr = invert_transform_np(pred) @ T
        if (np.linalg.norm(corr[:3, 3]) > max_correction(cfg) * self.ref_median
                or np.degrees(rotation_angle_np(corr[:3, :3])) > cfg.max_rotation):
            return pred, res.fitness, res.residual, 6
        if res.contrast is not None:
            self.contrast = res.contrast
        return T, res.fitness, res.residual, 0

    def _align(self, est, pred: np.ndarray) -> tuple[np.ndarray, float, float, int]:
        """(pose, fitness, residual in run units, status index)."""
        cfg = self.cfg
        if self.photo:
            return self._align_photo(est, pred)
        if self.model is None or self.model.frames == 0:
            return pred, 0.0, float("nan"), 1
        if est.depth is None:
            return pred, 0.0, float("nan"), 2
        depth = np.where(np.isfinite(est.depth) & (est.depth <= self.model.max_depth / self.to_track), est.depth, 0.0)
        depth = depth.astype(np.float32) * np.float32(self.to_track)
        if not np.any(depth > 0):
            return pred, 0.0, float("nan"), 2
        step = cfg.pixel_step or max(1, int(round(np.sqrt(depth.size / 3000.0))))
        pts = sample_points(depth, self.K, step)
        if len(pts) < cfg.min_points:
            return pred, 0.0, float("nan"), 3
        pred_t = self._scaled(pred)
        vertex, normal = vertex_normal_maps(self.model.ray_cast(self.K, pred_t, self.size, depth), self.K,
                                            cfg.max_distance * self.model.voxel_size)
        voxel = self.model.voxel_size
        prior = None
        if cfg.method == "icp-prior":
            sig_t = cfg.prior_translation * TRACK_MEDIAN_DEPTH
            prior = np.array([1.0 / np.radians(cfg.prior_rotation) ** 2] * 3 + [1.0 / sig_t ** 2] * 3)
        res = icp_point_to_plane(pts, vertex, normal, self.K, cfg.max_distance * voxel, voxel, cfg.iterations,
                                 prior=prior)
        residual = res.residual / self.to_track
        status = self._check(res, voxel)
        if status:
            return pred, res.fitness, residual, status
        T = pred_t @ res.T
        T[:3, 3] /= self.to_track
        return T, res.fitness, residual, 0

    def _check(self, res: ICPResult, voxel: float) -> int:
        cfg = self.cfg
        if res.singular:
            return 7
        if res.fitness < cfg.min_fitness:
            return 4
        if not res.residual <= cfg.max_residual * voxel:
            return 5
        shift = float(np.linalg.norm(res.T[:3, 3]))
        angle = float(np.degrees(rotation_angle_np(res.T[:3, :3])))
        if shift > max_correction(cfg) * TRACK_MEDIAN_DEPTH or angle > cfg.max_rotation:
            return 6
        return 0

    def summary(self) -> TrackingSummary:
        """Aggregates and compact per-frame arrays (residual in the run's units)."""
        st = np.asarray(self.log.status, np.int64)
        fit = np.asarray(self.log.fitness, np.float64)
        tracked = st == 0
        skipped = np.isin(st, SKIPS)
        counts = {name: int(np.sum(st == k)) for k, name in enumerate(STATUS) if np.any(st == k)}
        res = np.asarray(self.log.residual, np.float64)
        cfg = self.cfg
        return TrackingSummary(
            method=cfg.method, init=cfg.init if self.photo else "posenet",
            posenet_pairs=self.posenet_pairs if self.posenet is not None else None,
            frames=int(len(st)), tracked=int(tracked.sum()), fallbacks=int((~tracked & ~skipped).sum()),
            skipped=int(skipped.sum()), status_counts=counts,
            fitness_median=float(np.median(fit[tracked])) if tracked.any() else None,
            residual_median=float(np.median(res[tracked])) if tracked.any() else None,
            prior_sigma=PriorSigma(cfg.prior_rotation, cfg.prior_translation) if cfg.method == "icp-prior" else None,
            thresholds=TrackingThresholds(cfg.min_fitness, cfg.max_residual, cfg.max_distance, max_correction(cfg),
                                          cfg.max_rotation),
            fitness=[round(x, 4) for x in self.log.fitness],
            residual=[None if not np.isfinite(x) else float(f"{x:.4g}") for x in self.log.residual],
            status=list(self.log.status))


def track_frames(stream: Iterator, tracker: ModelTracker, timer=None) -> Iterator:
    """Refine each ``FrameEstimate`` of ``stream``; after the consumers (the sinks) are done with
    a frame (the code after ``yield`` runs when they ask for the next one), fuse it into the
    tracking model, so frame i is aligned to the model of frames < i. timer: a
    ``StageTimer``-like object (``start``/``lap``) that gets the time as stage ``tracking``."""
    for est in stream:
        t = timer.start() if timer else None
        out = tracker.refine(est)
        if timer:
            timer.lap("tracking", t)
        yield out
        t = timer.start() if timer else None
        tracker.integrate(out)
        if timer:
            timer.lap("tracking", t)
