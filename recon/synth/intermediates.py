"""Ground truth for the intermediates AF-SfMLearner estimates, per adjacent frame pair.

``recon synth --intermediates`` writes, for every adjacent pair in both directions (target t,
source s = t +- 1), ``intermediates/pair_TTTTTT_SSSSSS.npz`` (0-based frame numbers) holding:

* ``flow`` (2, H, W) float32, pixels ``(du, dv)``: where each target pixel's surface point is
  in the source image, ``source pixel = (u + du, v + dv)`` -- OFNet's convention, so
  ``recon.geometry.warp_by_flow(source, flow)`` registers the source onto the target. Induced
  by the GT depth of the target and the GT motion ``T_src_tgt``; 0 where ``flow_valid`` is False.
* ``flow_valid`` (H, W) bool: the target pixel has GT depth and lands in front of the source camera.
* ``visible`` (H, W) bool: ``flow_valid``, the landing point lies inside the source image (its
  four bilinear neighbours all hit the tissue), and the source's GT depth there (bilinear)
  agrees with the reprojected depth to ``DEPTH_TOLERANCE`` (relative): the point is not
  occluded in the source. What OFNet's range-map visibility V estimates.
* ``brightness`` (3, H, W) float16: ``I_t - I_{s->t}`` on visible pixels (0 elsewhere), the
  target image minus the source image warped by ``flow`` (RGB in [0, 1], as written to disk).
  A perfect appearance flow is ``C = -brightness``: ``calibrate_brightness(I_t, C, V)`` is then
  the warped source.
* ``exposure``, ``specular``, ``shading`` (3, H, W) float16 (0 where not visible): a telescoping
  split of the noise-free part of ``brightness``. With ``f(x, e)`` the tone curve
  (``render.tone_map``), ``L`` the linear radiance after the lens blur, ``S`` its direct specular
  part and ``W(.)`` warping by ``flow``:
  exposure = f(L_t, e_t) - f(L_t, e_s); specular = f(L_t, e_s) - f(L_t - S_t + W(S_s), e_s);
  shading = f(L_t - S_t + W(S_s), e_s) - f(W(L_s), e_s) (falloff, incidence angle,
  interreflection, and the texture's footprint-dependent anti-aliasing). ``brightness`` minus
  their sum is sensor noise, quantisation and resampling (``PairGT.noise``).
* ``T_src_tgt`` (4, 4) float64 mm (maps target-camera points into the source camera), ``K``
  (3, 3), ``frames`` (target, source), ``format_version``, ``depth_tolerance``.

``load_pair(folder, target, source)`` reads one back as a ``PairGT``; ``pair_ground_truth``
computes one from two frames' arrays (used by the generator and by the closed-form tests).
"""

from __future__ import annotations

import os
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.errors import ReconError
from recon.geometry import invert_transform_np, pixel_grid, rigid_flow_pixels, warp_by_flow
from recon.io import writing
from recon.synth.render import tone_map

FOLDER = "intermediates"
FORMAT_VERSION = 1
DEPTH_TOLERANCE = 0.01  # relative depth disagreement above which a reprojected point counts as occluded
_NAME = re.compile(r"^pair_(\d{6})_(\d{6})\.npz$")
_PARTS = ("exposure", "specular", "shading")


@dataclass
class FrameLayers:
    """What one frame contributes to its pairs.

    image: (H, W, 3) uint8 RGB as written; depth: (H, W) float32 mm GT Z, 0 = no hit;
    T_first_cam: (4, 4) camera-to-first-camera, mm. Optional (for the brightness parts):
    radiance (H, W, 3) float32 linear radiance after the lens blur, specular (H, W) float32 its
    direct specular part, exposure the tone-curve exposure (None: constant-lighting gain).
    """

    image: np.ndarray
    depth: np.ndarray
    T_first_cam: np.ndarray
    radiance: np.ndarray | None = None
    specular: np.ndarray | None = None
    exposure: float | None = None

    @property
    def has_layers(self) -> bool:
        return self.radiance is not None and self.specular is not None


@dataclass
class PairGT:
    """GT intermediates of one (target, source) pair; shapes and units as in the module doc.

    flow (2, H, W) float32 px (du, dv); flow_valid, visible (H, W) bool; brightness (3, H, W)
    float32 = I_t - I_{s->t} on visible pixels; exposure / specular / shading (3, H, W) float32
    or None; T_src_tgt (4, 4) mm; K (3, 3).
    """

    target: int
    source: int
    flow: np.ndarray
    flow_valid: np.ndarray
    visible: np.ndarray
    brightness: np.ndarray
    T_src_tgt: np.ndarray
    K: np.ndarray
    exposure: np.ndarray | None = None
    specular: np.ndarray | None = None
    shading: np.ndarray | None = None

    @property
    def appearance_flow(self) -> np.ndarray:
        """The perfect AF output C (3, H, W) = -brightness: I_t + C V is the warped source."""
        return -self.brightness

    @property
    def lighting(self) -> np.ndarray | None:
        """exposure + specular + shading (3, H, W): the noise-free brightness change, or None."""
        if self.exposure is None:
            return None
        return self.exposure + self.specular + self.shading

    @property
    def noise(self) -> np.ndarray | None:
        """brightness - lighting (3, H, W): sensor noise, quantisation, resampling; or None."""
        lighting = self.lighting
        return None if lighting is None else np.where(self.visible, self.brightness - lighting, 0).astype(np.float32)


# --------------------------------------------------------------------------- computation
def _torch(a: np.ndarray, dtype=None):
    import torch

    return torch.as_tensor(np.ascontiguousarray(a), dtype=dtype)


def warp_np(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Backward-warp ``image`` (H, W, C) by ``flow`` (2, H, W) px with ``geometry.warp_by_flow``
    (bilinear, border padding). Returns (H, W, C) float32."""
    import torch


    img = _torch(np.asarray(image, np.float32).transpose(2, 0, 1), torch.float32)[None]
    out = warp_by_flow(img, _torch(flow, torch.float32)[None])
    return out[0].permute(1, 2, 0).numpy()


def rigid_flow(depth: np.ndarray, T_src_tgt: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flow induced by target depth and motion, via ``geometry.rigid_flow_pixels`` (float64).

    depth: (H, W) mm, 0 = none; T_src_tgt: (4, 4); K: (3, 3). Returns (flow (2, H, W) float64
    px (du, dv), z_source (H, W) the points' depth in the source camera, flow_valid (H, W) bool);
    flow and z are 0 where not flow_valid.
    """
    import torch


    H, W = depth.shape
    pix, z = rigid_flow_pixels(_torch(depth, torch.float64)[None, None], _torch(T_src_tgt, torch.float64)[None],
                               _torch(K, torch.float64)[None])
    flow = (pix[0].permute(2, 0, 1) - pixel_grid(H, W, dtype=torch.float64)[:2]).numpy()
    z = z[0, 0].numpy()
    valid = (np.asarray(depth) > 0) & (z > 0)
    return np.where(valid, flow, 0.0), np.where(valid, z, 0.0), valid


# Landing points this close outside the image count as on its border: the float64 projection of a
# pixel that lands exactly on the border (a motion with no vertical part, row 0) came out at
# -5e-15 px on one CPU and at 0 on another. Border sampling reads the border pixel there anyway.
INSIDE_EPS_PX = 1e-6


def visibility(flow: np.ndarray, z_source: np.ndarray, flow_valid: np.ndarray, source_depth: np.ndarray,
               tolerance: float = DEPTH_TOLERANCE) -> np.ndarray:
    """Target pixels seen by the source camera: (H, W) bool.

    flow (2, H, W) px and z_source (H, W) mm from ``rigid_flow``; source_depth (H, W) mm GT of
    the source, 0 = no hit. Visible = flow_valid, landing point inside the image with all bilinear
    neighbours on the tissue, and |D_s(landing) - z| <= tolerance * z (D_s bilinear).
    """
    H, W = source_depth.shape
    u = np.arange(W)[None, :] + flow[0]
    v = np.arange(H)[:, None] + flow[1]
    e = INSIDE_EPS_PX  # a landing on the border itself comes out +-1e-15 px off it, by CPU
    inside = flow_valid & (u >= -e) & (u <= W - 1 + e) & (v >= -e) & (v <= H - 1 + e)
    hit = (source_depth > 0).astype(np.float32)
    stack = np.stack([hit, source_depth.astype(np.float32)], axis=-1)
    sampled = warp_np(stack, flow)
    on_tissue = sampled[..., 0] >= 1 - 1e-6  # every neighbour with weight > 0 is a hit
    agree = np.abs(sampled[..., 1] - z_source) <= tolerance * z_source
    return inside & on_tissue & agree


def pair_ground_truth(target: FrameLayers, source: FrameLayers, K: np.ndarray, target_index: int,
                      source_index: int, tolerance: float = DEPTH_TOLERANCE) -> PairGT:
    """All GT intermediates of warping ``source`` onto ``target`` (see the module doc).

    K: (3, 3) at the images' resolution. The brightness parts are computed when both frames
    have radiance layers.
    """

    T_src_tgt = invert_transform_np(source.T_first_cam) @ np.asarray(target.T_first_cam, np.float64)
    flow, z, flow_valid = rigid_flow(target.depth, T_src_tgt, K)
    vis = visibility(flow, z, flow_valid, source.depth, tolerance)
    mask = vis[..., None]

    def masked(x: np.ndarray) -> np.ndarray:  # (H, W, 3) -> (3, H, W), 0 where not visible
        return np.where(mask, x, 0).astype(np.float32).transpose(2, 0, 1)

    img_t = target.image.astype(np.float32) / 255
    brightness = masked(img_t - warp_np(source.image.astype(np.float32) / 255, flow))
    parts: dict[str, np.ndarray] = {}
    if target.has_layers and source.has_layers:
        L_t, e_t, e_s = target.radiance, target.exposure, source.exposure
        warped = warp_np(np.concatenate([source.radiance, source.specular[..., None]], axis=-1), flow)
        L_w, S_w = warped[..., :3], warped[..., 3:]
        L_no_spec = L_t - target.specular[..., None] + S_w  # target radiance with the source's specular
        f_tt, f_ts = tone_map(L_t, e_t), tone_map(L_t, e_s)
        f_ns = tone_map(L_no_spec, e_s)
        parts = {"exposure": masked(f_tt - f_ts), "specular": masked(f_ts - f_ns),
                 "shading": masked(f_ns - tone_map(L_w, e_s))}
    return PairGT(int(target_index), int(source_index), flow.astype(np.float32), flow_valid, vis, brightness,
                  T_src_tgt, np.asarray(K, np.float64), **parts)


# --------------------------------------------------------------------------- files
def pair_path(folder: str | os.PathLike, target: int, source: int) -> Path:
    """The file of pair (target, source) under a sequence folder or its ``intermediates`` folder."""
    return _folder(Path(folder)) / f"pair_{int(target):06d}_{int(source):06d}.npz"


def _folder(folder: Path) -> Path:
    return folder / FOLDER if (folder / FOLDER).is_dir() or folder.name != FOLDER else folder


def save_pair(folder: str | os.PathLike, gt: PairGT, tolerance: float = DEPTH_TOLERANCE) -> Path:
    """Write ``gt`` as ``pair_TTTTTT_SSSSSS.npz`` (compressed) into ``folder``; returns the path."""
    path = Path(folder) / f"pair_{gt.target:06d}_{gt.source:06d}.npz"
    arrays = {"flow": gt.flow.astype(np.float32), "flow_valid": gt.flow_valid, "visible": gt.visible,
              "brightness": gt.brightness.astype(np.float16), "T_src_tgt": gt.T_src_tgt, "K": gt.K,
              "frames": np.array([gt.target, gt.source], np.int64), "format_version": np.int64(FORMAT_VERSION),
              "depth_tolerance": np.float64(tolerance)}
    for name in _PARTS:
        if getattr(gt, name) is not None:
            arrays[name] = getattr(gt, name).astype(np.float16)
    np.savez_compressed(path, **arrays)
    return path


def list_pairs(folder: str | os.PathLike) -> list[tuple[int, int]]:
    """(target, source) of every pair file under a sequence folder or its ``intermediates`` folder, sorted."""
    d = _folder(Path(folder))
    if not d.is_dir():
        raise ReconError(f"{d}: no GT intermediates folder; generate the sequence with recon synth --intermediates")
    return sorted((int(m[1]), int(m[2])) for m in (_NAME.match(p.name) for p in d.iterdir()) if m)


def load_pair(folder: str | os.PathLike, target: int, source: int) -> PairGT:
    """Read pair (target, source) from a sequence folder (or its ``intermediates`` folder).

    Returns a ``PairGT`` with float32 arrays. ReconError (naming the file and the fix) when the
    file is missing, unreadable or of another format version.
    """
    path = pair_path(folder, target, source)
    if not path.is_file():
        raise ReconError(f"{path}: no GT intermediates for target {target}, source {source}; pairs are adjacent "
                         f"frames of a sequence written by recon synth --intermediates")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise ReconError(f"{path}: unreadable GT intermediates ({type(e).__name__}); regenerate the sequence with "
                         f"recon synth --intermediates") from None
    required = ("flow", "flow_valid", "visible", "brightness", "T_src_tgt", "K", "format_version")
    missing = [k for k in required if k not in data]
    if missing or int(data.get("format_version", -1)) != FORMAT_VERSION:
        why = f"lacks {', '.join(missing)}" if missing else f"format version {int(data['format_version'])}"
        raise ReconError(f"{path}: GT intermediates {why}, this recon reads version {FORMAT_VERSION}; regenerate "
                         f"the sequence with recon synth --intermediates")
    parts = {k: data[k].astype(np.float32) for k in _PARTS if k in data}
    return PairGT(int(target), int(source), data["flow"].astype(np.float32), data["flow_valid"].astype(bool),
                  data["visible"].astype(bool), data["brightness"].astype(np.float32),
                  data["T_src_tgt"].astype(np.float64), data["K"].astype(np.float64), **parts)


class PairWriter:
    """Writes both directions of every adjacent pair into ``root/intermediates`` as frames arrive.

    ``add(frame)`` takes a ``recon.synth.RenderedFrame`` rendered with ``layers=True``, in order.
    """

    def __init__(self, root: str | os.PathLike, K: np.ndarray, tolerance: float = DEPTH_TOLERANCE):
        self.dir = Path(root) / FOLDER
        self.dir.mkdir(parents=True, exist_ok=True)
        self.K, self.tolerance = np.asarray(K, np.float64), float(tolerance)
        self._prev: tuple[int, FrameLayers] | None = None
        self.count = 0

    def add(self, frame) -> None:
        cur = FrameLayers(frame.left, frame.hit.depth, frame.T_first_cam, frame.radiance, frame.specular,
                          frame.exposure)
        if self._prev is not None:
            i, prev = self._prev
            for (t, ft), (s, fs) in (((i, prev), (frame.index, cur)), ((frame.index, cur), (i, prev))):
                with writing(self.dir / f"pair_{t:06d}_{s:06d}.npz", "GT intermediates"):
                    save_pair(self.dir, pair_ground_truth(ft, fs, self.K, t, s, self.tolerance), self.tolerance)
                self.count += 1
        self._prev = (frame.index, cur)

    def summary(self) -> dict:
        """The ``sequence.json`` entry describing what was written."""
        return {"folder": FOLDER, "pairs": self.count, "format_version": FORMAT_VERSION,
                "files": "pair_TTTTTT_SSSSSS.npz, T = target, S = source frame (0-based), both directions",
                "depth_tolerance": self.tolerance, "reader": "recon.synth.intermediates.load_pair"}
