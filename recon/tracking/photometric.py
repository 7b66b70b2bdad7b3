"""Direct photometric alignment of a frame to a keyframe's textured points with their depth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.tracking.se3 import nearest_rigid, twist_to_matrix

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
            T = twist_to_matrix(dx[:6]) @ T
            x_extra += dx[6:]
            if contrast is not None:
                x_extra[2] = float(np.clip(x_extra[2], -0.8, 4.0))
            if np.linalg.norm(dx[:3]) < 1e-5 and np.linalg.norm(dx[3:6]) < 1e-5:
                break
    fitness, res, res0 = _photo_scores(ref.points[min_level] / s, ref.values[min_level], pyr[min_level],
                                       _level_K(K, min_level), T, T0, x_extra, contrast)
    T = nearest_rigid(T)
    T[:3, 3] *= s
    return PhotoResult(T, fitness, res, res0, (float(x_extra[0]), float(x_extra[1])), singular,
                       None if contrast is None else float(x_extra[2]))
