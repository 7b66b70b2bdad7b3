"""The scope's field of view: which pixels of a frame see the scene.

An endoscope image is usually a bright disc (or a rounded rectangle) inside a dark border, and
some videos carry burnt-in overlays (text, a logo) that stay put while the scene moves. Pixels
outside the field of view hold no scene, so they get no depth and are never fused, tracked or
evaluated (``recon run --mask``).

``detect_fov(frames, size)`` finds the field of view from a few frames spread over the video:

1. ``peak``: the per-pixel 90th percentile of the frames' brightness (a border is dark in every
   frame; the scene is bright in some frame wherever the scope looks);
2. a border exists only when the darkest percent of ``peak`` is near black (< ``BLACK_LEVEL``)
   and the dark region touches the image edge; then ``peak`` is thresholded between the border's
   level and the scene's (``EDGE_LEVEL``), the largest connected bright component is kept and its
   holes are filled (a dark lumen inside the view is scene, not border);
3. a circle (robust least squares on the outline, ignoring where the frame clips it) or a rounded
   rectangle (bounding box and corner radius) replaces that outline when it explains it (IoU >=
   ``SHAPE_IOU``): vignetting and dark tissue near the edge then leave no notches; else the
   outline's convex hull (a scope's view is convex; e.g. a circle clipped by the sensor's
   undistorted edges) when it is close (IoU >= ``HULL_IOU``), else the outline itself;
4. the view is shrunk by ``EDGE_MARGIN`` of the short side (the scope's soft edge, dimmed but not
   black, is not trusted);
5. static overlays: pixels inside the view whose brightness barely changes over the frames
   (std < ``STATIC_FRACTION`` of the view's median std, and < ``STATIC_STD``; mean above
   ``STATIC_LEVEL``, as dark tissue varies little too) while the scene moves are removed, grown by one pixel of the analysis size (anti-aliased text).

An image without a dark border gives an all-valid mask. Masks are (H, W) bool, True = inside the
field of view (valid pixel); ``read_mask_file`` reads a user's PNG (nonzero = valid).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.data.badframes import SkippedFrame
from recon.data.images import resize_image
from recon.errors import ReconError
from recon.io import write_image
from recon.provenance import display_path

ANALYSIS_SIDE = 480  # the frames are analysed with their long side at most this many pixels
SAMPLE_FRAMES = 24  # frames sampled over the sequence for the detection
BLACK_LEVEL = 0.08  # a border's brightness (0-1) is below this in every frame
EDGE_LEVEL = 0.3  # threshold between the border's level (0) and the scene's (1) in ``peak``
MIN_BORDER = 0.01  # a border covers at least this share of the image
HULL_IOU = 0.9  # else its convex hull replaces it above this IoU (scopes' views are convex)
SHAPE_IOU = 0.98  # a fitted circle / rounded rectangle replaces the outline above this IoU
EDGE_MARGIN = 0.005  # the view is shrunk by this fraction of the image's short side (the soft edge)
STATIC_FRACTION = 0.1  # overlay: temporal std below this fraction of the view's median std ...
STATIC_STD = 0.01  # ... and below this absolute std (brightness 0-1)
STATIC_LEVEL = 0.2  # ... on pixels brighter than this on average (overlays are drawn bright)
MIN_MOTION_STD = 0.02  # overlay detection needs the view's median temporal std above this
MIN_OVERLAY = 1e-4  # overlays smaller than this share of the image are ignored (noise)
MIN_OVERLAY_PIXELS = 6  # ... and connected pieces smaller than this (analysis pixels)
MIN_OVERLAY_FRAMES = 8  # overlays are looked for only with at least this many frames


@dataclass(frozen=True, eq=False)
class FieldOfView:
    """A field-of-view mask and how it was found.

    mask: (H, W) bool at the frames' size, True = valid. shape: ``none`` (no border), ``circle``,
    ``rounded-rect``, ``convex`` (a convex outline), ``outline`` (a free outline), ``file``; circle: (cx, cy, r) px of the fitted
    (unshrunk) circle; box: (x0, y0, x1, y1) px, the valid pixels' bounding box (exclusive end);
    overlay_share: share of the image removed as static overlay.
    """

    mask: np.ndarray
    shape: str
    source: str
    circle: tuple[float, float, float] | None = None
    overlay_share: float = 0.0

    @property
    def size(self) -> tuple[int, int]:
        return int(self.mask.shape[1]), int(self.mask.shape[0])

    @property
    def masked_share(self) -> float:
        """Share of the image outside the field of view (0 = all valid)."""
        return float(1.0 - self.mask.mean())

    @property
    def all_valid(self) -> bool:
        return bool(self.mask.all())

    @property
    def box(self) -> tuple[int, int, int, int]:
        """(x0, y0, x1, y1) bounding box of the valid pixels (the whole image when none is valid)."""
        ys, xs = np.nonzero(self.mask)
        if not len(xs):
            return 0, 0, self.size[0], self.size[1]
        return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1

    def describe(self) -> str:
        """One line for notices."""
        w, h = self.size
        what = {"none": "no dark border", "circle": "circular view", "rounded-rect": "rounded-rectangle view",
                "outline": "view outline", "convex": "convex view", "file": "mask file"}[self.shape]
        text = f"{what} ({self.source}), {100 * self.masked_share:.1f}% of the {w}x{h} image masked"
        if self.circle is not None:
            text += f"; circle centre ({self.circle[0]:.1f}, {self.circle[1]:.1f}) px, radius {self.circle[2]:.1f} px"
        if self.overlay_share > 0:
            text += f"; static overlay {100 * self.overlay_share:.2f}% of the image"
        return text

    def summary(self) -> dict:
        return {"shape": self.shape, "source": self.source, "size": list(self.size),
                "masked_share": round(self.masked_share, 6), "overlay_share": round(self.overlay_share, 6),
                "box": list(self.box), "circle": [round(v, 3) for v in self.circle] if self.circle else None}


def all_valid(size: tuple[int, int], source: str = "--mask none") -> FieldOfView:
    """The field of view of an image without border or overlay: every pixel valid."""
    return FieldOfView(np.ones((size[1], size[0]), bool), "none", source)


# --------------------------------------------------------------------------- pieces
def brightness(images: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) float RGB [0, 1] -> (N, H, W) float32 luma (Rec. 601)."""
    images = np.asarray(images, np.float32)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be (N, H, W, 3), got {images.shape}")
    return images @ np.array([0.299, 0.587, 0.114], np.float32)


def analysis_size(size: tuple[int, int], side: int = ANALYSIS_SIDE) -> tuple[int, int]:
    """(w, h) with the long side at most ``side`` px and the aspect of ``size = (W, H)`` kept."""
    s = min(1.0, side / max(size))
    return max(1, int(round(size[0] * s))), max(1, int(round(size[1] * s)))


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool with every False region not connected to the image edge set True."""
    import cv2

    outside = ~mask
    _, labels = cv2.connectedComponents(outside.astype(np.uint8), connectivity=4)
    edge = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    touching = np.isin(labels, edge[edge > 0])
    return mask | (outside & ~touching)


def largest_component(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the largest 8-connected True component of ``mask`` (all False if none)."""
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(mask, bool)
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == k


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) bool masks (1 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def outline_points(mask: np.ndarray) -> np.ndarray:
    """(M, 2) float64 (x, y) px of the valid pixels on the outline of ``mask``, except where the
    outline is the image edge (a view clipped by the frame)."""
    import cv2

    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    edge = mask & ~inner.astype(bool)
    edge[[0, -1], :] = False
    edge[:, [0, -1]] = False
    ys, xs = np.nonzero(edge)
    return np.stack([xs, ys], 1).astype(np.float64)


def fit_circle(points: np.ndarray, iterations: int = 3) -> tuple[float, float, float] | None:
    """Robust algebraic (Kasa) circle fit: points (M, 2) px -> (cx, cy, r) px, None if degenerate.
    Points farther than 3 median absolute deviations from the fitted circle are dropped and the
    fit repeated."""
    pts = np.asarray(points, np.float64)
    keep = np.ones(len(pts), bool)
    fit = None
    for _ in range(iterations):
        p = pts[keep]
        if len(p) < 8:
            return fit
        A = np.column_stack([2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))])
        b = (p ** 2).sum(1)
        (cx, cy, c), *_ = np.linalg.lstsq(A, b, rcond=None)
        r2 = c + cx ** 2 + cy ** 2
        if r2 <= 0:
            return fit
        fit = (float(cx), float(cy), float(np.sqrt(r2)))
        res = np.abs(np.hypot(pts[:, 0] - cx, pts[:, 1] - cy) - fit[2])
        mad = np.median(res[keep]) + 1e-6
        keep = res < 3 * 1.4826 * mad + 0.5
    return fit


def render_circle(size: tuple[int, int], cx: float, cy: float, r: float) -> np.ndarray:
    """(H, W) bool: pixel centres within ``r`` px of (cx, cy)."""
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w]
    return (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r


def render_rounded_rect(size: tuple[int, int], box: tuple[float, float, float, float], radius: float) -> np.ndarray:
    """(H, W) bool: pixel centres inside the rectangle ``box = (x0, y0, x1, y1)`` (pixel-centre
    coordinates of its first and last pixels) with corners rounded to ``radius`` px."""
    w, h = size
    x0, y0, x1, y1 = box
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    radius = max(0.0, min(radius, (x1 - x0) / 2, (y1 - y0) / 2))
    qx = np.clip(xs, x0 + radius, x1 - radius)
    qy = np.clip(ys, y0 + radius, y1 - radius)
    inside = (xs >= x0 - 0.5) & (xs <= x1 + 0.5) & (ys >= y0 - 0.5) & (ys <= y1 + 0.5)
    return inside & ((xs - qx) ** 2 + (ys - qy) ** 2 <= (radius + 0.5) ** 2)


def fit_rounded_rect(mask: np.ndarray, steps: int = 24) -> tuple[tuple[float, float, float, float], float, float]:
    """(box (x0, y0, x1, y1) pixel centres, corner radius px, IoU) of the rounded rectangle that
    best matches ``mask``: its bounding box, the radius searched over ``steps`` values."""
    ys, xs = np.nonzero(mask)
    box = (float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max()))
    half = min(box[2] - box[0], box[3] - box[1]) / 2
    size = (mask.shape[1], mask.shape[0])
    best = (0.0, -1.0)
    for r in np.linspace(0.0, half, steps):
        score = iou(render_rounded_rect(size, box, r), mask)
        if score > best[1]:
            best = (float(r), score)
    return box, best[0], best[1]


def border_region(peak: np.ndarray) -> np.ndarray | None:
    """peak: (h, w) per-pixel bright level over the frames, 0-1 -> (h, w) bool view (True = scene
    seen) with holes filled, or None when there is no dark border (see the module docstring)."""
    import cv2

    dark, scene = float(np.percentile(peak, 1)), float(np.percentile(peak, 75))
    if dark > BLACK_LEVEL or scene - dark < 2 * BLACK_LEVEL:
        return None
    view = peak > dark + EDGE_LEVEL * (scene - dark)
    view = cv2.morphologyEx(view.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)
    view = fill_holes(largest_component(view))
    border = ~view
    if border.mean() < MIN_BORDER or not view.any():
        return None
    touches = border[0].any() or border[-1].any() or border[:, 0].any() or border[:, -1].any()
    if not touches or float(np.median(peak[border])) > BLACK_LEVEL:
        return None
    return view


def static_overlay(gray: np.ndarray, view: np.ndarray) -> np.ndarray:
    """gray: (N, h, w) brightness over the sampled frames; view: (h, w) bool -> (h, w) bool of the
    view's pixels that stay constant while the scene moves (grown by one pixel); all False when
    the scene does not move (nothing can be told apart) or the overlay is negligible."""
    import cv2

    std = gray.std(axis=0)
    if not view.any() or len(gray) < MIN_OVERLAY_FRAMES:
        return np.zeros_like(view)
    motion = float(np.median(std[view]))
    if motion < MIN_MOTION_STD:
        return np.zeros_like(view)
    lit = gray.mean(axis=0) > STATIC_LEVEL  # dark tissue varies little in absolute terms: not an overlay
    static = view & lit & (std < min(STATIC_STD, STATIC_FRACTION * motion))
    static = cv2.morphologyEx(static.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    _, labels, stats, _ = cv2.connectedComponentsWithStats(static, connectivity=8)
    small = np.nonzero(stats[:, cv2.CC_STAT_AREA] < MIN_OVERLAY_PIXELS)[0]
    static[np.isin(labels, small[small > 0])] = 0  # isolated pixels that happen to repeat: noise
    static = cv2.dilate(static, np.ones((3, 3), np.uint8)).astype(bool) & view
    if static.mean() < MIN_OVERLAY:
        return np.zeros_like(view)
    return static


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(h, w) bool -> (H, W) bool at ``size = (W, H)``: area-averaged, valid where more than half
    of the source area is valid."""
    import cv2

    if (mask.shape[1], mask.shape[0]) == tuple(size):
        return mask.copy()
    small = size[0] < mask.shape[1]
    f = cv2.resize(mask.astype(np.float32), tuple(int(v) for v in size),
                   interpolation=cv2.INTER_AREA if small else cv2.INTER_LINEAR)
    return f > 0.5


def shrink(mask: np.ndarray, pixels: float) -> np.ndarray:
    """(H, W) bool eroded by a disc of ``pixels`` radius (the image edge is not a border)."""
    import cv2

    k = int(round(pixels))
    if k <= 0:
        return mask.copy()
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1, 2 * k + 1))
    return cv2.erode(mask.astype(np.uint8), kernel, borderType=cv2.BORDER_REPLICATE).astype(bool)


def edge_margin(size: tuple[int, int]) -> float:
    """Pixels the view is shrunk by at the image size ``(W, H)`` (``EDGE_MARGIN``, at least 1)."""
    return max(1.0, EDGE_MARGIN * min(size))


def fill_outside(image: np.ndarray, mask: np.ndarray, sigma: float = 8.0) -> np.ndarray:
    """(H, W, C) float image with the pixels outside the (H, W) bool ``mask`` replaced by a smooth
    continuation of the inside (normalised Gaussian blur of width ``sigma`` px, the inside mean
    farther out): no static edge at the border of the view for gradient-based methods (direct
    alignment) to lock on to. A new array."""
    import cv2

    m = mask.astype(np.float32)
    img = np.asarray(image, np.float32)
    if mask.all() or not mask.any():
        return img.copy()
    num = cv2.GaussianBlur(img * m[..., None], (0, 0), sigma)
    den = cv2.GaussianBlur(m, (0, 0), sigma)[..., None]
    mean = img[mask].mean(axis=0)
    w = np.clip(den / 0.05, 0.0, 1.0)  # trust the blur where enough of the view is near
    smooth = w * (num / np.maximum(den, 1e-6)) + (1 - w) * mean
    return np.where(mask[..., None], img, smooth).astype(np.float32)


# --------------------------------------------------------------------------- detection
def detect_fov(images: np.ndarray, size: tuple[int, int] | None = None, source: str = "detected") -> FieldOfView:
    """The field of view of a video from a few of its frames (see the module docstring).

    images: (N, h, w, 3) float32 RGB [0, 1], frames spread over the sequence (any size; analysed
    at the size they come in); size: (W, H) of the mask to return (the frames' full size; default
    the images' size). Returns a ``FieldOfView`` at ``size``.
    """
    gray = brightness(images)
    h, w = gray.shape[1:]
    size = (w, h) if size is None else (int(size[0]), int(size[1]))
    sx, sy = size[0] / w, size[1] / h
    peak = np.percentile(gray, 90, axis=0) if len(gray) >= 5 else gray.max(axis=0)
    view = border_region(peak)
    circle = None
    if view is None:
        shape, full = "none", np.ones((size[1], size[0]), bool)
        small_view = np.ones((h, w), bool)
    else:
        small_view = view
        shape, full, circle = _shape_at(view, size, sx, sy)
    overlay = static_overlay(gray, small_view)
    overlay_share = 0.0
    if overlay.any():
        over = resize_mask(overlay, size)
        overlay_share = float((full & over).mean())
        full = full & ~over
    return FieldOfView(full, shape, source, circle, overlay_share)


def _shape_at(view: np.ndarray, size: tuple[int, int], sx: float, sy: float):
    """(shape, (H, W) bool at ``size``, circle at ``size`` or None) of the analysed ``view``."""
    h, w = view.shape
    margin = edge_margin(size)
    s = 0.5 * (sx + sy)
    circle = fit_circle(outline_points(view))
    if circle is not None:  # the outline pixels' centres lie half a pixel inside the view's edge
        circle = (circle[0], circle[1], circle[2] + 0.5)
    circle_iou = iou(render_circle((w, h), *circle), view) if circle is not None else 0.0
    box, radius, rect_iou = fit_rounded_rect(view)

    def to_full(u: float, k: float) -> float:  # pixel centres: analysis u -> full (u + 0.5) * k - 0.5
        return (u + 0.5) * k - 0.5

    if circle is not None and circle_iou >= SHAPE_IOU and circle_iou >= rect_iou - 0.005:  # the simpler shape
        c = (to_full(circle[0], sx), to_full(circle[1], sy), circle[2] * s)
        return "circle", render_circle(size, c[0], c[1], c[2] - margin), c
    if rect_iou >= SHAPE_IOU:
        full_box = (to_full(box[0], sx) + margin, to_full(box[1], sy) + margin,
                    to_full(box[2], sx) - margin, to_full(box[3], sy) - margin)
        return "rounded-rect", render_rounded_rect(size, full_box, max(0.0, radius * s - margin)), None
    hull = convex_hull(view)
    if iou(hull, view) >= HULL_IOU:  # a convex view with dark tissue at its edge (notches filled)
        return "convex", shrink(resize_mask(hull, size), margin), None
    return "outline", shrink(resize_mask(view, size), margin), None


def convex_hull(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool: the convex hull of the True pixels of ``mask`` (filled)."""
    import cv2

    ys, xs = np.nonzero(mask)
    out = np.zeros(mask.shape, np.uint8)
    if len(xs):
        hull = cv2.convexHull(np.stack([xs, ys], 1).astype(np.int32))
        cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool) | mask


def sample_positions(n: int, count: int = SAMPLE_FRAMES) -> list[int]:
    """Up to ``count`` frame positions spread evenly over ``n`` frames (first and last included)."""
    if n <= 0:
        return []
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, min(n, count))})


def fov_of_sequence(seq, n: int | None = None) -> FieldOfView:
    """``detect_fov`` on ``SAMPLE_FRAMES`` frames spread over the first ``n`` frames of ``seq``
    (a ``recon.data.types.Sequence``), read at the frames' native size (undistorted as the run
    reads them) and analysed at ``analysis_size``; the mask is at the native size. Each frame is
    shrunk as it is read: one native frame is held at a time (24 of 4K float32 frames took 2.4 GB)."""

    n = len(seq) if n is None else min(int(n), len(seq))
    size, images = None, []
    for image in (_image_or_none(seq, i) for i in sample_positions(n)):
        if image is None:
            continue
        size = size or (image.shape[1], image.shape[0])
        images.append(resize_image(image, analysis_size(size)))
        del image
    if not images:  # every sampled frame skipped as bad: the first readable one
        first = first_image(seq)
        size = (first.shape[1], first.shape[0])
        images = [resize_image(first, analysis_size(size))]
    return detect_fov(np.stack(images), size, source=f"detected on {len(images)} frames")


def _image_or_none(seq, i: int) -> np.ndarray | None:
    """Frame i's image at the native size, None when it is skipped as bad (``recon.data.badframes``)."""
    try:
        return seq.frame(i, with_depth=False).image
    except SkippedFrame:
        return None


def first_image(seq) -> np.ndarray:
    """The first frame's image that is not skipped as bad (native size)."""
    for i in range(len(seq)):
        image = _image_or_none(seq, i)
        if image is not None:
            return image
    raise ReconError(f"{seq.name}: no readable frame (every frame was skipped as bad)")


# --------------------------------------------------------------------------- files
def read_mask_file(path: str | os.PathLike, size: tuple[int, int]) -> FieldOfView:
    """A field-of-view mask from an image file (PNG; nonzero = valid) for frames of ``size = (W, H)``.

    Raises ReconError naming the file when it is unreadable, of another size, or all zero."""
    import cv2


    path = Path(path)
    if not path.is_file():
        raise ReconError(f"--mask {path}: mask file not found; pass a PNG of the frames' size (nonzero = valid), "
                         "or --mask auto / none")
    data = np.fromfile(path, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ReconError(f"--mask {path}: not a readable image; write the mask as a PNG (nonzero = valid)")
    if (img.shape[1], img.shape[0]) != tuple(size):
        raise ReconError(f"--mask {path}: the mask is {img.shape[1]}x{img.shape[0]} but the frames are "
                         f"{size[0]}x{size[1]}; give a mask of {size[0]}x{size[1]} pixels (nonzero = valid)")
    mask = (img.reshape(img.shape[0], img.shape[1], -1) > 0).any(axis=2)
    if not mask.any():
        raise ReconError(f"--mask {path}: every pixel is zero (masked); nonzero pixels mark the valid view")
    return FieldOfView(mask, "file", display_path(path))


def write_mask_png(path: str | os.PathLike, mask: np.ndarray) -> None:
    """(H, W) bool -> 8-bit PNG, 255 = valid, 0 = masked (a refused write raises OSError)."""
    write_image(path, np.where(mask, 255, 0).astype(np.uint8))


def resolve_fov(spec: str, seq, n: int | None = None) -> FieldOfView:
    """The field of view of ``--mask spec``: ``auto`` (detected), ``none`` (all valid) or a file.
    At the sequence's native frame size."""
    size = tuple(seq.intrinsics.size) if seq.intrinsics is not None else None
    if spec == "none":
        if size is None:
            first = first_image(seq)
            size = (first.shape[1], first.shape[0])
        return all_valid(size)
    if spec == "auto":
        return fov_of_sequence(seq, n)
    if size is None:
        first = first_image(seq)
        size = (first.shape[1], first.shape[0])
    return read_mask_file(spec, size)
