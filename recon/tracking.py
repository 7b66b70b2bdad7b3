"""Frame-to-model tracking: refine each frame's pose against the TSDF fused so far.

The stream of ``recon run`` gives poses chained from PoseNet's relative motions, so their errors
accumulate. ``ModelTracker`` (KinectFusion-style) takes, for frame i,

    T_pred = T_refined(i-1) @ inv(T_raw(i-1)) @ T_raw(i)      (PoseNet's motion as the initial guess)

ray-casts the model at ``T_pred`` (vertex and normal maps) and aligns the frame's depth to it by
projective point-to-plane ICP (Gauss-Newton, Huber weights); ``icp-prior`` adds a Gaussian prior
on the correction (PoseNet's motion is trusted to ``--track-prior-*``), because network depth
(~6 % error) biases the geometric term. When the alignment is poor (too few
inliers, large residual, a correction too large to be plausible, or a singular system) the frame
keeps ``T_pred`` and the fallback is counted.

Units. Open3D's ``VoxelBlockGrid.ray_cast`` finds no surface at millimetre scale (a 0.9 mm voxel
grid in mm renders nothing; the same grid in metres or decimetres works: FACTS.md and a probe on
the demo sequence). The tracker therefore keeps its own small TSDF in *tracking units*: the run's
units times ``TRACK_MEDIAN_DEPTH / median depth`` of the first fused keyframe, so the scene sits at
a metre-like scale whatever the run's units (mm or relative). Every threshold is a multiple of
the fusion voxel (or a fraction of that median depth), so it is scale-aware. The tracker's grid
fuses the same keyframes with the same (refined) poses as ``FusionSink``'s; the outputs' TSDF is
left as it is (``--tracking none`` is byte-identical to the plain chain).

State: the model grid, the previous raw and refined poses, and per-frame scalars for the summary.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from recon.geometry import axis_angle_to_matrix_np, backproject_np, invert_transform_np, rotation_angle_np

TRACK_MEDIAN_DEPTH = 0.075  # scene median depth in tracking units (metre-like: Open3D's ray cast works there)

# Why a frame kept the PoseNet prediction (0 = tracked). 1-2 are skips (nothing to align: frame 0, a frame
# without depth, e.g. non-keyframes of the fast path); 3-7 are fallbacks (the alignment was judged poor).
STATUS = ("tracked", "no_model", "no_depth", "few_points", "low_fitness", "high_residual", "large_correction",
          "singular")
SKIPS = (1, 2)


@dataclass
class ICPResult:
    """T: (4, 4) correction, source camera -> predicted camera; fitness: inlier fraction of the
    valid source points; residual: RMS point-to-plane distance of the inliers (input units);
    points: valid source points; singular: the normal equations were ill-conditioned."""

    T: np.ndarray
    fitness: float
    residual: float
    points: int
    iterations: int
    singular: bool = False


def sample_points(depth: np.ndarray, K: np.ndarray, step: int) -> np.ndarray:
    """Every ``step``-th pixel of depth (H, W) (0 / non-finite = unknown) back-projected with K
    (3, 3): camera-frame points (M, 3) in the depth's units."""
    d = depth[::step, ::step]
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[v, u].astype(np.float64)
    u, v = u * step, v * step
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)


def vertex_normal_maps(depth: np.ndarray, K: np.ndarray, max_jump: float) -> tuple[np.ndarray, np.ndarray]:
    """depth (H, W) (0 = unknown) -> (vertex, normal), each (H, W, 3) float32 in the camera frame:
    back-projected points and unit normals from central differences (zero at the border, next to
    unknown pixels, and across depth jumps larger than ``max_jump``)."""
    V = backproject_np(depth, K).astype(np.float32)
    V[depth <= 0] = 0.0
    N = np.zeros_like(V)
    dx = V[1:-1, 2:] - V[1:-1, :-2]
    dy = V[2:, 1:-1] - V[:-2, 1:-1]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    d = depth
    ok = ((d[1:-1, 2:] > 0) & (d[1:-1, :-2] > 0) & (d[2:, 1:-1] > 0) & (d[:-2, 1:-1] > 0) & (d[1:-1, 1:-1] > 0)
          & (np.abs(dx[..., 2]) < 2 * max_jump) & (np.abs(dy[..., 2]) < 2 * max_jump) & (norm[..., 0] > 0))
    N[1:-1, 1:-1] = np.where(ok[..., None], n / np.maximum(norm, 1e-30), 0.0)
    V[1:-1, 1:-1][~ok] = 0.0
    V[[0, -1], :] = 0.0
    V[:, [0, -1]] = 0.0
    return V, N


def _rotvec(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> rotation vector (3,), rad."""
    angle = float(rotation_angle_np(R))
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle


def _se3(xi: np.ndarray) -> np.ndarray:
    """Twist (6,) = (rotation vector, translation) -> (4, 4) (rotation exact, translation first order)."""
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix_np(xi[:3])
    T[:3, 3] = xi[3:]
    return T


def icp_point_to_plane(points: np.ndarray, vertex: np.ndarray, normal: np.ndarray, K: np.ndarray,
                       max_distance: float, huber: float, iterations: int = 10,
                       T_init: np.ndarray | None = None, prior: np.ndarray | None = None) -> ICPResult:
    """Projective point-to-plane ICP of source points onto a rendered target view.

    points: (M, 3) source camera frame; vertex, normal: (H, W, 3) the target view's surface points
    and unit normals in the target camera frame (zero where nothing was rendered); K: (3, 3) of the
    target view. Each source point, moved by the current estimate, is paired with the target pixel
    it projects to; pairs farther apart than ``max_distance`` are outliers; inliers are weighted
    by Huber with ``huber``. prior: (6,) information (1 / sigma^2 of rotation in rad and of
    translation in the input units, per residual variance ``huber^2``) pulling the correction
    towards the identity (the PoseNet prediction); None = no prior. Returns the correction T
    (source -> target camera).
    """
    H, W = vertex.shape[:2]
    T = np.eye(4) if T_init is None else np.array(T_init, np.float64)
    n_pts = len(points)
    fitness, residual, singular, it = 0.0, float("inf"), False, 0
    for it in range(1, iterations + 1):
        q = points @ T[:3, :3].T + T[:3, 3]
        z = q[:, 2]
        ok = z > 1e-9
        u = np.full(n_pts, -1, np.int64)
        v = np.full(n_pts, -1, np.int64)
        u[ok] = np.rint(q[ok, 0] / z[ok] * K[0, 0] + K[0, 2]).astype(np.int64)
        v[ok] = np.rint(q[ok, 1] / z[ok] * K[1, 1] + K[1, 2]).astype(np.int64)
        ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
        idx = np.nonzero(ok)[0]
        tv, tn = vertex[v[idx], u[idx]].astype(np.float64), normal[v[idx], u[idx]].astype(np.float64)
        has = tv[:, 2] > 0
        diff = q[idx] - tv
        inl = has & (np.linalg.norm(diff, axis=1) < max_distance)
        qi, ni, di = q[idx][inl], tn[inl], diff[inl]
        r = np.einsum("ij,ij->i", ni, di)
        fitness = float(len(r)) / max(n_pts, 1)
        residual = float(np.sqrt(np.mean(r ** 2))) if len(r) else float("inf")
        if len(r) < 6:
            singular = True
            break
        J = np.concatenate([np.cross(qi, ni), ni], axis=1)  # d r / d(omega, tau) for q -> q + omega x q + tau
        w = np.minimum(1.0, huber / np.maximum(np.abs(r), 1e-12))
        A = J.T @ (J * w[:, None])
        b = -J.T @ (w * r)
        if prior is not None:  # Gauss-Newton on |r|^2 / huber^2 + xi_total^T diag(prior) xi_total
            P = np.diag(prior) * huber ** 2
            xi_total = np.concatenate([_rotvec(T[:3, :3]), T[:3, 3]])
            A = A + P
            b = b - P @ xi_total
        ev = np.linalg.eigvalsh(A)
        if ev[0] <= 1e-9 * max(ev[-1], 1e-30):
            singular = True
            break
        xi = np.linalg.solve(A, b)
        T = _se3(xi) @ T
        if np.linalg.norm(xi[:3]) < 1e-6 and np.linalg.norm(xi[3:]) < 1e-4 * huber:
            break
    return ICPResult(T, fitness, residual, n_pts, it, singular)


def validate(cfg) -> None:
    """One-line ``ReconError`` for tracking settings no data could make valid."""
    from recon.errors import ReconError

    checks = [(cfg.iterations >= 1, f"--track-iterations {cfg.iterations}: must be >= 1"),
              (cfg.pixel_step is None or cfg.pixel_step >= 1, f"--track-step {cfg.pixel_step}: must be >= 1"),
              (cfg.min_points >= 6, f"--track-min-points {cfg.min_points}: must be >= 6 (six unknowns)"),
              (0.0 <= cfg.min_fitness <= 1.0, f"--track-min-fitness {cfg.min_fitness}: must be in 0-1")]
    for name, value in (("--track-max-distance", cfg.max_distance), ("--track-max-residual", cfg.max_residual),
                        ("--track-max-correction", cfg.max_correction), ("--track-max-rotation", cfg.max_rotation),
                        ("--track-prior-rotation", cfg.prior_rotation),
                        ("--track-prior-translation", cfg.prior_translation)):
        checks.append((np.isfinite(value) and value > 0, f"{name} {value}: must be a positive number"))
    for ok, msg in checks:
        if not ok:
            raise ReconError(msg)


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

    def __init__(self, cfg, K: np.ndarray, size: tuple[int, int], fusion, device: str = "cpu"):
        validate(cfg)
        self.cfg, self.K, self.size, self.fusion, self.device = cfg, np.asarray(K, np.float64), size, fusion, device
        self.model = None  # recon.fusion.TSDFVolume in tracking units
        self.to_track = 1.0  # run units -> tracking units
        self.prev_raw: np.ndarray | None = None
        self.prev_refined: np.ndarray | None = None
        self.log = TrackingLog()
        self.n_fallbacks = 0
        self.last: dict = {}

    # -- model --------------------------------------------------------------------------
    def integrate(self, est) -> None:
        """Fuse ``est`` into the tracking model if the FusionSink has just fused it (same
        keyframes, same depth, same refined pose)."""
        fusion = self.fusion
        if not fusion.keyframes or fusion.keyframes[-1] != est.index:
            return
        if self.model is None:
            self.start_model(fusion.voxel, fusion.tsdf.truncation, fusion.tsdf.max_depth, fusion.median_depth,
                             fusion.plan.cfg.fusion.block_count)
        self.fuse(fusion.fuse_depth(est.depth), est.image, est.T_world_cam)

    def start_model(self, voxel: float, truncation: float, max_depth: float, median_depth: float,
                    block_count: int = 20000) -> None:
        """Create the model TSDF: lengths in run units, scaled by TRACK_MEDIAN_DEPTH / median_depth."""
        from recon.fusion import TSDFVolume

        self.to_track = TRACK_MEDIAN_DEPTH / median_depth
        s = self.to_track
        self.model = TSDFVolume(voxel * s, truncation * s, block_count, max_depth * s, self.device)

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
        raw = np.asarray(est.T_world_cam, np.float64)
        if self.prev_raw is None:
            pred = raw
        else:
            pred = self.prev_refined @ invert_transform_np(self.prev_raw) @ raw
        T, fitness, residual, status = self._align(est, pred)
        self.prev_raw, self.prev_refined = raw, T
        self.log.add(fitness, residual, status)
        if status not in SKIPS and status != 0:
            self.n_fallbacks += 1
        self.last = {"index": est.index, "fitness": fitness, "residual": residual, "status": STATUS[status],
                     "fallbacks": self.n_fallbacks}
        return dataclasses.replace(est, T_world_cam=T)

    def _align(self, est, pred: np.ndarray) -> tuple[np.ndarray, float, float, int]:
        """(pose, fitness, residual in run units, status index)."""
        cfg = self.cfg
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
        if shift > cfg.max_correction * TRACK_MEDIAN_DEPTH or angle > cfg.max_rotation:
            return 6
        return 0

    def summary(self) -> dict:
        """Aggregates and compact per-frame arrays (residual in the run's units)."""
        st = np.asarray(self.log.status, np.int64)
        fit = np.asarray(self.log.fitness, np.float64)
        tracked = st == 0
        skipped = np.isin(st, SKIPS)
        counts = {name: int(np.sum(st == k)) for k, name in enumerate(STATUS) if np.any(st == k)}
        res = np.asarray(self.log.residual, np.float64)
        return {
            "method": self.cfg.method, "frames": int(len(st)), "tracked": int(tracked.sum()),
            "fallbacks": int((~tracked & ~skipped).sum()), "skipped": int(skipped.sum()), "status_counts": counts,
            "fitness_median": float(np.median(fit[tracked])) if tracked.any() else None,
            "residual_median": float(np.median(res[tracked])) if tracked.any() else None,
            "prior_sigma": ({"rotation_deg": self.cfg.prior_rotation,
                             "translation_of_median_depth": self.cfg.prior_translation}
                            if self.cfg.method == "icp-prior" else None),
            "thresholds": {"min_fitness": self.cfg.min_fitness, "max_residual_voxels": self.cfg.max_residual,
                           "max_distance_voxels": self.cfg.max_distance,
                           "max_correction_of_median_depth": self.cfg.max_correction,
                           "max_rotation_deg": self.cfg.max_rotation},
            "per_frame": {"fitness": [round(x, 4) for x in self.log.fitness],
                          "residual": [None if not np.isfinite(x) else float(f"{x:.4g}") for x in self.log.residual],
                          "status": self.log.status, "status_names": list(STATUS)},
        }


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
