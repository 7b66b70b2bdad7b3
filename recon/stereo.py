"""Metric scale without ground truth: depth from a calibrated stereo pair (OpenCV SGBM).

A monocular network predicts depth up to scale. Where a sequence also holds the right view of a
calibrated stereo endoscope (SCARED's stacked ``rgb.mp4`` / ``image_03``, ``recon synth --layout
scared-download``), a few stereo-matched frames give the metric factor: per frame the median of
``stereo / network`` over the pixels both know, then the median over frames.

Conventions (OpenCV, as ``stereoCalibrate`` and SCARED's ``endoscope_calibration.yaml``):
``X_right = R @ X_left + T`` (T in mm); images are raw (distorted) RGB float32 in [0, 1];
``stereo_depth`` returns depth in the **left camera's undistorted pinhole frame**, i.e. the frame
of left images undistorted with ``rig.K_left`` kept as their camera matrix (or any other pinhole
``K_out`` / size the caller asks for). 0 marks unknown depth.

How: ``cv2.stereoRectify`` + ``initUndistortRectifyMap``, ``StereoSGBM`` on the rectified pair
(disparity range from a plausible depth range, sub-pixel, uniqueness and left-right consistency
checks, speckle filter, specular highlights masked), ``Z_rect = f * B / d``. The rectified left
camera is the left camera rotated by ``R1`` about its own centre, so going back to the left
camera is a homography with no parallax: every output pixel looks up the disparity where its ray
lands in the rectified image (``K_rect @ R1 @ K_out^-1``) and converts the rectified depth along
that ray (``Z_left = Z_rect / (R1 @ ray)_z``). That inverse lookup leaves no splatting holes and
needs no z-buffer (no two rays of a rotation meet).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable
from typing import Sequence as Seq

import numpy as np

from recon.data.images import resize_image
from recon.data.rig import StereoRig, checked_matrix
from recon.errors import ReconError
from recon.metrics import resize_to

MIN_DEPTH_MM, MAX_DEPTH_MM = 20.0, 300.0  # plausible endoscopic working range -> disparity search range
SPECULAR_LEVEL = 250  # 8-bit grey level from which a pixel is treated as a specular highlight
MIN_VALID_FRACTION = 0.02  # a frame needs this share of jointly valid pixels to give a factor
MIN_VALID_PIXELS = 100


# --------------------------------------------------------------------------- rectification
@dataclass(frozen=True, eq=False)
class Rectification:
    """What ``stereo_depth`` needs of a rig, computed once (``rectify(rig)``) and reusable.

    maps_left / maps_right: float32 (map_x, map_y) raw image -> rectified image (rig size).
    R1: (3, 3) rectified-left-from-left rotation; K_rect: (3, 3) rectified pinhole matrix;
    f_B: focal length (px) x baseline (mm), so ``Z_rect = f_B / disparity``; vertical / flip:
    how the rectified pair is turned (transpose, mirror) so the second view lies to the right,
    as SGBM expects; min_disparity / num_disparities: the SGBM search range (px).
    """

    rig: StereoRig
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]
    R1: np.ndarray
    K_rect: np.ndarray
    f_B: float
    vertical: bool
    flip: bool
    min_disparity: int
    num_disparities: int


def rectify(rig: StereoRig, min_depth_mm: float = MIN_DEPTH_MM, max_depth_mm: float = MAX_DEPTH_MM) -> Rectification:
    """Rectification maps and disparity search range of ``rig`` for depths in [min, max] mm."""
    import cv2

    if not 0 < min_depth_mm < max_depth_mm:
        raise ReconError(f"stereo depth range {min_depth_mm}-{max_depth_mm} mm: need 0 < min < max")
    size = rig.size
    # alpha 0: rectified images hold only valid pixels (no black borders for SGBM to match)
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(rig.K_left, rig.D_left, rig.K_right, rig.D_right, size, rig.R,
                                                rig.T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    maps_left = cv2.initUndistortRectifyMap(rig.K_left, rig.D_left, R1, P1, size, cv2.CV_32FC1)
    maps_right = cv2.initUndistortRectifyMap(rig.K_right, rig.D_right, R2, P2, size, cv2.CV_32FC1)
    vertical = abs(P2[1, 3]) > abs(P2[0, 3])
    axis = 1 if vertical else 0
    f = float(P1[axis, axis])
    # P2[axis, 3] = f * t: the rectified right camera sits at -t along the axis; SGBM wants it at +x
    t = float(P2[axis, 3]) / f
    f_B = f * abs(t)
    d_lo, d_hi = f_B / max_depth_mm, f_B / min_depth_mm
    min_disp = max(0, int(np.floor(d_lo)))
    num_disp = 16 * int(np.ceil((np.ceil(d_hi) - min_disp + 1) / 16))
    return Rectification(rig, maps_left, maps_right, R1, P1[:3, :3].copy(), f_B, vertical, t > 0, min_disp,
                         num_disp)


def _to_canonical(img: np.ndarray, rect: Rectification) -> np.ndarray:
    """Rectified image -> the orientation SGBM expects (second view to the right, along x)."""
    if rect.vertical:
        img = img.swapaxes(0, 1)
    return np.ascontiguousarray(img[:, ::-1] if rect.flip else img)


def _from_canonical(img: np.ndarray, rect: Rectification) -> np.ndarray:
    if rect.flip:
        img = img[:, ::-1]
    return np.ascontiguousarray(img.swapaxes(0, 1) if rect.vertical else img)


def _grey_u8(image: np.ndarray, name: str, size: tuple[int, int]) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ReconError(f"stereo {name} image: expected (H, W, 3) RGB, got shape {img.shape}")
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise ReconError(f"stereo {name} image is {img.shape[1]}x{img.shape[0]} but the rig is for "
                         f"{size[0]}x{size[1]}; pass images at the rig's size or use rig.scaled(W, H)")
    if not np.isfinite(img).all():
        raise ReconError(f"stereo {name} image has NaN/inf pixels; pass RGB float32 in [0, 1]")
    u8 = np.clip(np.rint(img.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(u8, cv2.COLOR_RGB2GRAY)


def _matcher(rect: Rectification, width: int):
    import cv2

    block = 5 if width <= 800 else 7
    return cv2.StereoSGBM_create(
        minDisparity=rect.min_disparity, numDisparities=rect.num_disparities, blockSize=block,
        P1=8 * block * block, P2=32 * block * block,  # smoothness penalties (grey images)
        disp12MaxDiff=1,  # left-right consistency check, in pixels
        uniquenessRatio=10,  # best cost must beat the second best by 10 %
        speckleWindowSize=max(50, width * width // 1000), speckleRange=2,  # drop small isolated blobs
        preFilterCap=31, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def rectified_disparity(left_rgb: np.ndarray, right_rgb: np.ndarray, rect: Rectification) -> np.ndarray:
    """Disparity (px, float32) on the rectified left image (rig size), 0 where unknown.

    Pixels outside the search range, failing SGBM's checks, or specular (grey >= SPECULAR_LEVEL
    in either view, dilated by 2 px: highlights move with the viewpoint, so they match wrongly)
    are 0.
    """
    import cv2

    size = rect.rig.size
    grey = [_grey_u8(img, name, size) for img, name in ((left_rgb, "left"), (right_rgb, "right"))]
    rl = cv2.remap(grey[0], *rect.maps_left, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    rr = cv2.remap(grey[1], *rect.maps_right, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    cl, cr = _to_canonical(rl, rect), _to_canonical(rr, rect)
    matcher = _matcher(rect, cl.shape[1])
    # SGBM's sub-pixel fit pulls disparities toward integers ("pixel locking", up to ~0.25 px: 2 %
    # at 12 px). The bias is periodic in the disparity's fraction, so two runs with the right view
    # moved by +-0.25 px (half a period apart, equally interpolated) cancel it in their mean.
    # SGBM leaves the leftmost minDisparity + numDisparities columns unmatched; padding both views
    # by that much lets the left-edge pixels whose match lies inside the right view be matched
    # (matches into the padding are removed below, with xr < 0).
    pad = rect.min_disparity + rect.num_disparities
    padded = lambda img: cv2.copyMakeBorder(img, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)  # noqa: E731
    runs = []
    for shift in (0.25, -0.25):
        moved = cv2.warpAffine(cr, np.float32([[1, 0, -shift], [0, 1, 0]]), (cr.shape[1], cr.shape[0]),
                               flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)  # moved(x) = cr(x + shift)
        raw = matcher.compute(padded(cl), padded(moved))[:, pad:]
        d = raw.astype(np.float32) / 16.0 - shift  # SGBM's fixed point: 4 fractional bits
        d[raw < 16 * rect.min_disparity] = np.nan  # SGBM marks failures below minDisparity
        runs.append(d)
    with np.errstate(invalid="ignore"):
        disp = np.where(np.abs(runs[0] - runs[1]) <= 1.0, 0.5 * (runs[0] + runs[1]), 0.0).astype(np.float32)
    d_lo, d_hi = rect.f_B / MAX_DEPTH_MM, rect.f_B / MIN_DEPTH_MM
    disp[(disp < max(d_lo, rect.min_disparity)) | (disp > d_hi)] = 0.0
    kernel = np.ones((5, 5), np.uint8)
    spec_l = cv2.dilate((cl >= SPECULAR_LEVEL).astype(np.uint8), kernel) > 0
    spec_r = cv2.dilate((cr >= SPECULAR_LEVEL).astype(np.uint8), kernel) > 0
    ys, xs = np.nonzero(disp > 0)
    xr = np.rint(xs - disp[ys, xs]).astype(np.int64)  # the matched pixel in the right view
    bad = spec_l[ys, xs] | (xr < 0) | spec_r[ys, np.clip(xr, 0, cl.shape[1] - 1)]
    disp[ys[bad], xs[bad]] = 0.0
    return _from_canonical(disp, rect)


def stereo_depth(left_rgb: np.ndarray, right_rgb: np.ndarray, rig: StereoRig, *,
                 K_out: np.ndarray | None = None, out_size: tuple[int, int] | None = None,
                 rectification: Rectification | None = None) -> np.ndarray:
    """Depth of the left view from a raw stereo pair.

    left_rgb, right_rgb: (H, W, 3) float32 RGB in [0, 1] at the rig's size, raw (distorted).
    Returns (H', W') float32 mm, 0 = unknown, in the left camera's undistorted pinhole frame with
    matrix ``K_out`` at ``out_size = (W', H')`` (default ``rig.K_left`` at the rig's size), so it
    compares pixel-wise with network depth on undistorted left frames. ``rectification``: a
    ``rectify(rig)`` result to reuse across frames.
    """
    import cv2

    rect = rectification if rectification is not None else rectify(rig)
    if rect.rig is not rig:
        raise ReconError("stereo_depth: the rectification was computed for another rig; pass rectify(rig)")
    K_out = rig.K_left if K_out is None else checked_matrix(K_out, (3, 3), "K_out", "stereo_depth")
    w, h = rig.size if out_size is None else (int(out_size[0]), int(out_size[1]))
    disp = rectified_disparity(left_rgb, right_rgb, rect)
    # every output pixel's ray (z = 1 in the left camera) in the rectified frame, and where it lands there
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ (rect.R1 @ np.linalg.inv(K_out)).T
    q = rays @ rect.K_rect.T
    with np.errstate(divide="ignore", invalid="ignore"):
        map_x, map_y = (q[..., 0] / q[..., 2]).astype(np.float32), (q[..., 1] / q[..., 2]).astype(np.float32)
    known = (disp > 0).astype(np.float32)
    d = cv2.remap(disp, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    # bilinear disparity only where all four neighbours are known (no mixing with unknown = 0)
    full = cv2.remap(known, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) > 0.999
    ok = full & (d > 0) & (rays[..., 2] > 0)
    depth = np.zeros((h, w), np.float32)
    # Z_rect = f B / d at the ray's rectified point; the same point's left-camera z is Z_rect / (R1 ray)_z
    depth[ok] = (rect.f_B / d[ok] / rays[..., 2][ok]).astype(np.float32)
    return depth


# --------------------------------------------------------------------------- the scale factor
@dataclass(frozen=True)
class StereoScale:
    """A global metric factor (mm per network unit) from stereo frames.

    factor: median of the per-frame factors; per_frame: each used frame's median of
    stereo / network over jointly valid pixels; frames: the frames used (sequence indices, or
    positions in the input); spread: median absolute deviation of the per-frame factors over
    their median (0 = all frames agree); valid_fraction: mean share of jointly valid pixels over
    the frames used; skipped: frames with too few valid pixels.
    """

    factor: float
    per_frame: tuple[float, ...]
    frames: tuple[int, ...]
    spread: float
    valid_fraction: float
    skipped: tuple[int, ...] = ()

    def to_dict(self) -> dict:
        return {"factor": self.factor, "per_frame": list(self.per_frame), "frames": list(self.frames),
                "spread_mad_over_median": self.spread, "valid_fraction": self.valid_fraction,
                "skipped_frames": list(self.skipped)}


def frame_factor(net_depth: np.ndarray, stereo_mm: np.ndarray) -> tuple[float, float] | None:
    """(median of stereo / net over jointly valid pixels, valid fraction), or None with too few.

    net_depth: (h, w) network units (resized bilinearly to the stereo map's size if it differs);
    stereo_mm: (H, W) mm, 0 = unknown.
    """

    stereo = np.asarray(stereo_mm, dtype=np.float64)
    net = np.asarray(net_depth, dtype=np.float64)
    if stereo.ndim != 2 or net.ndim != 2:
        raise ReconError(f"stereo scale: depth maps must be (H, W), got network {net.shape} and stereo {stereo.shape}")
    net = resize_to(net, stereo.shape)
    valid = np.isfinite(stereo) & (stereo > 0) & np.isfinite(net) & (net > 0)
    n = int(valid.sum())
    if n < max(MIN_VALID_PIXELS, MIN_VALID_FRACTION * valid.size):
        return None
    return float(np.median(stereo[valid] / net[valid])), n / valid.size


def stereo_scale(pairs: Iterable[tuple[np.ndarray, np.ndarray]], frames: Seq[int] | None = None,
                 source: str = "stereo scale") -> StereoScale:
    """Global factor from ``(network_depth (h, w) units, stereo_depth (H, W) mm)`` per frame.

    ``frames`` labels the pairs (default 0, 1, ...). ReconError (naming ``source``) when no
    frame has enough jointly valid pixels.
    """
    factors, used, skipped, fractions = [], [], [], []
    for k, (net, stereo) in enumerate(pairs):
        label = int(frames[k]) if frames is not None else k
        got = frame_factor(net, stereo)
        if got is None:
            skipped.append(label)
            continue
        factors.append(got[0])
        fractions.append(got[1])
        used.append(label)
    if not factors:
        raise ReconError(f"{source}: no frame has enough pixels with both stereo and network depth "
                         f"(frames {skipped}); check the stereo calibration and right view, or use a fixed scale")
    f = np.asarray(factors)
    med = float(np.median(f))
    return StereoScale(med, tuple(factors), tuple(used), float(np.median(np.abs(f - med)) / med),
                       float(np.mean(fractions)), tuple(skipped))


def default_stereo_frames(n: int, max_frames: int) -> list[int]:
    """Up to ``max_frames`` frame indices spread evenly over a sequence of ``n`` frames."""
    if n <= 0 or max_frames <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, max_frames))})


def _stereo_pair(seq, i: int, work: StereoRig) -> tuple[np.ndarray, np.ndarray]:
    left, right = seq._load_image(i), seq._load_right_image(i)
    if right is None:
        raise ReconError(f"{seq.name}: frame {i} has no right view; restore the right frames")
    if (left.shape[1], left.shape[0]) != work.size:
        left, right = resize_image(left, work.size), resize_image(right, work.size)
    return left, right


def narrowed_rectification(seq, rig: StereoRig, probe: int) -> Rectification:
    """A rectification whose disparity search range fits the scene: matched once over the full
    plausible range on frame ``probe``, then narrowed to its depth percentiles 1-99 with a 25 %
    margin. SGBM leaves the leftmost ``minDisparity + numDisparities`` columns unmatched; with the
    full 20-300 mm range that band was ~20 % of the image, and a network's depth error that varies
    across the image then biased the factor by several percent."""
    rect = rectify(rig)
    depth = stereo_depth(*_stereo_pair(seq, probe, rig), rig, rectification=rect)
    valid = depth[depth > 0]
    if valid.size < MIN_VALID_PIXELS:
        return rect
    lo, hi = np.percentile(valid, [1, 99])
    lo, hi = max(MIN_DEPTH_MM, 0.8 * float(lo)), min(MAX_DEPTH_MM, 1.25 * float(hi))
    return rectify(rig, lo, hi) if hi > lo else rect


def estimate_stereo_scale(seq, depth_fn: Callable[[np.ndarray], np.ndarray], size: tuple[int, int],
                          frames: Seq[int] | None = None, max_frames: int = 5, max_width: int = 640,
                          frame_fn: Callable[[int], object] | None = None) -> StereoScale:
    """Metric factor for ``depth_fn``'s depth on ``seq`` from its stereo view.

    seq: a ``recon.data.types.Sequence`` with ``stereo_rig()`` and ``_load_right_image``.
    depth_fn: ``(H, W, 3) float32 RGB image at size -> (H, W) depth`` in network units, given the
    frame the networks see (``seq.frame(i, size)``). size: (W, H) network input size. frames:
    the indices to use (default: ``max_frames`` spread over the sequence). Stereo matching runs on
    the raw pair at most ``max_width`` pixels wide (rig rescaled); the stereo depth is sampled
    directly in the network frame (``seq.frame``'s intrinsics at ``size``). frame_fn: ``i -> Frame``
    of the network frame when it is not ``seq.frame(i, size)`` (``RunPlan.frame``: cropped to the
    working view); its intrinsics are the network frame's K.
    """
    rig = seq.stereo_rig()
    if rig is None:
        raise ReconError(f"{seq.name}: no stereo view (right frames and a calibration with M2, D2, R, T); "
                         "use a fixed scale (--scale F) or relative scale")
    n = len(seq)
    idx = default_stereo_frames(n, max_frames) if frames is None else [int(i) for i in frames]
    bad = [i for i in idx if not 0 <= i < n]
    if not idx or bad:
        raise ReconError(f"{seq.name}: stereo frames {bad or idx} out of range (0-{n - 1}); pick existing frames")
    work = rig
    if max_width and rig.width > max_width:
        s = max_width / rig.width
        work = rig.scaled(max_width, max(1, int(round(rig.height * s))))
    rect = narrowed_rectification(seq, work, idx[0])

    def pairs():
        for i in idx:
            left, right = _stereo_pair(seq, i, work)
            frame = frame_fn(i) if frame_fn is not None else seq.frame(i, size=size, with_depth=False)
            stereo = stereo_depth(left, right, work, K_out=frame.intrinsics.K, out_size=size, rectification=rect)
            yield np.asarray(depth_fn(frame.image)), stereo

    return stereo_scale(pairs(), frames=idx, source=seq.name)
