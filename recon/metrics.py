"""Evaluation metrics of the paper, as pure functions on numpy arrays.

Depth (Table 2), per frame, on the pixels where the GT is valid (``min_depth < d* < max_depth``)
and the prediction finite:

* ``abs_rel = mean(|d* - d| / d*)``, ``sq_rel = mean((d* - d)^2 / d*)``,
  ``rmse = sqrt(mean((d* - d)^2))``, ``rmse_log = sqrt(mean((log d* - log d)^2))``,
  ``a1, a2, a3 = mean(max(d/d*, d*/d) < 1.25^k)`` for k = 1, 2, 3.
* Protocol (``DepthProtocol``, the only place the limits are written): the prediction is
  resized to the GT size (bilinear; a disparity is resized as disparity and then inverted, the
  reference's order), multiplied by the per-frame median ratio ``median(d*) / median(d)`` over
  the valid pixels (unless disabled), then clamped to ``[min_depth, max_depth]``.

Pose (``T_world_cam`` camera-to-world, (N, 4, 4); motions ``T_next_prev`` (N-1, 4, 4), entry i
mapping camera-i points into camera i+1; positions in the GT's unit):

* ``reference_snippet_errors``: the reference's ``evaluate_pose.py`` loop (snippet ATE and RE),
  what the paper's pose numbers are. See its docstring.
* ``ate_snippets``: a different, RMSE-normalised variant over full windows only (kept for
  ``ate_window_rmse``); its numbers are not the paper's.
* ``ate_sim3``: RMSE of the positions after a Umeyama Sim(3) alignment of the whole trajectory
  (= ``evo_ape ... -as``).
* ``rpe``: frame-to-frame relative pose error after the Sim(3) scale.

Point clouds (mm): nearest-neighbour distances with scipy's cKDTree (``cloud_metrics``), from
depth maps (``pointcloud_frame_metrics``, Table 9's protocol); meshes and clouds through
``recon.evaluation.surface_metrics``.

Inputs are never modified in place.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recon.errors import ReconError
from recon.geometry import DEPTH_CAP_MM, backproject_np, rotation_angle_np

DEPTH_METRICS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
CLOUD_METRICS: tuple[str, ...] = ("accuracy", "completeness", "chamfer", "fscore", "precision", "recall")
POINTCLOUD_METRICS: tuple[str, ...] = ("accuracy", "sq_rel", "rmse_log", "completeness", "chamfer", "fscore")

# The unit of every number the evaluation reports, by key: the ``units`` block of each result
# (``metric_units``) and the unit column of the CLI tables. Lengths are in the GT's unit, which
# is mm in recon (TUM / KITTI files in metres are read as mm); "m" only where the key says so
# (``ate_sim3_m``: the number ``evo_ape tum gt.txt est.txt -as`` prints for TUM files in metres).
# Dimensionless: "ratio" (relative to the GT, or a scale factor), "log ratio" (natural log of a
# depth ratio), "fraction" (a share in [0, 1]). Keys of per-frame / per-snippet rows and of the
# compare block have the unit of the metric they are named after.
METRIC_UNITS: dict[str, str] = {
    # depth (Table 2) and its protocol
    "abs_rel": "ratio", "sq_rel": "mm", "rmse": "mm", "rmse_log": "log ratio",
    "a1": "fraction", "a2": "fraction", "a3": "fraction", "scale": "ratio", "min_depth": "mm", "max_depth": "mm",
    # pose
    "ate_sim3": "mm", "ate_sim3_m": "m", "sim3_scale": "ratio", "ate_snippet": "mm", "ate_snippet_std": "mm",
    "ate_snippet_ci95": "mm", "re_snippet": "rad", "re_snippet_std": "rad", "re_snippet_ci95": "rad",
    "ate_window_rmse": "mm", "rpe_trans": "mm", "rpe_rot": "deg", "ate": "mm", "re": "rad",
    # point clouds and surfaces
    "accuracy": "mm", "completeness": "mm", "chamfer": "mm", "precision": "fraction", "recall": "fraction",
    "fscore": "fraction", "tau": "mm", "crop_margin": "mm", "completeness_seen": "mm", "recall_seen": "fraction",
}


def metric_units(keys) -> dict[str, str]:
    """``{key: unit}`` for those of ``keys`` that carry a unit (``METRIC_UNITS``), in their order."""
    return {k: METRIC_UNITS[k] for k in keys if k in METRIC_UNITS}


# --------------------------------------------------------------------------- depth
PRED_KINDS: tuple[str, ...] = ("depth", "disparity", "sigmoid")


@dataclass(frozen=True)
class DepthProtocol:
    """Table 2's evaluation rules (the reference's ``evaluate_depth.py``), in one place.

    GT pixels are valid in the open interval (min_depth, max_depth) mm; predictions are clamped
    to [min_depth, max_depth] after the per-frame median scaling. max_depth: 150 mm for SCARED
    and Hamlyn, 180 mm for SERV-CT.
    """

    min_depth: float = 1e-3  # mm
    max_depth: float = DEPTH_CAP_MM  # mm
    median_scaling: bool = True  # per-frame median(gt) / median(pred) over the evaluated pixels

    def __post_init__(self):
        if not (0 <= self.min_depth < self.max_depth):
            from recon.errors import ReconError

            raise ReconError(f"depth limits ({self.min_depth}, {self.max_depth}) mm: need 0 <= min_depth < max_depth; "
                             "fix --min-depth / --max-depth")

    def gt_valid(self, gt: np.ndarray) -> np.ndarray:
        """(H, W) bool: GT pixels the protocol evaluates (finite, in (min_depth, max_depth))."""
        gt = np.asarray(gt, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return np.isfinite(gt) & (gt > self.min_depth) & (gt < self.max_depth)


def depth_errors(gt: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """Table 2's metrics on matched values. gt, pred: (M,) positive depths, same unit, M >= 1."""
    gt = np.asarray(gt, dtype=np.float64).ravel()
    pred = np.asarray(pred, dtype=np.float64).ravel()
    if gt.shape != pred.shape or gt.size == 0:
        raise ValueError(f"depth_errors: need equal non-empty arrays, got {gt.shape} and {pred.shape}")
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def median_scale(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """Per-frame median scaling ratio ``median(gt[mask]) / median(pred[mask])``.

    pred, gt: (H, W) depths; mask: (H, W) bool, non-empty. Returns the factor to multiply pred by.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise ValueError("median_scale: empty mask")
    return float(np.median(np.asarray(gt)[mask]) / np.median(np.asarray(pred)[mask]))


def resize_to(pred: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of a (h, w) map to ``shape = (H, W)`` (OpenCV); float64 copy."""
    import cv2

    pred = np.asarray(pred, dtype=np.float64)
    if pred.shape == tuple(shape):
        return pred.copy()
    return cv2.resize(pred, (int(shape[1]), int(shape[0])), interpolation=cv2.INTER_LINEAR)


def resize_finite(x: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, int]:
    """``resize_to`` that keeps NaN/inf from bleeding into neighbours through the bilinear filter.

    x: (h, w). Returns ``(resized (H, W) float64, n_nonfinite input pixels)``; output pixels whose
    filter footprint touched a non-finite input pixel are NaN.
    """
    x = np.asarray(x, dtype=np.float64)
    finite = np.isfinite(x)
    n_nonfinite = int(x.size - finite.sum())
    if not n_nonfinite:
        return resize_to(x, shape), 0
    resized = resize_to(np.where(finite, x, 0.0), shape)
    ok = resize_to(finite.astype(np.float64), shape) > 1.0 - 1e-6
    resized[~ok] = np.nan
    return resized, n_nonfinite


def pred_to_depth_at(pred: np.ndarray, shape: tuple[int, int], pred_kind: str = "depth") -> tuple[np.ndarray, int]:
    """A prediction as depth at the GT size, in the reference's order of operations.

    pred: (h, w); ``pred_kind``: ``"depth"`` (resized as depth), ``"disparity"`` (scaled
    disparity 1/depth, e.g. the reference's ``--save_pred_disps`` file: resized, then inverted),
    ``"sigmoid"`` (DepthNet's sigmoid output: ``geometry.disp_to_depth``'s scaled disparity,
    resized, then inverted; the reference's ``evaluate_depth.py``). Returns ``(depth (H, W)
    float64, n_nonfinite input pixels)``; a disparity <= 0 gives a non-positive or infinite depth,
    which the evaluation excludes.
    """
    if pred_kind not in PRED_KINDS:
        raise ValueError(f"pred_kind {pred_kind!r}: expected one of {PRED_KINDS}")
    pred = np.asarray(pred, dtype=np.float64)
    if pred_kind == "sigmoid":
        from recon.geometry import disp_to_depth

        pred = disp_to_depth(pred)[0]
    resized, n_nonfinite = resize_finite(pred, shape)
    if pred_kind == "depth":
        return resized, n_nonfinite
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / resized, n_nonfinite


@dataclass
class DepthFrame:
    """A prediction prepared for evaluation against one GT frame (Table 2's protocol).

    pred: (H, W) scaled and clamped prediction at the GT size; mask: (H, W) pixels evaluated;
    gt_valid: (H, W) GT pixels in (min, max) (mask is a subset); scale: the median ratio applied (1.0 without median scaling); n_gt_valid: GT pixels in
    (min, max); n_nonfinite_input: NaN/inf pixels of the input prediction (its own size);
    n_excluded: GT-valid pixels dropped because the resized prediction was not finite or <= 0.
    """

    pred: np.ndarray
    mask: np.ndarray
    gt_valid: np.ndarray
    scale: float
    n_gt_valid: int
    n_nonfinite_input: int
    n_excluded: int
    problem: str | None = None  # why the frame cannot be evaluated, or None

    @property
    def n_valid(self) -> int:
        return int(self.mask.sum())


def prepare_depth_frame(pred: np.ndarray, gt: np.ndarray, min_depth: float = DepthProtocol.min_depth,
                        max_depth: float = DepthProtocol.max_depth,
                        median_scaling: bool = DepthProtocol.median_scaling, pred_kind: str = "depth") -> DepthFrame:
    """Resize, mask, median-scale and clamp one prediction (``DepthProtocol``'s rules).

    pred: (h, w) depth (any unit for median scaling, else the GT's), or a disparity
    (``pred_kind``, see ``pred_to_depth_at``); gt: (H, W) mm, invalid pixels 0/NaN or outside
    (min_depth, max_depth). Non-finite predicted pixels are counted and excluded, never silently
    used. ``problem`` is set when nothing can be evaluated.
    """
    protocol = DepthProtocol(min_depth, max_depth, median_scaling)
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.ndim != 2 or gt.ndim != 2:
        raise ValueError(f"prepare_depth_frame: need 2-D maps, got {pred.shape} and {gt.shape}")
    resized, n_nonfinite = pred_to_depth_at(pred, gt.shape, pred_kind)
    gt_valid = protocol.gt_valid(gt)
    with np.errstate(invalid="ignore"):
        pred_ok = np.isfinite(resized) & (resized > 0)
    mask = gt_valid & pred_ok
    n_gt = int(gt_valid.sum())
    frame = DepthFrame(pred=resized, mask=mask, gt_valid=gt_valid, scale=1.0, n_gt_valid=n_gt,
                       n_nonfinite_input=n_nonfinite, n_excluded=int(n_gt - mask.sum()))
    if n_gt == 0:
        frame.problem = f"no GT pixel in ({min_depth}, {max_depth})"
        return frame
    if not mask.any():
        frame.problem = "no finite positive predicted depth on the GT-valid pixels"
        return frame
    if median_scaling:
        frame.scale = median_scale(resized, gt, mask)
    scaled = np.where(mask, resized * frame.scale, 0.0)
    frame.pred = np.clip(scaled, min_depth, max_depth)
    return frame


def depth_metrics(pred: np.ndarray, gt: np.ndarray, min_depth: float = DepthProtocol.min_depth,
                  max_depth: float = DepthProtocol.max_depth,
                  median_scaling: bool = DepthProtocol.median_scaling) -> dict[str, float]:
    """Table 2's metrics of one frame (``DEPTH_METRICS`` keys).

    pred: (h, w) depth, resized to gt's size; gt: (H, W) mm. Raises ValueError when the frame
    has no evaluable pixel (see ``prepare_depth_frame`` for the counts).
    """
    f = prepare_depth_frame(pred, gt, min_depth, max_depth, median_scaling)
    if f.problem:
        raise ValueError(f"depth_metrics: {f.problem}")
    return depth_errors(np.asarray(gt, dtype=np.float64)[f.mask], f.pred[f.mask])


# --------------------------------------------------------------------------- pose
def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    src, dst: (N, 3) corresponding points, N >= 3 (non-collinear for a unique R). Returns
    ``(s, R (3, 3), t (3,))``; s = 1 when ``with_scale`` is False.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 2:
        raise ValueError(f"umeyama_alignment: need two (N, 3) arrays, N >= 2; got {src.shape}, {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = np.mean(np.sum(xs**2, axis=1))
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if (with_scale and var_s > 0) else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def _rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices (..., 3, 3) in degrees (``geometry.rotation_angle``)."""

    return np.degrees(rotation_angle_np(R))


def _check_poses(pred: np.ndarray, gt: np.ndarray, min_len: int) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[1:] != (4, 4) or gt.shape != pred.shape:
        raise ValueError(f"need two (N, 4, 4) pose arrays of equal length, got {pred.shape} and {gt.shape}")
    if len(pred) < min_len:
        raise ValueError(f"need at least {min_len} poses, got {len(pred)}")
    return pred, gt


@dataclass
class SnippetErrors:
    """Per-snippet errors. start: (S,) first frame index; ate: (S,) RMSE of the positions after
    the least-squares scale, GT units; ate_sfmlearner: (S,) ``sqrt(sum |e|^2) / k``, the
    normalisation of SfMLearner's and the reference's code (= ate / sqrt(k)); re: (S,) mean
    rotation error of frames 1..k-1 in degrees; scale: (S,) the fitted scales."""

    start: np.ndarray
    ate: np.ndarray
    ate_sfmlearner: np.ndarray
    re: np.ndarray
    scale: np.ndarray = field(repr=False)


def ate_snippets(pred_T_world_cam: np.ndarray, gt_T_world_cam: np.ndarray, snippet: int = 5) -> SnippetErrors:
    """SfMLearner's snippet ATE and rotation error over all overlapping k-frame windows.

    pred_T_world_cam, gt_T_world_cam: (N, 4, 4) camera-to-world, N >= snippet. For each window
    j = i..i+k-1 (i = 0..N-k) both trajectories are expressed relative to the window's first
    camera, ``P_j = inv(T_i) @ T_j`` (so position 0 is the origin for both, SfMLearner's offset
    alignment), the prediction's positions p_j get the least-squares scale
    ``s = sum(g_j . p_j) / sum(|p_j|^2)``, and

    * ``ate`` = sqrt(mean_j |s p_j - g_j|^2) (RMSE over the k positions, GT units);
    * ``re`` = mean over j = 1..k-1 of the angle of ``R_gt_j^T R_pred_j`` (degrees), the relative
      rotations of frame j w.r.t. frame i (frame i's own error is 0 by construction and is not
      averaged in).

    Independent of any global similarity transform applied to either trajectory.
    """
    pred, gt = _check_poses(pred_T_world_cam, gt_T_world_cam, snippet)
    if snippet < 2:
        raise ValueError(f"snippet length must be >= 2, got {snippet}")
    starts = np.arange(len(pred) - snippet + 1)
    ate, ate_sfm, re, scales = [], [], [], []
    for i in starts:
        Pp = np.linalg.inv(pred[i]) @ pred[i : i + snippet]
        Pg = np.linalg.inv(gt[i]) @ gt[i : i + snippet]
        p, g = Pp[:, :3, 3], Pg[:, :3, 3]
        denom = float(np.sum(p**2))
        s = float(np.sum(g * p) / denom) if denom > 0 else 1.0
        sq = np.sum((s * p - g) ** 2, axis=1)
        ate.append(np.sqrt(sq.mean()))
        ate_sfm.append(np.sqrt(sq.sum()) / snippet)
        R_err = np.swapaxes(Pg[1:, :3, :3], -1, -2) @ Pp[1:, :3, :3]
        re.append(_rotation_angle_deg(R_err).mean())
        scales.append(s)
    return SnippetErrors(starts, np.asarray(ate), np.asarray(ate_sfm), np.asarray(re), np.asarray(scales))


@dataclass
class ReferenceSnippetErrors:
    """Per-window errors of the reference's pose evaluation (``reference_snippet_errors``).

    start: (S,) index of the window's first motion (= its first frame); n_positions: (S,)
    positions in the window (motions + 1; 5 for full windows, fewer at the tail); ate: (S,)
    ``sqrt(sum |s p - g|^2) / n_positions``, GT units; re: (S,) summed rotation angle over the
    window's positions divided by n_positions, radians; scale: (S,) the least-squares scales.
    """

    start: np.ndarray
    n_positions: np.ndarray
    ate: np.ndarray
    re: np.ndarray
    scale: np.ndarray = field(repr=False)


def _reference_chain(motions: np.ndarray) -> np.ndarray:
    """(k, 4, 4) motions -> (k + 1, 4, 4) running products from the identity, multiplied on the
    right (``P_0 = I, P_j = P_{j-1} @ motions[j-1]``), the reference's ``dump_xyz`` / ``dump_r``."""
    out = np.empty((len(motions) + 1, 4, 4))
    out[0] = np.eye(4)
    for j, m in enumerate(motions):
        out[j + 1] = out[j] @ m
    return out


def reference_snippet_errors(pred_T_next_prev: np.ndarray, gt_T_next_prev: np.ndarray,
                             track_length: int = 5) -> ReferenceSnippetErrors:
    """The snippet ATE / RE loop of the reference's ``evaluate_pose.py`` (what the paper reports).

    pred_T_next_prev, gt_T_next_prev: (N, 4, 4) relative motions, entry i mapping camera-i points
    into camera i+1 (PoseNet's output for the pair source = i+1, target = i; the GT
    ``pose_i @ inv(pose_{i-1})`` of SCARED, the reference's ``gt_poses`` npz), N >= 2. For
    ``i in range(0, N - 1)`` the window is ``motions[i : i + track_length - 1]`` (so the tail
    windows are shorter; the last one has 2 motions and the final motion never starts a window),
    chained from the identity by right multiplication as the reference does (for these motions
    that product is not the windows' camera-to-world poses, whose chain would use the inverses;
    we keep the reference's product because its numbers are the paper's). With positions p_j
    (pred) and g_j (GT), j = 0..k-1 (p_0 = g_0 = 0, so the reference's offset alignment is a
    no-op), the scale ``s = sum g.p / sum |p|^2`` (0 when p is all zero: any s gives the same
    error), ``ate = sqrt(sum_j |s p_j - g_j|^2) / k``; with rotations Rp_j, Rg_j of the same
    products, ``re = sum_j angle(Rp_j @ inv(Rg_j)) / k`` in radians (angle = atan2(|skew|, trace
    - 1) as the reference's ``compute_re``; j = 0 contributes 0). The reference prints the mean
    and ``np.std`` of ``ate`` and ``re`` over the windows.
    """
    pred = np.asarray(pred_T_next_prev, dtype=np.float64)
    gt = np.asarray(gt_T_next_prev, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[1:] != (4, 4) or gt.shape != pred.shape:
        raise ValueError(f"need two (N, 4, 4) motion arrays of equal length, got {pred.shape} and {gt.shape}")
    if track_length < 2:
        raise ValueError(f"track_length must be >= 2, got {track_length}")
    if len(pred) < 2:
        raise ValueError(f"need at least 2 motions (3 poses) for one window, got {len(pred)}")
    starts = np.arange(len(pred) - 1)
    n_pos, ate, re, scales = [], [], [], []
    for i in starts:
        Pp = _reference_chain(pred[i : i + track_length - 1])
        Pg = _reference_chain(gt[i : i + track_length - 1])
        p = Pp[:, :3, 3] + (Pg[0, :3, 3] - Pp[0, :3, 3])  # the reference's offset (zero here)
        g = Pg[:, :3, 3]
        k = len(g)
        denom = float(np.sum(p**2))
        s = float(np.sum(g * p) / denom) if denom > 0 else 0.0
        ate.append(np.sqrt(np.sum((p * s - g) ** 2)) / k)
        R = Pp[:, :3, :3] @ np.linalg.inv(Pg[:, :3, :3])
        sin2 = np.linalg.norm(np.stack([R[:, 0, 1] - R[:, 1, 0], R[:, 1, 2] - R[:, 2, 1],
                                        R[:, 0, 2] - R[:, 2, 0]], axis=1), axis=1)
        cos2 = np.trace(R, axis1=1, axis2=2) - 1.0
        re.append(np.sum(np.arctan2(sin2, cos2)) / k)
        n_pos.append(k)
        scales.append(s)
    return ReferenceSnippetErrors(starts, np.asarray(n_pos), np.asarray(ate), np.asarray(re), np.asarray(scales))


def align_sim3(pred_T_world_cam: np.ndarray, gt_T_world_cam: np.ndarray) -> tuple[np.ndarray, float]:
    """Umeyama Sim(3) alignment of the positions of pred onto gt (both (N, 4, 4), N >= 3).

    Returns ``(aligned (N, 4, 4), s)``: ``aligned = S @ pred`` with S = [sR | t] applied to the
    positions and R to the orientations, i.e. a camera-to-world trajectory in the GT's frame
    and units.
    """
    pred, gt = _check_poses(pred_T_world_cam, gt_T_world_cam, 3)
    s, R, t = umeyama_alignment(pred[:, :3, 3], gt[:, :3, 3])
    out = pred.copy()
    out[:, :3, :3] = R @ pred[:, :3, :3]
    out[:, :3, 3] = (s * (R @ pred[:, :3, 3].T)).T + t
    return out, s


def ate_sim3(pred_T_world_cam: np.ndarray, gt_T_world_cam: np.ndarray) -> float:
    """Full-trajectory ATE: RMSE of the positions after Sim(3) alignment (GT units). (N, 4, 4) each."""
    aligned, _ = align_sim3(pred_T_world_cam, gt_T_world_cam)
    gt = np.asarray(gt_T_world_cam, dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum((aligned[:, :3, 3] - gt[:, :3, 3]) ** 2, axis=1))))


def rpe(pred_T_world_cam: np.ndarray, gt_T_world_cam: np.ndarray, scale: float | None = None) -> dict[str, float]:
    """Frame-to-frame relative pose error.

    Relative motions ``D_i = inv(T_i) @ T_{i+1}`` for both trajectories, the prediction's
    translations multiplied by ``scale`` (default: the Sim(3) scale of ``align_sim3``), error
    ``E_i = inv(D_gt_i) @ D_pred_i``. Returns ``rpe_trans`` = RMSE of |t(E_i)| (GT units) and
    ``rpe_rot`` = RMSE of angle(E_i) (degrees).
    """
    pred, gt = _check_poses(pred_T_world_cam, gt_T_world_cam, 2)
    if scale is None:
        scale = align_sim3(pred, gt)[1] if len(pred) >= 3 else 1.0
    Dp = np.linalg.inv(pred[:-1]) @ pred[1:]
    Dg = np.linalg.inv(gt[:-1]) @ gt[1:]
    Dp[:, :3, 3] *= scale
    E = np.linalg.inv(Dg) @ Dp
    return {"rpe_trans": float(np.sqrt(np.mean(np.sum(E[:, :3, 3] ** 2, axis=1)))),
            "rpe_rot": float(np.sqrt(np.mean(_rotation_angle_deg(E[:, :3, :3]) ** 2)))}


# --------------------------------------------------------------------------- point clouds
def cloud_metrics(pred_points: np.ndarray, gt_points: np.ndarray, tau: float = 1.0) -> dict[str, float]:
    """Nearest-neighbour distances between two clouds (same unit, mm).

    pred_points: (M, 3); gt_points: (K, 3), both non-empty. ``accuracy`` = mean distance of
    each predicted point to its nearest GT point; ``completeness`` = mean GT -> pred distance;
    ``chamfer`` = their mean; ``precision`` / ``recall`` = fraction of pred / GT points within
    ``tau`` of the other cloud; ``fscore`` = their harmonic mean (0 when both are 0).
    """
    from scipy.spatial import cKDTree

    p = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or len(g) == 0:
        raise ValueError(f"cloud_metrics: empty cloud (pred {len(p)}, gt {len(g)} points)")
    d_pg = cKDTree(g).query(p, k=1, workers=-1)[0]
    d_gp = cKDTree(p).query(g, k=1, workers=-1)[0]
    acc, comp = float(d_pg.mean()), float(d_gp.mean())
    prec, rec = float(np.mean(d_pg < tau)), float(np.mean(d_gp < tau))
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {"accuracy": acc, "completeness": comp, "chamfer": 0.5 * (acc + comp),
            "fscore": float(f), "precision": prec, "recall": rec}


def subsample_frame(frame: DepthFrame, gt: np.ndarray, K: np.ndarray, stride: int) -> tuple[DepthFrame, np.ndarray, np.ndarray]:
    """Every ``stride``-th pixel in both directions (starting at pixel 0) of a prepared frame and
    its GT, with the matching intrinsics (pixel u' = u / stride: fx, fy, cx, cy divided by
    stride, exact for this slicing). Returns ``(frame, gt, K)``; counts are of the kept pixels."""
    if stride == 1:
        return frame, np.asarray(gt), np.asarray(K, dtype=np.float64)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    sl = (slice(None, None, stride), slice(None, None, stride))
    mask, gt_valid = frame.mask[sl], frame.gt_valid[sl]
    sub = DepthFrame(pred=frame.pred[sl], mask=mask, gt_valid=gt_valid, scale=frame.scale,
                     n_gt_valid=int(gt_valid.sum()), n_nonfinite_input=frame.n_nonfinite_input,
                     n_excluded=int(gt_valid.sum() - mask.sum()), problem=frame.problem)
    if sub.problem is None and not mask.any():
        sub.problem = f"no evaluable pixel left at stride {stride}"
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[:2] /= stride
    return sub, np.asarray(gt)[sl], K2


def pointcloud_frame_metrics(frame: DepthFrame, gt: np.ndarray, K: np.ndarray, tau: float = 1.0) -> dict[str, float]:
    """Table 9's per-frame point-cloud metrics (``POINTCLOUD_METRICS`` keys), mm.

    frame: a prepared prediction (``prepare_depth_frame``: resized, median-scaled, clamped);
    gt: (H, W) mm; K: (3, 3) at the GT resolution. Both clouds come from
    ``recon.geometry.backproject_np``: the predicted cloud from the evaluated pixels
    (``frame.mask``), the GT cloud from all GT-valid pixels. ``accuracy``, ``completeness``,
    ``chamfer``, ``fscore`` are ``cloud_metrics``; ``sq_rel`` and ``rmse_log`` are Table 2's
    formulas applied to per-point ranges (distance from the camera centre, |p|) of the
    pixel-matched points: ``sq_rel = mean((r* - r)^2 / r*)``, ``rmse_log = sqrt(mean((log r* -
    log r)^2))``. (Pred and GT points of a pixel lie on one ray, so rmse_log equals the depth
    rmse_log, and sq_rel is the depth sq_rel weighted by each ray's length per unit depth.)
    """

    if frame.problem:
        raise ValueError(f"pointcloud_frame_metrics: {frame.problem}")
    gt = np.asarray(gt, dtype=np.float64)
    P = backproject_np(frame.pred, K)[frame.mask]
    G_all = backproject_np(np.where(frame.gt_valid, gt, 0.0), K)
    G = G_all[frame.gt_valid]
    out = cloud_metrics(P, G, tau)
    r_pred = np.linalg.norm(P, axis=1)
    r_gt = np.linalg.norm(G_all[frame.mask], axis=1)
    return {
        "accuracy": out["accuracy"],
        "sq_rel": float(np.mean((r_gt - r_pred) ** 2 / r_gt)),
        "rmse_log": float(np.sqrt(np.mean((np.log(r_gt) - np.log(r_pred)) ** 2))),
        "completeness": out["completeness"],
        "chamfer": out["chamfer"],
        "fscore": out["fscore"],
    }


def _as_trimesh(mesh):
    import trimesh


    if isinstance(mesh, trimesh.Trimesh):
        return mesh
    try:
        loaded = trimesh.load(str(mesh), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on bad files
        raise ReconError(f"{mesh}: cannot read mesh ({exc}); pass a valid .ply/.obj file") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ReconError(f"{mesh}: mesh has no triangles; pass a surface mesh, not a point cloud")
    return loaded


def sample_mesh(mesh, n_samples: int = 200000, seed: int = 0) -> np.ndarray:
    """Area-uniform surface samples (n_samples, 3) of a trimesh (or mesh file), fixed seed."""
    import trimesh

    m = _as_trimesh(mesh)
    points, _ = trimesh.sample.sample_surface(m, int(n_samples), seed=seed)
    return np.asarray(points, dtype=np.float64)
