"""Tracking: refine each frame's pose, starting from PoseNet's motion, against the last keyframe
(``photo``, direct photometric alignment: the default of ``recon run``, the best measured in
``benchmarks/tracking.py``) or against the TSDF fused so far (``icp``, ``icp-prior``).

The stream of ``recon run`` gives poses chained from PoseNet's relative motions, so their errors
accumulate. ``ModelTracker`` takes, for frame i,

    T_pred = T_refined(i-1) @ inv(T_raw(i-1)) @ T_raw(i)      (PoseNet's motion as the initial guess)

or, for ``photo`` with ``init`` "motion" (the default), the last tracked motion repeated,
T_refined(i-1) @ inv(T_refined(i-2)) @ T_refined(i-1), with PoseNet asked on demand (frame 1, and
a fallback's motion) instead of on every pair;

and, for ``photo``, aligns the frame's image to the reference keyframe's textured points with
their depth (``photometric_align``); for ``icp`` (KinectFusion-style) it ray-casts the model at
``T_pred`` (vertex and normal maps) and aligns the frame's depth to it by projective
point-to-plane ICP (Gauss-Newton, Huber weights); ``icp-prior`` adds a Gaussian prior on the
correction (PoseNet's motion is trusted to ``--track-prior-*``), because network depth (~6 %
error) biases the geometric term. When the alignment is poor (too few inliers / points in view,
large residual, a correction too large to be plausible, or a singular system) the frame keeps
``T_pred`` and the fallback is counted.

Units (ICP). Open3D's ``VoxelBlockGrid.ray_cast`` finds no surface at millimetre scale (a 0.9 mm voxel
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

from recon.geometry import backproject_np, invert_transform_np, rotation_angle_np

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


def _rigid(T: np.ndarray) -> np.ndarray:
    """(4, 4) with its rotation block projected onto SO(3) (SVD): composed small-step rotations
    drift off orthonormality, and ``invert_transform_np`` (R^T) would then amplify it."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = np.array(T, np.float64)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return out


def _se3(xi: np.ndarray) -> np.ndarray:
    """Twist (6,) = (rotation vector, translation) -> (4, 4) (rotation exact, translation first order)."""
    T = np.eye(4)
    w = np.asarray(xi[:3], np.float64)
    angle = float(np.linalg.norm(w))
    if angle > 1e-15:  # Rodrigues in numpy: the torch round trip cost ~0.2 ms a step
        k = w / angle
        Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        T[:3, :3] += np.sin(angle) * Kx + (1.0 - np.cos(angle)) * (Kx @ Kx)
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


# -- photometric (direct) alignment -------------------------------------------------------------
LUMA = np.array([0.299, 0.587, 0.114], np.float32)


# Direct alignment compares log-grey images high-passed by this Gaussian (pixels of each level): the light
# moves with an endoscope, so shading (inverse-square falloff, vignetting fixed in the image, incidence) changes
# smoothly between frames while the texture does not; raw grey levels biased the pose (0.37 mm against
# 0.02-0.05 mm with this filter on one-frame pairs with GT depth, tuning seeds 311-312; sigma 1-3 alike).
PHOTO_HIGHPASS_SIGMA = 2.0
PHOTO_CONTRAST_SIGMA = 0.5  # prior 1-sigma of the depth-contrast correction c (``photometric_align``)
PHOTO_CONTRAST_PRIOR = 10.0  # ... worth this many points' residuals (it only decides c when nothing else does)
PHOTO_LOG_EPS = 0.02  # grey-level floor of the log (dark pixels would amplify noise)


def gray_pyramid(image: np.ndarray, levels: int, min_level: int = 0) -> list[np.ndarray | None]:
    """image (H, W, 3) RGB [0, 1] -> ``levels`` (H_l, W_l) float32 images, full size first, each next
    one half the size (Gaussian ``pyrDown`` of the luma), each then log(grey + eps) minus its Gaussian
    blur (``PHOTO_HIGHPASS_SIGMA``): texture kept, smooth shading changes removed. Levels below
    ``min_level`` are not filtered (None: the alignment does not use them)."""
    import cv2

    g = np.ascontiguousarray(np.asarray(image, np.float32) @ LUMA)
    pyr = [g]
    for _ in range(levels - 1):
        pyr.append(cv2.pyrDown(pyr[-1]))
    out: list[np.ndarray | None] = [None] * min(min_level, levels)
    for g in pyr[len(out):]:
        L = np.log(g + np.float32(PHOTO_LOG_EPS))
        out.append(L - cv2.GaussianBlur(L, (0, 0), PHOTO_HIGHPASS_SIGMA, borderType=cv2.BORDER_REPLICATE))
    return out


def mask_pyramid(mask: np.ndarray | None, shapes: list) -> list[np.ndarray | None] | None:
    """(H, W) bool field of view (True = valid; None: all valid) -> one (H_l, W_l) bool map per
    pyramid level of ``shapes`` ((H_l, W_l) of ``gray_pyramid``'s levels; None for a level it skips): the pixels whose whole footprint
    is valid, less one pixel (the bilinear lookup and the central gradients reach a neighbour)."""
    import cv2

    if mask is None:
        return None
    out = []
    for shape in shapes:
        if shape is None:
            out.append(None)
            continue
        h, w = shape
        m = cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.999
        out.append(cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool))
    return out


def _gradients(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central differences (per pixel) of (H, W) float32: (d/du, d/dv)."""
    import cv2

    return (cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=1, scale=0.5),
            cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=1, scale=0.5))


def _level_K(K: np.ndarray, level: int) -> np.ndarray:
    """Intrinsics (3, 3) of pyramid level ``level`` (pixel centres: u_l = (u + 0.5) / 2^l - 0.5)."""
    s = 0.5 ** level
    Kl = np.array(K, np.float64)
    Kl[:2, :2] *= s
    Kl[:2, 2] = (Kl[:2, 2] + 0.5) * s - 0.5
    return Kl


@dataclass
class PhotoReference:
    """A reference (key) frame for direct alignment. Per pyramid level (full size first): points
    (M, 3) in its camera frame (the units of the depth it was built from) and their grey values (M,)."""

    points: list[np.ndarray]
    values: list[np.ndarray]


def photo_reference(image: np.ndarray, depth: np.ndarray, K: np.ndarray, levels: int, max_points: int,
                    min_level: int = 0, pyramid: list | None = None) -> PhotoReference:
    """Select textured pixels of a frame with depth for ``photometric_align``.

    image: (H, W, 3) RGB [0, 1]; depth: (H, W) (0 / non-finite = unknown); K: (3, 3). On each level
    >= ``min_level``, pixels with valid depth whose gradient magnitude is above the level's median,
    away from the border and from saturated (specular) pixels, at most ``max_points`` spread evenly.
    pyramid: ``gray_pyramid(image, levels, min_level)`` when already computed."""
    import cv2

    pyr = gray_pyramid(image, levels, min_level) if pyramid is None else pyramid
    d0 = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    pts, vals = [], []
    for lvl, g in enumerate(pyr):
        if lvl < min_level:
            pts.append(np.zeros((0, 3)))
            vals.append(np.zeros(0, np.float32))
            continue
        h, w = g.shape
        # depth at the level: nearest, and unknown where any full-size pixel of the cell is unknown
        d = cv2.resize(d0, (w, h), interpolation=cv2.INTER_NEAREST)
        known = cv2.resize((d0 > 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.999
        gu, gv = _gradients(g)
        mag = np.hypot(gu, gv)
        ok = known & (d > 0)
        ok[:2], ok[-2:], ok[:, :2], ok[:, -2:] = False, False, False, False
        if not ok.any():
            pts.append(np.zeros((0, 3)))
            vals.append(np.zeros(0, np.float32))
            continue
        ok &= mag >= np.median(mag[ok])
        v, u = np.nonzero(ok)
        if len(u) > max_points:
            keep = np.linspace(0, len(u) - 1, max_points).astype(np.int64)
            v, u = v[keep], u[keep]
        Kl = _level_K(K, lvl)
        z = d[v, u].astype(np.float64)
        pts.append(np.stack([(u - Kl[0, 2]) / Kl[0, 0] * z, (v - Kl[1, 2]) / Kl[1, 1] * z, z], axis=1))
        vals.append(g[v, u])
    return PhotoReference(pts, vals)


@dataclass
class PhotoResult:
    """T: (4, 4) reference camera -> current camera; fitness: fraction of the finest level's points
    that land in the current image; residual: robust RMS grey-level residual there ([0, 1] units);
    residual_init: the same at ``T_init`` (no brightness correction); brightness: (gain, offset) of
    the reference's grey values; singular: an ill-conditioned system."""

    T: np.ndarray
    fitness: float
    residual: float
    residual_init: float
    brightness: tuple[float, float]
    singular: bool = False
    contrast: float | None = None


def _warp(points: np.ndarray, T: np.ndarray, Kl: np.ndarray, w: int, h: int):
    q = points @ T[:3, :3].T + T[:3, 3]
    z = q[:, 2]
    ok = z > 1e-9
    zs = np.where(ok, z, 1.0)
    u = q[:, 0] / zs * Kl[0, 0] + Kl[0, 2]
    v = q[:, 1] / zs * Kl[1, 1] + Kl[1, 2]
    ok &= (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2)
    return q, u, v, ok


def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.remap(img, u.astype(np.float32)[None], v.astype(np.float32)[None], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)[0]


def _contrast_points(P: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Points P (M, 3) (median depth ~1) with their inverse depth rho = 1 / z stretched about 1 by
    (1 + c): rho' = 1 + (1 + c) (rho - 1), along their rays. Returns (points (M, 3), d points / d c)."""
    rho = 1.0 / P[:, 2]
    rho_c = np.maximum(1.0 + (1.0 + c) * (rho - 1.0), 0.05)
    pts = P * (rho / rho_c)[:, None]
    return pts, -P * (rho * (rho - 1.0) / rho_c ** 2)[:, None]


def _robust_rms(r: np.ndarray) -> float:
    """RMS of residuals clipped at 3 robust sigmas (MAD)."""
    clip = 3 * 1.4826 * np.median(np.abs(r)) + 1e-12
    return float(np.sqrt(np.mean(np.minimum(r ** 2, clip ** 2))))


def _photo_scores(P: np.ndarray, values: np.ndarray, g: np.ndarray, Kl: np.ndarray, T: np.ndarray, T0: np.ndarray,
                  x_extra: np.ndarray, contrast: float | None) -> tuple[float, float, float]:
    """The alignment's diagnostics on one pyramid level: (fitness = fraction of the reference points
    landing in the image, robust RMS residual at the result with its brightness (and contrast)
    correction, the same at the initial pose without them). P: (M, 3) reference points in units of
    the median depth; values: (M,) their grey values; g: (h, w) the current frame's level; Kl: (3, 3);
    T, T0: (4, 4) result / initial pose (same units); x_extra: (a, b[, c])."""
    h, w = g.shape
    Iref = values.astype(np.float64)
    Pc = _contrast_points(P, x_extra[2])[0] if contrast is not None else P
    P0 = _contrast_points(P, contrast)[0] if contrast is not None else P
    _, u, v, ok = _warp(Pc, T, Kl, w, h)
    _, u0, v0, ok0 = _warp(P0, T0, Kl, w, h)
    fitness = float(ok.mean()) if len(ok) else 0.0
    res = _robust_rms(_sample(g, u[ok], v[ok]) - ((1.0 + x_extra[0]) * Iref[ok] + x_extra[1])) if ok.any() else np.inf
    res0 = _robust_rms(_sample(g, u0[ok0], v0[ok0]) - Iref[ok0]) if ok0.any() else np.inf
    return fitness, res, res0


def _median(a: np.ndarray) -> float:
    """``np.median`` of a 1-D array (the same value), without its overhead (~4x faster at ~1,500 values)."""
    n = a.size
    k = n // 2
    if n % 2:
        return np.partition(a, k)[k]
    p = np.partition(a, (k - 1, k))
    return (p[k - 1] + p[k]) / 2


def _photo_jacobian(q: np.ndarray, Gu: np.ndarray, Gv: np.ndarray, Iref: np.ndarray, n_par: int) -> np.ndarray:
    """(M, n_par) Jacobian of the residual I_cur(pi(q)) - ((1 + a) I_ref + b) with respect to a
    left se(3) increment (rotation, translation), a and b (column 8, the contrast, is left for the
    caller). q: (M, 3) points in the current camera; Gu, Gv: (M,) image gradients times fx, fy."""
    iz = 1.0 / q[:, 2]
    J = np.empty((len(q), n_par))
    # d I / d q: (gu fx / z, gv fy / z, -(gu fx x + gv fy y) / z^2)
    g0, g1, g2 = Gu * iz, Gv * iz, -(Gu * q[:, 0] + Gv * q[:, 1]) * iz * iz
    J[:, 0] = q[:, 1] * g2 - q[:, 2] * g1  # q x dI/dq: the rotation part
    J[:, 1] = q[:, 2] * g0 - q[:, 0] * g2
    J[:, 2] = q[:, 0] * g1 - q[:, 1] * g0
    J[:, 3], J[:, 4], J[:, 5] = g0, g1, g2
    J[:, 6] = -Iref
    J[:, 7] = -1.0
    return J


def photometric_align(ref: PhotoReference, image: np.ndarray, K: np.ndarray, T_init: np.ndarray | None = None,
                      iterations: int = 8, min_level: int = 0, contrast: float | None = None,
                      pyramid: list | None = None, valid: list[np.ndarray] | None = None) -> PhotoResult:
    """Direct alignment of a frame to a reference: Gauss-Newton on SE(3) and an affine brightness
    (gain, offset) of the reference's grey values, coarse to fine, Huber weights (threshold from the
    residuals' MAD, so it adapts to noise and lighting).

    ref: ``photo_reference`` of the reference frame; image: (H, W, 3) RGB [0, 1] of the current frame
    (same size and K (3, 3) as the reference); T_init: (4, 4) initial reference -> current camera.
    contrast: None, or the initial c of a correction of the reference's depth estimated with the
    pose: inverse depth stretched about its median by (1 + c) (a monocular network's depth range is
    often compressed or stretched; its median is fixed by the scale).
    Residual per point: I_cur(pi(T p)) - ((1 + a) I_ref + b); pyramid: the image's ``gray_pyramid``
    when already computed; valid: ``mask_pyramid`` of the current frame's field of view (points
    landing outside it are not used), None: every pixel valid. Returns ``PhotoResult``."""
    levels = len(ref.points)
    pyr = gray_pyramid(image, levels, min_level) if pyramid is None else pyramid
    T = np.eye(4) if T_init is None else np.array(T_init, np.float64)
    if not any(len(p) for p in ref.points[min_level:]):
        return PhotoResult(T, 0.0, float("inf"), float("inf"), (0.0, 0.0), True)
    # work in units of the reference's median depth so that rotation and translation steps are alike
    s = float(np.median(np.concatenate([p[:, 2] for p in ref.points if len(p)])))
    T[:3, 3] /= s
    T0 = T.copy()
    n_par = 8 if contrast is None else 9
    x_extra = np.zeros(n_par - 6)  # (a, b[, c])
    if contrast is not None:
        x_extra[2] = contrast
    singular = False
    for lvl in range(levels - 1, min_level - 1, -1):
        if len(ref.points[lvl]) < 10:
            continue
        P = ref.points[lvl] / s
        g = pyr[lvl]
        h, w = g.shape
        # grey level and its gradients as one 3-channel image: one bilinear lookup per iteration
        # (per channel the same values as three single-channel lookups)
        stack = np.dstack([g, *_gradients(g)])
        Kl = _level_K(K, lvl)
        Iref = ref.values[lvl].astype(np.float64)
        for _ in range(iterations):
            Pc, dPc = _contrast_points(P, x_extra[2]) if contrast is not None else (P, None)
            q, u, v, ok = _warp(Pc, T, Kl, w, h)
            if valid is not None:  # inside the field of view (``_warp`` keeps u, v inside the image)
                ok[ok] = valid[lvl][np.rint(v[ok]).astype(np.int64), np.rint(u[ok]).astype(np.int64)]
            if ok.sum() < 10:
                singular = True
                break
            qi, ui, vi, Ir = q[ok], u[ok], v[ok], Iref[ok]
            looked_up = _sample(stack, ui, vi).astype(np.float64)
            r = looked_up[:, 0] - ((1.0 + x_extra[0]) * Ir + x_extra[1])
            sigma = 1.4826 * _median(np.abs(r - _median(r))) + 1e-4
            wgt = np.minimum(1.0, 1.345 * sigma / np.maximum(np.abs(r), 1e-12))
            J = _photo_jacobian(qi, looked_up[:, 1] * Kl[0, 0], looked_up[:, 2] * Kl[1, 1], Ir, n_par)
            if contrast is not None:
                gq = J[:, 3:6]
                J[:, 8] = np.einsum("ij,ij->i", gq, dPc[ok] @ T[:3, :3].T)
            A = J.T @ (J * wgt[:, None])
            b = -J.T @ (wgt * r)
            A[np.diag_indices(n_par)] *= 1.0 + 1e-6  # Levenberg damping against near-singular directions
            if contrast is not None:
                # c is unobservable without translation (depth moves points along their rays): a weak prior
                # (sigma PHOTO_CONTRAST_SIGMA, worth PHOTO_CONTRAST_PRIOR points) towards its initial value
                lam = PHOTO_CONTRAST_PRIOR * sigma ** 2 / PHOTO_CONTRAST_SIGMA ** 2
                A[8, 8] += lam
                b[8] -= lam * (x_extra[2] - contrast)
            ev = np.linalg.eigvalsh(A)
            if ev[0] <= 1e-12 * max(ev[-1], 1e-30):
                singular = True
                break
            dx = np.linalg.solve(A, b)
            T = _se3(dx[:6]) @ T
            x_extra += dx[6:]
            if contrast is not None:
                x_extra[2] = float(np.clip(x_extra[2], -0.8, 4.0))
            if np.linalg.norm(dx[:3]) < 1e-5 and np.linalg.norm(dx[3:6]) < 1e-5:
                break
    fitness, res, res0 = _photo_scores(ref.points[min_level] / s, ref.values[min_level], pyr[min_level],
                                       _level_K(K, min_level), T, T0, x_extra, contrast)
    T = _rigid(T)
    T[:3, 3] *= s
    return PhotoResult(T, fitness, res, res0, (float(x_extra[0]), float(x_extra[1])), singular,
                       None if contrast is None else float(x_extra[2]))


def max_correction(cfg) -> float:
    """The largest plausible correction of PoseNet's motion, as a fraction of the median depth:
    ``--track-max-correction``, else 0.05 for ICP and 0.2 for photo (PoseNet's per-frame error alone
    reached 5 % of the median depth on colon sequences, where 0.05 rejected correct alignments)."""
    if cfg.max_correction is not None:
        return float(cfg.max_correction)
    return 0.2 if cfg.method == "photo" else 0.05


def validate(cfg) -> None:
    """One-line ``ReconError`` for tracking settings no data could make valid."""
    from recon.errors import ReconError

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
                from recon.fov import fill_outside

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
        T = _rigid(self.ref_T @ invert_transform_np(res.T))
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

    def summary(self) -> dict:
        """Aggregates and compact per-frame arrays (residual in the run's units)."""
        st = np.asarray(self.log.status, np.int64)
        fit = np.asarray(self.log.fitness, np.float64)
        tracked = st == 0
        skipped = np.isin(st, SKIPS)
        counts = {name: int(np.sum(st == k)) for k, name in enumerate(STATUS) if np.any(st == k)}
        res = np.asarray(self.log.residual, np.float64)
        return {
            "method": self.cfg.method, "init": self.cfg.init if self.photo else "posenet",
            "posenet_pairs": self.posenet_pairs if self.posenet is not None else None,
            "frames": int(len(st)), "tracked": int(tracked.sum()),
            "fallbacks": int((~tracked & ~skipped).sum()), "skipped": int(skipped.sum()), "status_counts": counts,
            "fitness_median": float(np.median(fit[tracked])) if tracked.any() else None,
            "residual_median": float(np.median(res[tracked])) if tracked.any() else None,
            "prior_sigma": ({"rotation_deg": self.cfg.prior_rotation,
                             "translation_of_median_depth": self.cfg.prior_translation}
                            if self.cfg.method == "icp-prior" else None),
            "thresholds": {"min_fitness": self.cfg.min_fitness, "max_residual_voxels": self.cfg.max_residual,
                           "max_distance_voxels": self.cfg.max_distance,
                           "max_correction_of_median_depth": max_correction(self.cfg),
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
