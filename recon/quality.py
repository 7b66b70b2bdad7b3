"""Quality of a reconstruction without ground truth: small pure functions and typed results.

Two measures a run can compute on any video (``pipelines.run_quality``, ``pipelines.adapt``):

* the **held-out photometric error**: for a target frame the networks were not trained on, the
  photometric error Phi (0.85 SSIM + 0.15 L1, the objective's data term) between the target and
  each source warped into it by the predicted depth and motion, the per-pixel minimum over the
  sources, averaged over the valid pixels (``min_photometric_error``);
* the **multi-view depth consistency**: each keyframe's depth against its neighbours' depth
  reprojected into it with the tracked poses, ``|d_i - warp(d_j)| / d_i`` over pixels both views
  see (``depth_consistency_error``), summarised as the median and the share of pixels within 5 %
  (``consistency_stats``).

Units: depths and translations in one length unit (mm or the run's relative units; the
consistency is a ratio, so any unit); K (3, 3) at the depth maps' resolution; transforms 4 x 4,
``T_j_i`` maps camera-i points into camera j (OpenCV axes). All geometry goes through
``recon.geometry`` (backproject / transform_points / project / sample).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from recon import geometry
from recon import losses as L
from recon.errors import ReconError

CONSISTENCY_THRESHOLD = 0.05  # a pixel is consistent when its relative depth difference is within 5 %
DOUBTFUL_SHARE = 0.5  # a frame is doubtful when fewer than half its co-visible pixels are consistent
DOUBTFUL_PHOTOMETRIC = 2.0  # ... or its held-out photometric error exceeds twice the held-out median


# --------------------------------------------------------------------------- photometric
def min_photometric_error(target: torch.Tensor, warped_sources: list[torch.Tensor], valid: list[torch.Tensor],
                          alpha: float = 0.85) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over sources of Phi(warped source, target), where each source is valid.

    target: (B, 3, H, W) in [0, 1]; warped_sources: each (B, 3, H, W), a source warped into the
    target; valid: each (B, 1, H, W) in {0, 1}, where that warp is usable (in view, in the field
    of view). Returns (error (B, 1, H, W), photometric units, +inf where no source is valid;
    any_valid (B, 1, H, W) float in {0, 1}).
    """
    if not warped_sources or len(warped_sources) != len(valid):
        raise ValueError(f"min_photometric_error: {len(warped_sources)} sources for {len(valid)} masks")
    errors = []
    for w, v in zip(warped_sources, valid):
        e = L.photometric_error(w, target, alpha)
        errors.append(torch.where(v > 0.5, e, torch.full_like(e, float("inf"))))
    error = torch.cat(errors, dim=1).min(dim=1, keepdim=True).values
    return error, torch.isfinite(error).to(target.dtype)


def frame_means(error: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of ``error`` (B, 1, H, W) over each frame's valid pixels (``valid`` (B, 1, H, W) in
    {0, 1}) -> (B,); NaN for a frame without valid pixels."""
    e = torch.where(valid > 0.5, error, torch.zeros_like(error))
    n = valid.sum(dim=(1, 2, 3))
    return torch.where(n > 0, e.sum(dim=(1, 2, 3)) / n.clamp(min=1), torch.full_like(n, float("nan")))


# --------------------------------------------------------------------------- depth consistency
def _as_map(x, name: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x), dtype=torch.float64)
    if t.dim() != 2:
        raise ReconError(f"{name}: expected an (H, W) map, got shape {tuple(t.shape)}; pass one frame's depth")
    return t[None, None]


def reproject_depth(depth_i, depth_j, T_j_i, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame j's depth seen from frame i, at frame i's pixels.

    depth_i, depth_j: (H, W) depth (any unit; 0 or non-finite = unknown); T_j_i: (4, 4) camera-i
    points -> camera j, same unit; K: (3, 3). Each pixel p of i is lifted with d_i, moved into j
    and projected to p_j; d_j is sampled there (bilinearly, only where the four neighbours are
    known), lifted in j and moved back into i: ``warp(d_j)(p)`` is that point's z in camera i.
    Returns (warped (H, W) float64, NaN where undefined; covisible (H, W) bool: d_i known, p_j in
    front of camera j and inside the image with d_j known around it; pix_j (H, W, 2) float64 the
    pixels (u, v) of view j that frame i's pixels land on).
    """
    di, dj = _as_map(depth_i, "depth_i"), _as_map(depth_j, "depth_j")
    if di.shape != dj.shape:
        raise ReconError(f"depth_j: shape {tuple(dj.shape[-2:])} differs from depth_i {tuple(di.shape[-2:])}; "
                         "pass maps of one working size")
    H, W = di.shape[-2:]
    K_t = torch.as_tensor(np.asarray(K, np.float64))[None, :3, :3]
    T = torch.as_tensor(np.asarray(T_j_i, np.float64))[None]
    known_i = torch.isfinite(di) & (di > 0)
    known_j = (torch.isfinite(dj) & (dj > 0)).to(torch.float64)
    di0, dj0 = torch.where(known_i, di, torch.zeros_like(di)), torch.where(known_j > 0, dj, torch.zeros_like(dj))
    pix_j, z_j = geometry.project(geometry.transform_points(T, geometry.backproject(di0, K_t)), K_t)
    u, v = pix_j[..., 0], pix_j[..., 1]
    tol = 1e-6  # px: a landing point a rounding error outside the image (-2e-15 for row 0) is on its border
    inside = (u >= -tol) & (u <= W - 1 + tol) & (v >= -tol) & (v <= H - 1 + tol) & (z_j[:, 0] > 0)
    sampled = geometry.sample(dj0, pix_j, padding_mode="zeros")
    sampled_known = geometry.sample(known_j, pix_j, padding_mode="zeros") > 1 - 1e-6  # project()'s eps
    grid_j = torch.stack([u[0], v[0], torch.ones_like(u[0])], dim=0)  # (3, H, W) the pixels p_j
    back = geometry.transform_points(geometry.invert_transform(T), geometry.backproject(sampled, K_t, grid_j))
    covisible = (known_i[:, 0] & inside & sampled_known[:, 0])[0]
    warped = torch.where(covisible, back[0, 2], torch.full_like(back[0, 2], float("nan")))
    return warped.numpy(), covisible.numpy(), pix_j[0].numpy()


def depth_consistency_error(depth_i, depth_j, T_j_i, K, mask: np.ndarray | None = None) -> np.ndarray:
    """Relative depth difference ``|d_i - warp(d_j)| / d_i`` at frame i's pixels (``reproject_depth``).

    mask: optional (H, W) bool valid pixels of the field of view (True = valid), applied to both
    views (p in i, and p_j in j, the nearest pixel). Returns (H, W) float64, NaN where not
    co-visible or masked. 0 everywhere co-visible for exact depth and poses.
    """
    warped, covisible, pix_j = reproject_depth(depth_i, depth_j, T_j_i, K)
    d_i = np.asarray(depth_i, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        err = np.abs(d_i - warped) / d_i
    keep = covisible
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != d_i.shape:
            raise ReconError(f"mask: shape {m.shape} differs from the depth maps' {d_i.shape}; pass the "
                             "field-of-view mask at the working size")
        keep = keep & m & _nearest(m, pix_j)
    return np.where(keep, err, np.nan)


def _nearest(mask: np.ndarray, pix: np.ndarray) -> np.ndarray:
    """``mask`` (H, W) bool read at the nearest pixel of each (u, v) in ``pix`` (H, W, 2), clamped."""
    H, W = mask.shape
    with np.errstate(invalid="ignore"):
        u = np.clip(np.nan_to_num(np.rint(pix[..., 0])), 0, W - 1).astype(int)
        v = np.clip(np.nan_to_num(np.rint(pix[..., 1])), 0, H - 1).astype(int)
    return mask[v, u]


def consistency_stats(error: np.ndarray, threshold: float = CONSISTENCY_THRESHOLD) -> tuple[float, float, int]:
    """(median relative error, share of pixels with error <= threshold, pixel count) over the
    finite entries of ``error`` (any shape); (NaN, NaN, 0) when there are none."""
    e = np.asarray(error, np.float64)
    e = e[np.isfinite(e)]
    if not e.size:
        return float("nan"), float("nan"), 0
    return float(np.median(e)), float(np.mean(e <= threshold)), int(e.size)


class PooledErrors:
    """Non-negative errors pooled in bounded memory, for ``consistency_stats`` of all of them: the
    values wait in a temporary file (4 bytes each), and the median is selected exactly in two
    passes over their float32 bit patterns (non-negative float32 values sort as their uint32
    patterns: the high 16 bits pick the bin holding the rank, the low 16 the value), 65,536 bins
    a pass. The same numbers as ``consistency_stats`` of the concatenated values; ``close()``
    removes the file."""

    CHUNK = 1 << 20  # values read at once

    def __init__(self, threshold: float = CONSISTENCY_THRESHOLD):
        import tempfile

        self.threshold = float(threshold)
        self.count = 0
        self.within = 0  # values <= threshold
        self._file = tempfile.TemporaryFile()

    def add(self, values: np.ndarray) -> None:
        """values: any shape; the finite ones are kept as float32 (they must not be negative)."""
        v = np.asarray(values, np.float32).ravel()
        v = v[np.isfinite(v)]
        if np.any(v < 0):
            raise ValueError("PooledErrors holds non-negative values only")
        self._file.write(np.ascontiguousarray(v).tobytes())
        self.count += int(v.size)
        self.within += int(np.count_nonzero(v.astype(np.float64) <= self.threshold))

    def _patterns(self):
        self._file.flush()
        self._file.seek(0)
        while True:
            buf = self._file.read(4 * self.CHUNK)
            if not buf:
                return
            yield np.frombuffer(buf, np.uint32) & np.uint32(0x7FFFFFFF)  # -0.0 -> 0.0

    def _kth(self, k: int) -> float:
        """The value of 0-based rank ``k`` in sorted order."""
        high = np.zeros(1 << 16, np.int64)
        for c in self._patterns():
            high += np.bincount(c >> 16, minlength=1 << 16)
        cum = np.cumsum(high)
        hi = int(np.searchsorted(cum, k, side="right"))
        rank = k - (int(cum[hi - 1]) if hi else 0)
        low = np.zeros(1 << 16, np.int64)
        for c in self._patterns():
            low += np.bincount(c[(c >> 16) == hi] & np.uint32(0xFFFF), minlength=1 << 16)
        lo = int(np.searchsorted(np.cumsum(low), rank, side="right"))
        return float(np.array([(hi << 16) | lo], np.uint32).view(np.float32)[0])

    def stats(self) -> tuple[float, float, int]:
        """(median, share of values <= threshold, count) as ``consistency_stats`` gives them."""
        n = self.count
        if not n:
            return float("nan"), float("nan"), 0
        median = self._kth(n // 2) if n % 2 else (self._kth(n // 2 - 1) + self._kth(n // 2)) / 2.0
        return median, self.within / n, n

    def close(self) -> None:
        self._file.close()


def relative_motion(T_world_i: np.ndarray, T_world_j: np.ndarray) -> np.ndarray:
    """T_j_i = inv(T_world_j) T_world_i (4, 4): camera-i points into camera j, from camera-to-world poses."""
    return geometry.invert_transform_np(np.asarray(T_world_j, np.float64)) @ np.asarray(T_world_i, np.float64)


def masked_share(mask: np.ndarray | None) -> float:
    """Share of the view the field-of-view mask leaves out (mask (H, W) bool, True = valid); 0 for None."""
    return 0.0 if mask is None else float(1.0 - np.asarray(mask, bool).mean())


# --------------------------------------------------------------------------- results
@dataclass
class HeldOutError:
    """The held-out photometric error of one set of weights: ``mean`` over held-out targets (each
    the mean over its valid pixels of the per-pixel minimum over sources of Phi), ``frames`` their
    indices, ``per_frame`` their values (photometric units, 0 = identical)."""

    mean: float
    frames: list[int] = field(default_factory=list)
    per_frame: list[float] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class Consistency:
    """Multi-view depth consistency: ``median`` relative error |d_i - warp(d_j)| / d_i over every
    co-visible valid pixel of every pair, ``share`` of those pixels within ``threshold``;
    ``frames`` and per-frame medians / shares (each frame against its neighbour keyframes)."""

    median: float | None
    share: float | None
    threshold: float = CONSISTENCY_THRESHOLD
    pairs: int = 0
    frames: list[int] = field(default_factory=list)
    per_frame_median: list[float | None] = field(default_factory=list)
    per_frame_share: list[float | None] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class Quality:
    """A run's quality without ground truth (``summary.json["quality"]``).

    heldout: the held-out photometric error of the weights used (None without networks);
    consistency: multi-view depth consistency of the keyframes with the run's poses;
    tracked_share: frames the tracker aligned / frames (None without a tracker: ``--tracking
    none`` or GT poses); masked_share: the share of the view the field-of-view mask leaves out
    (0 without a mask); doubtful_frames: frames whose consistent share is under 50 % or whose
    held-out error is over twice the held-out median.
    """

    heldout: HeldOutError | None
    consistency: Consistency
    tracked_share: float | None
    masked_share: float
    doubtful_frames: list[int] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"heldout_photometric": None if self.heldout is None else self.heldout.to_dict(),
                "consistency": self.consistency.to_dict(), "tracked_share": self.tracked_share,
                "masked_share": self.masked_share, "doubtful_frames": list(self.doubtful_frames)}


def doubtful_frames(consistency: Consistency, heldout: HeldOutError | None) -> list[int]:
    """Frames to look at (see ``Quality``), sorted."""
    out = {f for f, s in zip(consistency.frames, consistency.per_frame_share)
           if s is not None and np.isfinite(s) and s < DOUBTFUL_SHARE}
    if heldout is not None and heldout.per_frame:
        vals = np.asarray(heldout.per_frame, np.float64)
        med = float(np.nanmedian(vals)) if np.isfinite(vals).any() else float("nan")
        out |= {f for f, v in zip(heldout.frames, vals) if np.isfinite(med) and v > DOUBTFUL_PHOTOMETRIC * med}
    return sorted(int(f) for f in out)
