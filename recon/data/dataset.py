"""``SnippetDataset``: training snippets (t-1, t, t+1) at the network resolution.

Neighbours are paired by frame number (``Sequence.neighbour``): the source of offset ``o`` for
target frame number ``f`` is frame number ``f + o``. A target whose neighbour is absent (the
sequence's first or last frame, or a frame missing from the files) is skipped and recorded in
``skipped_targets`` with the reason (``SkippedTarget``); ``report()`` / ``skip_notice()`` say how many and
why, once per run (``pipelines.train`` prints it and writes it to ``data.json``).

Intrinsics (``TRAINING_INTRINSICS``, ``use_training_intrinsics``): ``calibration`` trains with each
sequence's own calibration (what ``recon info`` shows); ``normalised`` with the reference's fixed
K, fx = 0.82 W, fy = 1.02 H, principal point at the centre, and no undistortion (what the
reference and its released checkpoints were trained with).

Randomness (colour jitter with probability 0.5, horizontal flip with probability 0.5) is drawn
from a ``torch.Generator`` seeded per item from ``(seed, epoch, index)`` (``numpy.random.SeedSequence``
mixes them), in this order: the colour-jitter coin, the flip coin, then the jitter parameters.
An item is therefore the same whichever worker loads it and however many workers there are;
resuming training at epoch e only needs ``set_epoch(e)`` (and the DataLoader's own generator
for the shuffling order). With ``seed=None`` the draws come from torch's global RNG instead,
which DataLoader workers seed per worker.

Oracle appearance flow (``appearance_gt=True``, for ``method.appearance: oracle``): each sample
also carries, per source offset, C = -``PairGT.lighting`` of (target, source) from the sequence's
GT intermediates (``recon synth --intermediates``; ``appearance_flow_gt``), resized with the
frames' own filter and flipped with them. Ground truth: experiments only.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from recon.data.augment import ColorJitter, hflip
from recon.data.batch import Sample
from recon.data.types import Intrinsics, Sequence
from recon.errors import ReconError
from recon.geometry import intrinsics_pyramid

AUGMENT_PROBABILITY = 0.5
TRAINING_INTRINSICS = ("calibration", "normalised")
SEQUENCE_END = "sequence end"  # the neighbour's number is outside the sequence's numbered range
MISSING_FRAME = "missing frame"  # the neighbour's number is inside the range but has no file


def use_training_intrinsics(seq: Sequence, mode: str) -> Sequence:
    """Set the camera ``seq`` is trained with and return it (a freshly opened sequence).

    mode: ``calibration`` keeps the sequence's own calibration; a SCARED keyframe that has none
    (no ``endoscope_calibration.yaml`` nor ``camera-calibration``, where the loader falls back
    to the reference's K) is refused, so a run never says ``calibration`` while training with
    the approximation. ``normalised`` replaces it by ``Intrinsics.scared_normalised`` at the
    native size, without distortion coefficients (frames are then not undistorted, as in the
    reference). ``auto`` (loaders' default) leaves the sequence as opened.
    """
    from recon.data.scared import NORMALISED_SOURCE

    if mode == "auto":
        return seq
    if mode not in TRAINING_INTRINSICS:
        raise ReconError(f"data.intrinsics {mode!r}: unknown choice; use calibration or normalised")
    if seq.calibration is None:
        raise ReconError(f"{seq.root}: sequence has no intrinsics; add an intrinsics file or set "
                         "data.intrinsics=normalised")
    if mode == "normalised":
        seq.intrinsics = Intrinsics.scared_normalised(*seq.calibration.size)
        seq.intrinsics_source = NORMALISED_SOURCE
    elif seq.intrinsics_source == NORMALISED_SOURCE:
        raise ReconError(f"{seq.root}: no calibration (endoscope_calibration.yaml or frame_data "
                         "camera-calibration) for data.intrinsics=calibration; add it or set data.intrinsics=normalised")
    return seq


@dataclass(frozen=True)
class SkippedTarget:
    """A target left out of a ``SnippetDataset``.

    sequence: its name; frame_id: its frame number; missing: the neighbours' frame numbers that
    are absent; reason: ``SEQUENCE_END`` or ``MISSING_FRAME`` (any missing neighbour inside the
    numbered range); line: ``<split file>:<line>`` when it came from a split file, else None.
    """

    sequence: str
    frame_id: int
    missing: tuple[int, ...]
    reason: str
    line: str | None = None

    def describe(self) -> str:
        where = f"{self.line} " if self.line else ""
        return f"{where}{self.sequence} frame {self.frame_id}: no frame {', '.join(map(str, self.missing))}"


class SnippetDataset(torch.utils.data.Dataset):
    """Snippets of frames numbered ``f + o`` for ``o`` in ``frame_offsets`` around targets ``f``.

    items: ``(sequence, frame position)`` or ``(sequence, frame position, split line label)``;
    targets lacking any neighbour are skipped (``skipped_targets``: ``SkippedTarget`` each). size:
    (W, H) network resolution. num_scales: K pyramid depth. augment: colour jitter
    (``images_aug`` only) and flip (images, depth and K). with_depth: also load the target's GT
    depth (mm, nearest-resized) where the sequence has it. appearance_gt: also load the oracle
    appearance flow of every source (``Sample.appearance_gt``, ``appearance_flow_gt``); every
    sequence must then have GT intermediates and the source offsets must be -1 / +1 (ReconError
    naming the sequence otherwise, at construction). motion_gt: also give the GT motion T_src_tgt
    of every source (``Sample.motion_gt``, ``gt_motion``); every sequence must have GT poses.
    """

    def __init__(self, items: Iterable[tuple], size: tuple[int, int] = (320, 256),
                 frame_offsets: tuple[int, ...] = (0, -1, 1), num_scales: int = 4, augment: bool = False,
                 with_depth: bool = False, seed: int | None = 0, appearance_gt: bool = False,
                 motion_gt: bool = False):
        if 0 not in frame_offsets:
            raise ReconError(f"frame_offsets {tuple(frame_offsets)}: must contain 0 (the target)")
        self.size = (int(size[0]), int(size[1]))
        if min(self.size) < 2 ** num_scales or self.size[0] % 2 ** (num_scales - 1) or self.size[1] % 2 ** (num_scales - 1):
            raise ReconError(f"size {self.size[0]}x{self.size[1]}: width and height must be multiples of "
                             f"{2 ** (num_scales - 1)} for {num_scales} scales; e.g. 320x256")
        self.frame_offsets = tuple(int(o) for o in frame_offsets)
        self.num_scales = int(num_scales)
        self.augment = bool(augment)
        self.with_depth = bool(with_depth)
        self.appearance_gt = bool(appearance_gt)
        self.motion_gt = bool(motion_gt)
        self._intermediates: dict[int, Path] = {}  # id(sequence) -> its GT intermediates folder
        self._poses: dict[int, np.ndarray] = {}  # id(sequence) -> its GT camera-to-world poses (N, 4, 4)
        if self.appearance_gt and any(abs(o) > 1 for o in self.frame_offsets):
            raise ReconError(f"frame_offsets {self.frame_offsets}: the oracle appearance flow (method.appearance="
                             "oracle) exists for adjacent frames only; use offsets 0, -1, 1")
        self.seed = seed
        self.epoch = 0
        self.items: list[tuple[Sequence, int]] = []
        self._positions: list[tuple[int, ...]] = []  # position of each offset's frame, per item
        self.skipped_targets: list[SkippedTarget] = []
        for item in items:
            seq, t = item[0], int(item[1])
            positions = tuple(seq.neighbour(t, o) for o in self.frame_offsets)
            if None not in positions:
                self.items.append((seq, t))
                self._positions.append(positions)
                continue
            ids = seq.frame_ids
            fid = ids[t]
            missing = tuple(fid + o for o, p in zip(self.frame_offsets, positions) if p is None)
            inside = any(ids[0] < m < ids[-1] for m in missing)
            self.skipped_targets.append(SkippedTarget(str(seq.name), fid, missing, MISSING_FRAME if inside else SEQUENCE_END,
                                              item[2] if len(item) > 2 else None))
        if not self.items:
            raise ReconError(f"no usable training snippets: {self.skip_notice() or 'no targets'}; use longer "
                             "sequences or fewer frame_offsets")
        if self.appearance_gt:  # fail before training, naming the sequence, not in a worker mid-epoch
            self._intermediates = {id(seq): intermediates_folder(seq) for seq in self.sequences}
        if self.motion_gt:
            self._poses = {id(seq): gt_poses(seq) for seq in self.sequences}
            no_depth = [seq.name for seq in self.sequences if self.with_depth and not seq.has_depth]
            if no_depth:  # the oracle motion takes its scale from the GT depth's median
                raise ReconError(f"sequence {no_depth[0]}: no GT depth for method.motion=oracle; train it on "
                                 "sequences with depth (recon synth) or with method.motion=posenet")

    @classmethod
    def from_sequences(cls, sequences: Iterable[Sequence], **kwargs) -> "SnippetDataset":
        """Every frame of every sequence as a target (those without neighbours skipped)."""
        return cls([(s, t) for s in sequences for t in range(len(s))], **kwargs)

    @classmethod
    def from_split(cls, split_file: str | Path, data_root=None, scared_root: str | Path | None = None,
                   intrinsics: str = "auto", **kwargs) -> "SnippetDataset":
        """Targets from a reference split file (``dataset3/keyframe4 390 l`` per line).

        Folders are relative to ``scared_root`` (default ``<data root>/scared``); the frame index
        is the number in the PNG name (``recon.data.scared.open_split``: a line naming a missing
        folder or frame is an error naming the line). ``intrinsics``: ``calibration``,
        ``normalised`` (``use_training_intrinsics``) or ``auto`` (the loaders' own order).
        """
        from recon.data.scared import open_split
        from recon.provenance import display_path  # labels end up in run metadata

        samples = open_split(split_file, data_root, scared_root)
        for seq in {id(s.seq): s.seq for s in samples}.values():
            use_training_intrinsics(seq, intrinsics)
        name = display_path(split_file)
        return cls([(s.seq, s.position, f"{name}:{s.entry.line_no}") for s in samples], **kwargs)

    @property
    def skipped(self) -> int:
        """How many targets were skipped (``skipped_targets`` says which and why)."""
        return len(self.skipped_targets)

    @property
    def sequences(self) -> list[Sequence]:
        """The distinct sequences the snippets come from, in first-use order."""
        return list({id(seq): seq for seq, _ in self.items}.values())

    def report(self, examples: int = 5) -> dict:
        """JSON-ready account of the targets: ``targets``, ``snippets``, ``skipped``,
        ``skipped_by_reason`` ({reason: count}), ``skipped_examples`` (up to ``examples``
        ``SkippedTarget.describe()`` lines, missing frames first)."""
        by_reason = Counter(s.reason for s in self.skipped_targets)
        first = sorted(self.skipped_targets, key=lambda s: s.reason != MISSING_FRAME)[:examples]
        return {"targets": len(self.items) + self.skipped, "snippets": len(self.items),
                "skipped": self.skipped, "skipped_by_reason": dict(sorted(by_reason.items())),
                "skipped_examples": [s.describe() for s in first]}

    def skip_notice(self) -> str | None:
        """One line saying how many targets were skipped and why, or None when none were."""
        return skip_notice(self.report())

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of ``epoch`` (call before each epoch)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def generator(self, index: int) -> torch.Generator | None:
        """The item's generator, seeded from (seed, epoch, index); None with ``seed=None``."""
        if self.seed is None:
            return None
        state = np.random.SeedSequence([int(self.seed), self.epoch, int(index)]).generate_state(2, dtype=np.uint32)
        return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))

    def __getitem__(self, index: int) -> Sample:
        seq, _ = self.items[index]
        positions = dict(zip(self.frame_offsets, self._positions[index]))
        g = self.generator(index)
        do_color = self.augment and float(torch.rand(1, generator=g)) < AUGMENT_PROBABILITY
        do_flip = self.augment and float(torch.rand(1, generator=g)) < AUGMENT_PROBABILITY
        jitter = ColorJitter.sample(g) if do_color else None

        images, depth, K = {}, None, None
        for o in self.frame_offsets:
            frame = seq.frame(positions[o], size=self.size, with_depth=(o == 0 and self.with_depth))
            img = torch.from_numpy(np.ascontiguousarray(frame.image)).permute(2, 0, 1).contiguous()
            images[o] = hflip(img) if do_flip else img
            if o == 0:
                K = frame.intrinsics.flipped_horizontally() if do_flip else frame.intrinsics
                if frame.depth is not None:
                    d = torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32))[None]
                    depth = hflip(d) if do_flip else d
        images_aug = {o: jitter(v) for o, v in images.items()} if jitter else dict(images)
        K_full = torch.as_tensor(K.K, dtype=torch.float32)
        Ks = torch.stack(intrinsics_pyramid(K_full, self.num_scales))
        appearance = None
        if self.appearance_gt:
            folder, appearance = self._intermediates[id(seq)], {}
            for o in (o for o in self.frame_offsets if o != 0):
                C = torch.from_numpy(appearance_flow_gt(folder, seq, positions[0], positions[o], self.size))
                appearance[o] = hflip(C) if do_flip else C  # a per-pixel image, not a flow: mirroring is all
        motion = None
        if self.motion_gt:
            poses = self._poses[id(seq)]
            motion = {o: torch.from_numpy(gt_motion(poses[positions[0]], poses[positions[o]], do_flip))
                      for o in self.frame_offsets if o != 0}
        return Sample(images=images, images_aug=images_aug, K=Ks, depth_gt=depth, index=index,
                      appearance_gt=appearance, motion_gt=motion)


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
    from recon.synth.intermediates import FOLDER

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
    from recon.data.images import resize_image
    from recon.synth.intermediates import load_pair, pair_path

    t, s = seq.frame_ids[target] - 1, seq.frame_ids[source] - 1
    lighting = load_pair(folder, t, s).lighting
    if lighting is None:
        raise ReconError(f"{pair_path(folder, t, s)}: no exposure/specular/shading parts for the oracle appearance "
                         "flow; regenerate the sequence with `recon synth --intermediates`")
    C = -lighting
    if (C.shape[2], C.shape[1]) != tuple(size):
        C = resize_image(np.ascontiguousarray(C.transpose(1, 2, 0)), size).transpose(2, 0, 1)
    return np.ascontiguousarray(C, dtype=np.float32)


def skip_notice(report: dict) -> str | None:
    """One line from a ``report()`` (or ``data_report``): how many targets were skipped and why."""
    if not report["skipped"]:
        return None
    why = {SEQUENCE_END: "at a sequence end", MISSING_FRAME: "next to a missing frame"}
    parts = ", ".join(f"{n} {why.get(r, r)}" for r, n in report["skipped_by_reason"].items())
    eg = f" (e.g. {report['skipped_examples'][0]})" if report["skipped_examples"] else ""
    return f"{report['skipped']} of {report['targets']} training targets skipped, a neighbour frame is absent: {parts}{eg}"


def data_report(datasets: list[SnippetDataset], intrinsics: str, examples: int = 5) -> dict:
    """The training data of a run, for its metadata: the counts of ``report()`` summed over
    ``datasets``, the ``intrinsics`` choice and each sequence's ``intrinsics_source``."""
    reports = [d.report(examples) for d in datasets]
    by_reason: Counter = Counter()
    for r in reports:
        by_reason.update(r["skipped_by_reason"])
    sources = {str(seq.name): seq.intrinsics_source for d in datasets for seq in d.sequences}
    return {"targets": sum(r["targets"] for r in reports), "snippets": sum(r["snippets"] for r in reports),
            "skipped": sum(r["skipped"] for r in reports), "skipped_by_reason": dict(sorted(by_reason.items())),
            "skipped_examples": [e for r in reports for e in r["skipped_examples"]][:examples],
            "intrinsics": intrinsics, "intrinsics_sources": sources}
