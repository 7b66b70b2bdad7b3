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

Extras (``extras``, ``SampleExtra``): an extension point for code that trains with more than the
frames (an experiment's ground-truth inputs, say). Each extra checks the dataset once at
construction and adds, per sample, a tensor per source offset under its name
(``Sample.extras``), mirrored with the frames when they are flipped.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Protocol

import numpy as np
import torch

from recon.data.scared import NORMALISED_SOURCE, open_split
from recon.data.types import Intrinsics, Sequence
from recon.errors import ReconError
from recon.geometry import intrinsics_pyramid
from recon.losses import erode_mask
from recon.training.augment import ColorJitter, hflip
from recon.training.batch import Sample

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


class SampleExtra(Protocol):
    """What a dataset can carry besides the frames (``SnippetDataset(extras=...)``).

    ``name``: the key in ``Sample.extras``. ``check(dataset)``: called once at construction,
    raises ReconError naming the sequence and the fix when the data cannot provide it.
    ``load(seq, positions, size, flipped)``: per source offset (positions: offset -> frame
    position in ``seq``; size: (W, H)) a tensor, mirrored left-right when ``flipped``.
    """

    name: str

    def check(self, dataset: "SnippetDataset") -> None: ...

    def load(self, seq: Sequence, positions: dict[int, int], size: tuple[int, int],
             flipped: bool) -> dict[int, torch.Tensor]: ...


class SnippetDataset(torch.utils.data.Dataset):
    """Snippets of frames numbered ``f + o`` for ``o`` in ``frame_offsets`` around targets ``f``.

    items: ``(sequence, frame position)`` or ``(sequence, frame position, split line label)``;
    targets lacking any neighbour are skipped (``skipped_targets``: ``SkippedTarget`` each). size:
    (W, H) network resolution. num_scales: K pyramid depth. augment: colour jitter
    (``images_aug`` only) and flip (images, depth and K). with_depth: also load the target's GT
    depth (mm, nearest-resized) where the sequence has it. extras: ``SampleExtra``s whose
    tensors each sample also carries (``Sample.extras``), checked at construction. masks: a
    function sequence -> its field of view ((H, W) bool at ``size``, True = valid) or None (all
    valid), called once per sequence; masked pixels are set to 0 in every image and the sample's
    ``valid_mask`` (eroded by one pixel: no 3x3 SSIM window reaches them) keeps them out of every
    loss term.
    """

    def __init__(self, items: Iterable[tuple], size: tuple[int, int] = (320, 256),
                 frame_offsets: tuple[int, ...] = (0, -1, 1), num_scales: int = 4, augment: bool = False,
                 with_depth: bool = False, seed: int | None = 0, extras: Iterable[SampleExtra] = (),
                 masks: Callable[[Sequence], np.ndarray | None] | None = None):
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
        self.extras = tuple(extras)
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
        for extra in self.extras:  # fail before training, naming the sequence, not in a worker mid-epoch
            extra.check(self)
        self._masks: list[torch.Tensor] = []  # per distinct masked sequence: (1, H, W) float, eroded
        self._mask_of: list[int] = [-1] * len(self.items)  # per item: index into _masks, -1 = all valid
        if masks is not None:
            for seq in self.sequences:
                m = masks(seq)
                if m is None or bool(np.all(m)):
                    continue
                if tuple(m.shape) != (self.size[1], self.size[0]):
                    raise ReconError(f"sequence {seq.name}: field-of-view mask of {m.shape[1]}x{m.shape[0]} for "
                                     f"training at {self.size[0]}x{self.size[1]}; give the mask at the training size")
                self._masks.append(torch.from_numpy(np.ascontiguousarray(m, np.float32))[None])
                k = len(self._masks) - 1
                self._mask_of = [k if s is seq else j for (s, _), j in zip(self.items, self._mask_of)]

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
        extras = {e.name: e.load(seq, positions, self.size, do_flip) for e in self.extras}
        valid = None
        if self._mask_of[index] >= 0:
            m = self._masks[self._mask_of[index]]
            m = hflip(m) if do_flip else m
            images = {o: v * m for o, v in images.items()}
            images_aug = {o: v * m for o, v in images_aug.items()}
            valid = erode_mask(m[None])[0]
        return Sample(images=images, images_aug=images_aug, K=Ks, depth_gt=depth, index=index, extras=extras,
                      valid_mask=valid)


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
