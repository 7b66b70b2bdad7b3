"""``SnippetDataset``: training snippets (t-1, t, t+1) at the network resolution.

Randomness (colour jitter with probability 0.5, horizontal flip with probability 0.5) is drawn
from a ``torch.Generator`` seeded per item from ``(seed, epoch, index)`` (``numpy.random.SeedSequence``
mixes them), in this order: the colour-jitter coin, the flip coin, then the jitter parameters.
An item is therefore the same whichever worker loads it and however many workers there are;
resuming training at epoch e only needs ``set_epoch(e)`` (and the DataLoader's own generator
for the shuffling order). With ``seed=None`` the draws come from torch's global RNG instead,
which DataLoader workers seed per worker.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from recon.data.augment import ColorJitter, hflip
from recon.data.batch import Sample
from recon.data.types import Sequence
from recon.errors import ReconError
from recon.geometry import intrinsics_pyramid

AUGMENT_PROBABILITY = 0.5


class SnippetDataset(torch.utils.data.Dataset):
    """Snippets of frames ``t + o`` for ``o`` in ``frame_offsets`` around targets ``t``.

    items: ``(sequence, frame position)`` pairs; targets lacking any neighbour are skipped
    (their number is ``skipped``). size: (W, H) network resolution. num_scales: K pyramid depth.
    augment: colour jitter (``images_aug`` only) and flip (images, depth and K). with_depth: also
    load the target's GT depth (mm, nearest-resized) where the sequence has it.
    """

    def __init__(self, items: Iterable[tuple[Sequence, int]], size: tuple[int, int] = (320, 256),
                 frame_offsets: tuple[int, ...] = (0, -1, 1), num_scales: int = 4, augment: bool = False,
                 with_depth: bool = False, seed: int | None = 0):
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
        self.seed = seed
        self.epoch = 0
        self.items: list[tuple[Sequence, int]] = []
        self.skipped = 0
        for seq, t in items:
            if all(0 <= t + o < len(seq) for o in self.frame_offsets):
                self.items.append((seq, int(t)))
            else:
                self.skipped += 1
        if not self.items:
            raise ReconError(f"no usable training snippets ({self.skipped} targets lack neighbours at offsets "
                             f"{self.frame_offsets}); use longer sequences")

    @classmethod
    def from_sequences(cls, sequences: Iterable[Sequence], **kwargs) -> "SnippetDataset":
        """Every frame of every sequence as a target (boundary frames skipped)."""
        return cls([(s, t) for s in sequences for t in range(len(s))], **kwargs)

    @classmethod
    def from_split(cls, split_file: str | Path, data_root=None, scared_root: str | Path | None = None,
                   intrinsics: str = "auto", **kwargs) -> "SnippetDataset":
        """Targets from a reference split file (``dataset3/keyframe4 390 l`` per line).

        Folders are relative to ``scared_root`` (default ``<data root>/scared``); the frame index
        is the number in the PNG name. ``intrinsics`` is passed to the SCARED loaders.
        """
        from recon.data import _require_root, detect_layout, resolve_data_root, resolve_scared_folder
        from recon.data.scared import ScaredDownloadSequence, ScaredSequence
        from recon.data.splits import read_split

        entries = read_split(split_file)
        if scared_root is None:
            root = resolve_data_root(data_root)
            _require_root(root)
            scared_root = root / "scared"
        scared_root = Path(scared_root)
        if not scared_root.is_dir():
            raise ReconError(f"{scared_root}: SCARED root not found; pass --data-root (with a scared/ folder) "
                             "or the SCARED root itself")
        cache: dict[tuple[str, str], tuple[Sequence, dict[int, int]]] = {}
        items = []
        for e in entries:
            key = (e.folder, e.side)
            if key not in cache:
                folder = resolve_scared_folder(scared_root, e.folder)
                loader = ScaredDownloadSequence if detect_layout(folder) == "scared-download" else ScaredSequence
                seq = loader(folder, side=e.side, intrinsics=intrinsics)
                cache[key] = (seq, {fid: i for i, fid in enumerate(seq.frame_ids)})
            seq, position = cache[key]
            if e.frame_id not in position:
                raise ReconError(f"{split_file}: frame {e.frame_id} of {e.folder} ({e.side}) not found "
                                 f"(frames {seq.frame_ids[0]}..{seq.frame_ids[-1]}); fix the split file")
            items.append((seq, position[e.frame_id]))
        return cls(items, **kwargs)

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
        seq, t = self.items[index]
        g = self.generator(index)
        do_color = self.augment and float(torch.rand(1, generator=g)) < AUGMENT_PROBABILITY
        do_flip = self.augment and float(torch.rand(1, generator=g)) < AUGMENT_PROBABILITY
        jitter = ColorJitter.sample(g) if do_color else None

        images, depth, K = {}, None, None
        for o in self.frame_offsets:
            frame = seq.frame(t + o, size=self.size, with_depth=(o == 0 and self.with_depth))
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
        return Sample(images=images, images_aug=images_aug, K=Ks, depth_gt=depth, index=index)
