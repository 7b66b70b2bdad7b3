"""One evaluation API: what ``recon eval-*``, ``recon run``'s summary, training validation and
the ablation all call, so the same files give the same numbers everywhere.

Depth (Table 2, the reference's ``evaluate_depth.py``)::

    ev = DepthEvaluator(DepthProtocol())              # limits and scaling; max_depth=180.0 for SERV-CT
    for i, (pred, gt) in enumerate(stream):           # pred (h, w) depth; gt (H, W) mm, 0 = unknown
        row = ev.add(i, pred, gt)                     # DepthRow, or None when the frame is excluded
    result = ev.result()                              # DepthEvalResult; result.to_dict() -> JSON

``DepthEvaluator(protocol, pred_kind="sigmoid")`` takes DepthNet's sigmoid disparity and
``pred_kind="disparity"`` a scaled disparity (the reference's ``--save_pred_disps`` file); both
are resized as disparity and then inverted, the reference's order. ``ev.warnings`` lists
excluded frames and NaN/inf predicted pixels. ``median_ratio(pred, gt, protocol)`` is the
per-frame median ratio on exactly the evaluated pixels (for a pipeline that scales its depth).

Pose (the reference's ``evaluate_pose.py`` and evo's APE)::

    T_world_cam = trajectory_from_motions(T_next_prev)       # (N-1, 4, 4) motions -> (N, 4, 4)
    result = pose_metrics(T_world_cam, gt_T_world_cam)       # PoseEvalResult; .to_dict()

``result.ate_snippet`` / ``result.re_snippet`` equal what the reference prints (its windows,
including the shorter tail windows, and its ``sqrt(sum |e|^2) / k`` normalisation; RE in
radians); ``result.ate_sim3`` equals ``evo_ape tum gt.txt est.txt -as`` (in mm where evo
prints m for recon's TUM files); ``result.ate_window_rmse`` is a different, RMSE-normalised
full-window variant, reported under that name only.

Surfaces (meshes or point clouds, mm)::

    result = surface_metrics(mesh, gt_mesh_or_cloud, tau=1.0)   # SurfaceEvalResult; .to_dict()

Inputs may be ``trimesh`` meshes / point clouds, objects with ``vertices`` and ``faces`` (e.g.
``recon.fusion.Mesh``), ``(V, F)`` tuples, (N, 3) arrays, or .ply/.obj/... files (a file
without faces, such as SCARED's ``point_cloud.obj``, is a point cloud). Meshes are sampled
area-uniformly (``n_samples``, pred with ``seed``, GT with ``seed + 1``); clouds are used as
they are (cloud-to-cloud distances); a recon PLY whose header says it is in metres
(``recon run --mesh-units m``) is read back in mm. Crop rule (the only one): with ``crop_margin`` (mm, default
5) the GT keeps what lies inside the prediction's axis-aligned bounding box (of its vertices or
points) grown by ``crop_margin`` on every side -- a GT mesh the triangles whose centroid is
inside (sampled afterwards, so the samples stay dense near the reconstruction), a GT cloud its
points inside; ``crop_margin=None`` uses all of the GT.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from recon import metrics as M
from recon.errors import ReconError
from recon.metrics import DEPTH_METRICS, DepthProtocol
from recon.pointcloud import check_ply_complete, ply_units
from recon.stats import ci95
from recon.trajectory import MM_PER_M, motions_from_trajectory, trajectory_from_motions

__all__ = ["DepthProtocol", "DepthRow", "DepthEvalResult", "DepthEvaluator", "MetricSummary", "median_ratio",
           "trajectory_from_motions", "motions_from_trajectory", "ate_snippet", "re_snippet", "PoseEvalResult",
           "pose_metrics", "SurfaceEvalResult", "surface_metrics", "load_surface", "DEFAULT_CROP_MARGIN_MM",
           "DEFAULT_SURFACE_SAMPLES", "SNIPPET_TRACK_LENGTH", "DEPTH_UNITS", "POSE_UNITS", "SURFACE_UNITS",
           "POINTCLOUD_UNITS"]

SNIPPET_TRACK_LENGTH = 5  # the reference's track_length: 5 positions = 4 motions per full window
DEFAULT_CROP_MARGIN_MM = 5.0
DEFAULT_SURFACE_SAMPLES = 200_000
# The ``units`` block of each result (``recon.metrics.METRIC_UNITS``): mm, or dimensionless.
DEPTH_UNITS = M.metric_units((*DEPTH_METRICS, "scale", "min_depth", "max_depth"))
POSE_UNITS = M.metric_units(("ate_sim3", "ate_sim3_m", "sim3_scale", "ate_snippet", "ate_snippet_std",
                             "ate_snippet_ci95", "re_snippet", "re_snippet_std", "re_snippet_ci95", "ate_window_rmse",
                             "rpe_trans", "rpe_rot", "ate", "re", "scale"))
SURFACE_UNITS = M.metric_units(("accuracy", "completeness", "chamfer", "precision", "recall", "fscore", "tau",
                                "crop_margin"))
POINTCLOUD_UNITS = M.metric_units((*M.POINTCLOUD_METRICS, "scale", "min_depth", "max_depth", "tau"))


# --------------------------------------------------------------------------- depth
@dataclass(frozen=True)
class MetricSummary:
    """Mean of a per-frame metric with its t-distribution 95% CI (``recon.stats.ci95``)."""

    mean: float
    ci95: tuple[float, float]

    def to_dict(self) -> dict:
        return {"mean": self.mean, "ci95": [self.ci95[0], self.ci95[1]]}


@dataclass
class DepthRow:
    """One evaluated frame: ``metrics`` (``DEPTH_METRICS`` keys); scale: the median ratio applied
    (1.0 without median scaling); n_valid: pixels evaluated; n_excluded: GT-valid pixels dropped
    for a non-finite / non-positive prediction; n_nonfinite: NaN/inf pixels of the input."""

    frame: int
    metrics: dict[str, float]
    scale: float
    n_valid: int
    n_excluded: int
    n_nonfinite: int

    def to_dict(self) -> dict:
        """``{frame, abs_rel, ..., a3, scale, n_valid, n_excluded, n_nonfinite}``."""
        return {"frame": self.frame, **self.metrics, "scale": self.scale, "n_valid": self.n_valid,
                "n_excluded": self.n_excluded, "n_nonfinite": self.n_nonfinite}


@dataclass
class DepthEvalResult:
    """Per-metric mean and CI95 over the evaluated frames, the frame counts and rows."""

    metrics: dict[str, MetricSummary]
    n_frames: int  # frames evaluated
    n_frames_total: int  # frames added
    per_frame: list[DepthRow]
    warnings: list[dict]
    protocol: DepthProtocol
    pred_kind: str

    @property
    def n_frames_excluded(self) -> int:
        return self.n_frames_total - self.n_frames

    def to_dict(self, per_frame: bool = True) -> dict:
        """``{abs_rel..a3: {"mean", "ci95"}, n_frames, n_frames_total, n_frames_excluded,
        per_frame: [row dicts] (omitted with per_frame=False), warnings, protocol: {min_depth,
        max_depth, median_scaling, pred_kind}, units: DEPTH_UNITS}``."""
        out = {k: self.metrics[k].to_dict() for k in DEPTH_METRICS}
        out.update(n_frames=self.n_frames, n_frames_total=self.n_frames_total,
                   n_frames_excluded=self.n_frames_excluded)
        if per_frame:
            out["per_frame"] = [r.to_dict() for r in self.per_frame]
        out["warnings"] = list(self.warnings)
        out["protocol"] = {**asdict(self.protocol), "pred_kind": self.pred_kind}
        out["units"] = dict(DEPTH_UNITS)
        return out


def median_ratio(pred_depth: np.ndarray, gt_depth: np.ndarray, protocol: DepthProtocol | None = None) -> float | None:
    """``median(gt) / median(pred)`` over the pixels the protocol evaluates (GT valid, prediction
    finite and positive), both (H, W) at the same size; None when there is no such pixel."""
    p = protocol or DepthProtocol()
    pred = np.asarray(pred_depth, dtype=np.float64)
    gt = np.asarray(gt_depth, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"median_ratio: pred {pred.shape} and gt {gt.shape} differ in size")
    with np.errstate(invalid="ignore"):
        mask = p.gt_valid(gt) & np.isfinite(pred) & (pred > 0)
    return M.median_scale(pred, gt, mask) if mask.any() else None


class DepthEvaluator:
    """Streaming Table 2 evaluation: ``add`` one frame at a time, then ``result``.

    protocol: the limits and scaling (``DepthProtocol``); pred_kind: what ``add`` receives --
    ``"depth"``, ``"disparity"`` (scaled, 1/depth) or ``"sigmoid"`` (DepthNet's output); see
    ``recon.metrics.pred_to_depth_at``. label: names the prediction in warnings.
    """

    def __init__(self, protocol: DepthProtocol | None = None, pred_kind: str = "depth", label: str = "pred"):
        if pred_kind not in M.PRED_KINDS:
            raise ValueError(f"pred_kind {pred_kind!r}: expected one of {M.PRED_KINDS}")
        self.protocol = protocol or DepthProtocol()
        self.pred_kind = pred_kind
        self.label = label
        self.rows: list[DepthRow] = []
        self.warnings: list[dict] = []
        self.n_added = 0

    @property
    def n_frames(self) -> int:
        """Frames evaluated so far."""
        return len(self.rows)

    def prepare(self, frame: int, pred: np.ndarray, gt_depth: np.ndarray) -> M.DepthFrame | None:
        """Resize / mask / scale / clamp one frame (``recon.metrics.prepare_depth_frame``) and record
        its warnings; None when the frame cannot be evaluated. Counts the frame as added."""
        p = self.protocol
        f = M.prepare_depth_frame(pred, gt_depth, p.min_depth, p.max_depth, p.median_scaling, pred_kind=self.pred_kind)
        self.n_added += 1
        if f.n_nonfinite_input:
            self.warnings.append({"frame": int(frame), "kind": "nonfinite_pred", "count": f.n_nonfinite_input,
                                  "message": f"{self.label} frame {frame}: {f.n_nonfinite_input} NaN/inf predicted "
                                             f"pixels excluded ({f.n_excluded} GT-valid pixels dropped)"})
        if f.problem:
            self.warnings.append({"frame": int(frame), "kind": "no_valid_gt" if f.n_gt_valid == 0 else "no_valid_pred",
                                  "count": 1, "message": f"{self.label} frame {frame}: {f.problem}; frame excluded"})
            return None
        return f

    def add(self, frame: int, pred: np.ndarray, gt_depth: np.ndarray) -> DepthRow | None:
        """Evaluate one frame. pred: (h, w) of ``pred_kind`` (any size: resized to the GT's);
        gt_depth: (H, W) mm, 0/NaN where unknown. Returns the frame's row, or None (excluded,
        with a warning)."""
        gt = np.asarray(gt_depth, dtype=np.float64)
        f = self.prepare(frame, pred, gt)
        if f is None:
            return None
        row = DepthRow(int(frame), M.depth_errors(gt[f.mask], f.pred[f.mask]), float(f.scale), f.n_valid,
                       f.n_excluded, f.n_nonfinite_input)
        self.rows.append(row)
        return row

    def means(self) -> dict[str, float] | None:
        """Mean of each metric over the evaluated frames, or None before any."""
        if not self.rows:
            return None
        return {k: float(np.mean([r.metrics[k] for r in self.rows])) for k in DEPTH_METRICS}

    def result(self) -> DepthEvalResult:
        """The summary; ReconError when no frame could be evaluated."""
        if not self.rows:
            first = f" (first: {self.warnings[0]['message']})" if self.warnings else ""
            raise ReconError(f"{self.label}: no frame could be evaluated{first}; check the depth limits "
                             f"({self.protocol.min_depth}, {self.protocol.max_depth}) mm and the GT units (mm)")
        metrics = {}
        for k in DEPTH_METRICS:
            v = np.array([r.metrics[k] for r in self.rows])
            metrics[k] = MetricSummary(float(v.mean()), ci95(v))
        return DepthEvalResult(metrics, len(self.rows), self.n_added, list(self.rows), list(self.warnings),
                               self.protocol, self.pred_kind)


# --------------------------------------------------------------------------- pose
def _snippets(pred_T_world_cam: np.ndarray, gt_T_world_cam: np.ndarray, track_length: int) -> M.ReferenceSnippetErrors:
    pred, gt = _pose_pair(pred_T_world_cam, gt_T_world_cam)
    return M.reference_snippet_errors(motions_from_trajectory(pred), motions_from_trajectory(gt), track_length)


def _pose_pair(pred, gt) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[1:] != (4, 4) or pred.shape != gt.shape:
        raise ValueError(f"need two (N, 4, 4) camera-to-world trajectories of equal length, got {pred.shape} and {gt.shape}")
    if len(pred) < 3:
        raise ReconError(f"{len(pred)} poses: the pose evaluation needs at least 3 (two motions)")
    return pred, gt


def ate_snippet(pred_T_world_cam: np.ndarray, gt_T_world_cam: np.ndarray, track_length: int = SNIPPET_TRACK_LENGTH) -> float:
    """The reference's snippet ATE (mean over its windows; GT units) of two (N, 4, 4)
    camera-to-world trajectories (``recon.metrics.reference_snippet_errors`` on their motions)."""
    return float(_snippets(pred_T_world_cam, gt_T_world_cam, track_length).ate.mean())


def re_snippet(pred_T_world_cam: np.ndarray, gt_T_world_cam: np.ndarray, track_length: int = SNIPPET_TRACK_LENGTH) -> float:
    """The reference's snippet rotation error (mean over its windows; radians)."""
    return float(_snippets(pred_T_world_cam, gt_T_world_cam, track_length).re.mean())


@dataclass
class PoseEvalResult:
    """Pose metrics of one trajectory against GT (positions in GT units, mm for recon's data).

    ate_sim3: RMSE of the positions after Umeyama Sim(3) alignment (mm; ``ate_sim3_m`` is the
    same in metres, the number ``evo_ape tum gt.txt est.txt -as`` prints for TUM files), with
    sim3_scale; ate_snippet / re_snippet: the reference's snippet ATE (GT units) and RE
    (radians), means over its windows, with ``np.std`` (ddof 0, as the reference prints) and
    t-distribution CI95s; ate_window_rmse: mean over the full ``track_length``-frame windows of
    the RMSE of the positions relative to each window's first camera after the least-squares
    scale (``recon.metrics.ate_snippets``; not the reference's normalisation nor its windows;
    None with fewer than track_length poses); rpe_trans (GT units) / rpe_rot (degrees):
    frame-to-frame errors after the Sim(3) scale, RMSE; per_snippet: the reference's windows.
    ``to_dict`` adds ``units`` (``POSE_UNITS``).
    """

    ate_sim3: float
    ate_sim3_m: float
    sim3_scale: float
    ate_snippet: float
    ate_snippet_std: float
    ate_snippet_ci95: tuple[float, float]
    re_snippet: float
    re_snippet_std: float
    re_snippet_ci95: tuple[float, float]
    ate_window_rmse: float | None
    rpe_trans: float
    rpe_rot: float
    n_poses: int
    n_snippets: int
    track_length: int
    per_snippet: list[dict] = field(repr=False)

    def to_dict(self, per_snippet: bool = True) -> dict:
        d = asdict(self)
        d["ate_snippet_ci95"] = list(self.ate_snippet_ci95)
        d["re_snippet_ci95"] = list(self.re_snippet_ci95)
        if not per_snippet:
            del d["per_snippet"]
        d["units"] = dict(POSE_UNITS)
        return d


def pose_metrics(pred_T_world_cam: np.ndarray, gt_T_world_cam: np.ndarray,
                 track_length: int = SNIPPET_TRACK_LENGTH) -> PoseEvalResult:
    """All pose metrics of a predicted trajectory (N, 4, 4) against GT (N, 4, 4), both
    camera-to-world and already paired frame by frame (see ``recon.trajectory.associate``),
    N >= 3. The snippet metrics use the motions ``inv(T_{i+1}) @ T_i`` of each trajectory."""
    pred, gt = _pose_pair(pred_T_world_cam, gt_T_world_cam)
    sn = _snippets(pred, gt, track_length)
    _, s = M.align_sim3(pred, gt)
    rpe = M.rpe(pred, gt, scale=s)
    window = float(M.ate_snippets(pred, gt, track_length).ate.mean()) if len(pred) >= track_length else None
    per = [{"start": int(a), "n_positions": int(b), "ate": float(c), "re": float(d), "scale": float(e)}
           for a, b, c, d, e in zip(sn.start, sn.n_positions, sn.ate, sn.re, sn.scale)]
    ate = M.ate_sim3(pred, gt)
    return PoseEvalResult(
        ate_sim3=ate, ate_sim3_m=ate / MM_PER_M, sim3_scale=float(s),
        ate_snippet=float(sn.ate.mean()), ate_snippet_std=float(sn.ate.std()), ate_snippet_ci95=ci95(sn.ate),
        re_snippet=float(sn.re.mean()), re_snippet_std=float(sn.re.std()), re_snippet_ci95=ci95(sn.re),
        ate_window_rmse=window, rpe_trans=rpe["rpe_trans"], rpe_rot=rpe["rpe_rot"], n_poses=len(pred),
        n_snippets=len(per), track_length=int(track_length), per_snippet=per)


# --------------------------------------------------------------------------- surfaces
@dataclass
class _Surface:
    """A mesh (trimesh.Trimesh with faces) or a point cloud (points (N, 3) float64)."""

    mesh: object | None
    points: np.ndarray | None
    source: str

    @property
    def kind(self) -> str:
        return "mesh" if self.mesh is not None else "cloud"

    @property
    def vertices(self) -> np.ndarray:
        return np.asarray(self.mesh.vertices, np.float64) if self.mesh is not None else self.points


def load_surface(obj, what: str = "surface") -> _Surface:
    """A surface from any supported input (see the module doc); ReconError naming the file when
    it cannot be read or has no points."""
    import trimesh

    source = str(obj) if isinstance(obj, (str, Path)) else what
    to_mm = 1.0
    if isinstance(obj, (str, Path)):
        path = Path(obj)
        if not path.is_file():
            raise ReconError(f"{path}: {what} not found" + ("; pass a mesh or point cloud file, not a folder"
                                                             if path.is_dir() else ""))
        if path.stat().st_size == 0:
            raise ReconError(f"{path}: {what} is an empty file (0 bytes); pass a .ply/.obj mesh or point cloud")
        if path.suffix.lower() == ".ply":
            check_ply_complete(path)  # trimesh reads a cut ASCII PLY as a smaller surface without a word
        if ply_units(path) == "m":  # a recon PLY written with --mesh-units m: back to mm
            to_mm = MM_PER_M
        try:
            obj = trimesh.load(str(path), process=False)
        except Exception as exc:  # trimesh raises many types on bad files
            raise ReconError(f"{path}: cannot read {what} ({type(exc).__name__}: {exc}); pass a valid .ply/.obj file") from None
        if isinstance(obj, trimesh.Scene):
            geoms = list(obj.geometry.values())
            meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
            if meshes:
                obj = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
            else:
                pts = [np.asarray(g.vertices) for g in geoms if hasattr(g, "vertices")]
                obj = np.concatenate(pts) if pts else np.zeros((0, 3))
    if isinstance(obj, tuple) and len(obj) == 2:
        obj = trimesh.Trimesh(np.asarray(obj[0], np.float64), np.asarray(obj[1], np.int64), process=False)
    elif not isinstance(obj, (trimesh.Trimesh, trimesh.PointCloud, np.ndarray)) and hasattr(obj, "vertices"):
        faces = np.asarray(getattr(obj, "faces", np.zeros((0, 3))), np.int64).reshape(-1, 3)
        obj = trimesh.Trimesh(np.asarray(obj.vertices, np.float64), faces, process=False)
    if isinstance(obj, trimesh.Trimesh) and len(obj.faces):
        surf = _Surface(obj, None, source)
    elif isinstance(obj, (trimesh.Trimesh, trimesh.PointCloud)):
        surf = _Surface(None, np.asarray(obj.vertices, np.float64).reshape(-1, 3), source)
    elif isinstance(obj, np.ndarray) or isinstance(obj, (list, tuple)):
        a = np.asarray(obj, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ReconError(f"{source}: a point cloud must be (N, 3), got shape {a.shape}")
        surf = _Surface(None, a, source)
    else:
        raise ReconError(f"{source}: unsupported {what} ({type(obj).__name__}); pass a mesh or point cloud file")
    if to_mm != 1.0:
        if surf.mesh is not None:
            surf.mesh.apply_scale(to_mm)
        else:
            surf.points = surf.points * to_mm
    if len(surf.vertices) == 0:
        raise ReconError(f"{source}: {what} is empty (no vertices / points); pass a non-empty mesh or point cloud")
    if not np.all(np.isfinite(surf.vertices)):
        raise ReconError(f"{source}: {what} has NaN/inf coordinates; regenerate it")
    return surf


@dataclass
class SurfaceEvalResult:
    """Distances between a reconstructed surface and the GT (mm): accuracy (mean pred -> nearest
    GT), completeness (mean GT -> nearest pred), chamfer (their mean), precision / recall
    (fraction of pred / GT points within tau of the other side), fscore (their harmonic mean);
    the point counts after sampling and cropping, what each side was, and the settings."""

    accuracy: float
    completeness: float
    chamfer: float
    precision: float
    recall: float
    fscore: float
    tau: float
    n_pred_points: int
    n_gt_points: int
    pred_kind: str  # "mesh" (sampled) | "cloud"
    gt_kind: str
    crop_margin: float | None
    n_samples: int
    seed: int

    def to_dict(self) -> dict:
        """The fields, and ``units`` (``SURFACE_UNITS``)."""
        return {**asdict(self), "units": dict(SURFACE_UNITS)}


def _crop_gt(gt: _Surface, lo: np.ndarray, hi: np.ndarray) -> _Surface:
    if gt.mesh is not None:
        c = gt.mesh.triangles_center
        keep = np.flatnonzero(np.all((c >= lo) & (c <= hi), axis=1))
        if len(keep) == 0:
            return _Surface(None, np.zeros((0, 3)), gt.source)
        return _Surface(gt.mesh.submesh([keep], append=True), None, gt.source)
    inside = np.all((gt.points >= lo) & (gt.points <= hi), axis=1)
    return _Surface(None, gt.points[inside], gt.source)


def _points(s: _Surface, n_samples: int, seed: int) -> np.ndarray:
    if s.mesh is None:
        return s.points
    import trimesh

    pts, _ = trimesh.sample.sample_surface(s.mesh, int(n_samples), seed=seed)
    return np.asarray(pts, np.float64)


def surface_metrics(pred_mesh_or_points, gt_mesh_or_points, tau: float = 1.0,
                    n_samples: int = DEFAULT_SURFACE_SAMPLES, seed: int = 0,
                    crop_margin: float | None = DEFAULT_CROP_MARGIN_MM) -> SurfaceEvalResult:
    """Accuracy, completeness, chamfer and precision / recall / fscore at ``tau`` (mm) of a
    reconstruction against GT (inputs, sampling and the crop rule: the module doc)."""
    if not tau > 0:
        raise ReconError(f"tau {tau}: the F-score threshold must be positive (mm)")
    if n_samples < 1:
        raise ReconError(f"n_samples {n_samples}: must be at least 1")
    pred = load_surface(pred_mesh_or_points, "prediction")
    gt = load_surface(gt_mesh_or_points, "GT")
    if crop_margin is not None:
        v = pred.vertices
        lo, hi = v.min(0) - crop_margin, v.max(0) + crop_margin
        gt = _crop_gt(gt, lo, hi)
        if gt.mesh is None and len(gt.points) == 0:
            raise ReconError(f"{gt.source}: no GT inside the prediction's bounding box grown by {crop_margin} mm; "
                             "are both in the same frame and unit (mm)? (or evaluate without the crop)")
    P = _points(pred, n_samples, seed)
    G = _points(gt, n_samples, seed + 1)
    m = M.cloud_metrics(P, G, tau)
    return SurfaceEvalResult(accuracy=m["accuracy"], completeness=m["completeness"], chamfer=m["chamfer"],
                             precision=m["precision"], recall=m["recall"], fscore=m["fscore"], tau=float(tau),
                             n_pred_points=len(P), n_gt_points=len(G), pred_kind=pred.kind, gt_kind=gt.kind,
                             crop_margin=None if crop_margin is None else float(crop_margin),
                             n_samples=int(n_samples), seed=int(seed))
