"""The ground-truth bounds of the ablation experiment, as training sources and dataset extras.

Registered into the product's extension points when imported (a config names this module in
``plugins``; ``research.experiment`` imports it):

* ``method.appearance: oracle``: C = minus the GT noise-free brightness change of target 0 vs each
  source (``recon.synth.intermediates``: exposure + specular + shading, 0 where not GT-visible),
  at full resolution for every scale, multiplied by OFNet's V as AFNet's C is. The bound of what
  calibration can buy. Needs training sequences written by ``recon synth --intermediates``.
* ``method.motion: oracle``: the GT camera motion of the training sequences up to scale, its
  translation brought to DepthNet's units per sample by the median depth ratio
  (``recon.geometry.median_depth_ratio``, differentiated, so the warp is exactly invariant to
  DepthNet's scale and the data term cannot move it: detached, the scale drifted to the disparity
  sigmoid's far end in a first run; a metric motion would ask one network to know each scene's
  absolute scale from one image). Takes PoseNet out of the question.

Both read ground truth: experiments only, never a model to ship. The samples carry the GT as
``Sample.extras["appearance_gt"]`` (source offset -> (3, H, W) C, flipped with the images) and
``Sample.extras["motion_gt"]`` (source offset -> (4, 4) float64 T_src_tgt in mm, mirrored).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipelines import sources
from recon import geometry
from recon import losses as L
from recon.training.augment import hflip
from recon.training.batch import Batch
from recon.data.images import resize_image
from recon.data.types import Sequence
from recon.errors import ReconError
from recon.synth.intermediates import FOLDER, load_pair, pair_path
from nets.decoders import NUM_SCALES

APPEARANCE = "appearance_gt"
MOTION = "motion_gt"


MIRROR_X = np.diag([-1.0, 1.0, 1.0, 1.0])


def gt_motion(T_world_target: np.ndarray, T_world_source: np.ndarray, flipped: bool = False) -> np.ndarray:
    """T_src_tgt = inv(T_world_source) T_world_target (4, 4) float64, the motion PoseNet estimates
    (target-camera points into the source camera), from camera-to-world poses. flipped: the frames
    were mirrored left-right (``hflip``), which mirrors the cameras' x axis: M T M, M = diag(-1, 1, 1, 1)."""
    T = np.linalg.inv(np.asarray(T_world_source, np.float64)) @ np.asarray(T_world_target, np.float64)
    return MIRROR_X @ T @ MIRROR_X if flipped else T


def gt_poses(seq: Sequence) -> np.ndarray:
    """The GT camera-to-world poses (N, 4, 4) mm of ``seq`` for ``method.motion: oracle``; ReconError
    naming the sequence and the fix when it has none."""
    poses = seq.poses() if getattr(seq, "has_poses", False) else None
    if poses is None:
        raise ReconError(f"sequence {seq.name}: no GT poses for method.motion=oracle; train it on sequences "
                         "with poses (recon synth, SCARED keyframes) or with method.motion=posenet")
    return poses


def intermediates_folder(seq: Sequence) -> Path:
    """The GT intermediates folder of ``seq`` (``sequence.json``'s ``intermediates`` entry, as
    ``recon synth --intermediates`` writes it), for the oracle appearance flow.

    ReconError naming the sequence and the fix when it has none, or when its frames cannot match
    the files (the right view, or frames undistorted by the loader).
    """
    meta = getattr(seq, "generator", None)
    entry = meta.get("intermediates") if isinstance(meta, dict) else None
    folder = Path(seq.root) / str(entry.get("folder", FOLDER)) if (entry and seq.root is not None) else None
    if folder is None or not folder.is_dir():
        raise ReconError(f"sequence {seq.name}: no GT intermediates for method.appearance=oracle; regenerate it "
                         "with `recon synth --intermediates`, or train a variant without the oracle "
                         "(method.appearance=afnet)")
    if getattr(seq, "side", "l") != "l" or seq.undistorting:
        raise ReconError(f"sequence {seq.name}: the GT intermediates describe the raw left view; train the oracle "
                         "on the left view without undistortion")
    return folder


def appearance_flow_gt(folder: Path, seq: Sequence, target: int, source: int, size: tuple[int, int]) -> np.ndarray:
    """Oracle appearance flow C = -lighting (``recon.synth.intermediates.PairGT.lighting``: exposure
    + specular + shading, the noise-free brightness change, 0 where the source does not see the
    pixel) of positions ``target`` vs ``source`` of ``seq``; ``calibrate_brightness(I_t, C, V)``
    then removes the lighting change an ideal AFNet could learn (not the sensor noise).

    folder: ``intermediates_folder(seq)``; size: (W, H). Returns (3, H, W) float32, RGB units.
    The pair files number frames from 0, the synthetic trees' file names (``frame_ids``) from 1.
    A network size other than the files' is resized with the frames' filter
    (``recon.data.images.resize_image``: area when shrinking, else bilinear): a linear filter, so
    the resized C is the resized frames' brightness change up to resampling.
    """
    t, s = seq.frame_ids[target] - 1, seq.frame_ids[source] - 1
    lighting = load_pair(folder, t, s).lighting
    if lighting is None:
        raise ReconError(f"{pair_path(folder, t, s)}: no exposure/specular/shading parts for the oracle appearance "
                         "flow; regenerate the sequence with `recon synth --intermediates`")
    C = -lighting
    if (C.shape[2], C.shape[1]) != tuple(size):
        C = resize_image(np.ascontiguousarray(C.transpose(1, 2, 0)), size).transpose(2, 0, 1)
    return np.ascontiguousarray(C, dtype=np.float32)


@dataclass(frozen=True)
class AppearanceExtra:
    """``SampleExtra`` giving every source's oracle C (``appearance_flow_gt``)."""

    name: str = APPEARANCE

    def check(self, dataset) -> None:
        if any(abs(o) > 1 for o in dataset.frame_offsets):
            raise ReconError(f"frame_offsets {dataset.frame_offsets}: the oracle appearance flow (method.appearance="
                             "oracle) exists for adjacent frames only; use offsets 0, -1, 1")
        for seq in dataset.sequences:
            intermediates_folder(seq)

    def load(self, seq: Sequence, positions: dict[int, int], size: tuple[int, int], flipped: bool) -> dict[int, torch.Tensor]:
        folder, out = intermediates_folder(seq), {}
        for o in (o for o in positions if o != 0):
            C = torch.from_numpy(appearance_flow_gt(folder, seq, positions[0], positions[o], size))
            out[o] = hflip(C) if flipped else C  # a per-pixel image, not a flow: mirroring is all
        return out


@dataclass(frozen=True)
class MotionExtra:
    """``SampleExtra`` giving every source's GT motion T_src_tgt (``gt_motion``), mm."""

    name: str = MOTION

    def check(self, dataset) -> None:
        for seq in dataset.sequences:
            gt_poses(seq)
        no_depth = [seq.name for seq in dataset.sequences if dataset.with_depth and not seq.has_depth]
        if no_depth:  # the oracle motion takes its scale from the GT depth's median
            raise ReconError(f"sequence {no_depth[0]}: no GT depth for method.motion=oracle; train it on "
                             "sequences with depth (recon synth) or with method.motion=posenet")

    def load(self, seq: Sequence, positions: dict[int, int], size: tuple[int, int], flipped: bool) -> dict[int, torch.Tensor]:
        poses = gt_poses(seq)
        return {o: torch.from_numpy(gt_motion(poses[positions[0]], poses[positions[o]], flipped))
                for o in positions if o != 0}


APPEARANCE_EXTRA = AppearanceExtra()
MOTION_EXTRA = MotionExtra()


def oracle_appearance(batch: Batch, o: int, tgt: torch.Tensor, V: torch.Tensor):
    """The batch's GT C of source ``o`` (B,3,H,W), full resolution, used at every scale as AFNet's
    upsampled C is -> ([C] per scale, [calibrate_brightness(tgt, C, V)] per scale). No network, no
    gradient; V multiplies C as it does AFNet's."""
    gt = batch.extras.get(APPEARANCE)
    if gt is None or o not in gt:
        raise ValueError("method.appearance=oracle needs batches with appearance_gt of every source "
                         "(SnippetDataset(extras=[research.oracles.APPEARANCE_EXTRA]))")
    C = gt[o].to(tgt.dtype)
    refined = L.calibrate_brightness(tgt, C, V)
    return [C] * NUM_SCALES, [refined] * NUM_SCALES


def oracle_motion(batch: Batch, o: int, depth0: torch.Tensor | None) -> torch.Tensor:
    """The batch's GT motion T_src_tgt of source ``o`` (B,4,4) float32 with its translation times
    median(depth0) / median(GT depth) over each target's GT-valid pixels (see the module docstring)."""
    gt = batch.extras.get(MOTION)
    if gt is None or o not in gt or batch.depth_gt is None or depth0 is None:
        raise ValueError("method.motion=oracle needs batches with motion_gt of every source and depth_gt "
                         "(SnippetDataset(extras=[research.oracles.MOTION_EXTRA], with_depth=True))")
    M = gt[o].to(torch.float32)
    t = M[:, :3, 3:] * geometry.median_depth_ratio(depth0, batch.depth_gt)[:, None, None]
    return torch.cat([torch.cat([M[:, :3, :3], t], dim=2), M[:, 3:]], dim=1)


sources.register_appearance("oracle", sources.AppearanceSource(oracle_appearance, extras=(APPEARANCE_EXTRA,)))
sources.register_motion("oracle", sources.MotionSource(oracle_motion, extras=(MOTION_EXTRA,), needs_depth=True))
