"""Training samples and batches: typed containers, not tuple-keyed dictionaries.

Frame offsets are the snippet's frame ids relative to the target (``0``), e.g. ``(0, -1, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch


@dataclass
class Sample:
    """One snippet (no batch dimension), at the network resolution (H, W).

    images: offset -> (3, H, W) RGB in [0, 1], not colour-augmented (what the losses compare).
    images_aug: offset -> (3, H, W), colour-augmented (what the networks see).
    K: (S, 3, 3) intrinsics per pyramid scale s (resolution H/2^s x W/2^s).
    depth_gt: (1, H, W) mm, 0 where unknown, or None.
    index: position of the sample in its dataset.
    appearance_gt: source offset -> (3, H, W) the oracle appearance flow C of target 0 vs that
    source (minus the GT noise-free brightness change, RGB units in [-1, 1], 0 where the source
    does not see the target pixel), flipped with the images; None unless the dataset was asked
    for it (``SnippetDataset(appearance_gt=True)``, for ``method.appearance: oracle``).
    motion_gt: source offset -> (4, 4) float64 the GT motion T_src_tgt (target-camera points into
    that source's camera, mm), mirrored with the images; None unless asked for
    (``SnippetDataset(motion_gt=True)``, for ``method.motion: oracle``).
    """

    images: dict[int, torch.Tensor]
    images_aug: dict[int, torch.Tensor]
    K: torch.Tensor
    depth_gt: torch.Tensor | None = None
    index: int = -1
    appearance_gt: dict[int, torch.Tensor] | None = None
    motion_gt: dict[int, torch.Tensor] | None = None


@dataclass
class Batch:
    """A collated batch: like ``Sample`` with a leading batch dimension B.

    images / images_aug: offset -> (B, 3, H, W). K: (B, S, 3, 3). depth_gt: (B, 1, H, W) mm or None.
    index: (B,) long. appearance_gt: source offset -> (B, 3, H, W) oracle C, or None. motion_gt:
    source offset -> (B, 4, 4) GT T_src_tgt (mm), or None.
    """

    images: dict[int, torch.Tensor]
    images_aug: dict[int, torch.Tensor]
    K: torch.Tensor
    depth_gt: torch.Tensor | None = None
    index: torch.Tensor | None = None
    appearance_gt: dict[int, torch.Tensor] | None = None
    motion_gt: dict[int, torch.Tensor] | None = None
    valid_mask: torch.Tensor | None = None
    """(B, 1, H, W) float, 1 = valid pixel (the field-of-view mask), or None (all valid): the
    objective leaves the other pixels out of every loss term (``pipelines.model``)."""

    @property
    def target(self) -> torch.Tensor:
        """(B, 3, H, W) the unaugmented target frame."""
        return self.images[0]

    @property
    def source_offsets(self) -> list[int]:
        return [k for k in self.images if k != 0]

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the full-resolution images."""
        return tuple(self.images[0].shape[-2:])

    def __len__(self) -> int:
        return self.images[0].shape[0]

    def to(self, device, non_blocking: bool = False) -> "Batch":
        def mv(x):
            return None if x is None else x.to(device, non_blocking=non_blocking)

        return replace(
            self,
            images={k: mv(v) for k, v in self.images.items()},
            images_aug={k: mv(v) for k, v in self.images_aug.items()},
            K=mv(self.K),
            depth_gt=mv(self.depth_gt),
            index=mv(self.index),
            appearance_gt=None if self.appearance_gt is None else {k: mv(v) for k, v in self.appearance_gt.items()},
            motion_gt=None if self.motion_gt is None else {k: mv(v) for k, v in self.motion_gt.items()},
            valid_mask=mv(self.valid_mask),
        )


def collate(samples: list[Sample]) -> Batch:
    """Stack samples into a ``Batch`` (use as a DataLoader ``collate_fn``)."""
    offsets = list(samples[0].images)
    depth = None
    if all(s.depth_gt is not None for s in samples):
        depth = torch.stack([s.depth_gt for s in samples])
    appearance = _stack_per_offset([s.appearance_gt for s in samples])
    return Batch(
        images={k: torch.stack([s.images[k] for s in samples]) for k in offsets},
        images_aug={k: torch.stack([s.images_aug[k] for s in samples]) for k in offsets},
        K=torch.stack([s.K for s in samples]),
        depth_gt=depth,
        index=torch.tensor([s.index for s in samples], dtype=torch.long),
        appearance_gt=appearance,
        motion_gt=_stack_per_offset([s.motion_gt for s in samples]),
    )


def _stack_per_offset(per_sample: list[dict[int, torch.Tensor] | None]) -> dict[int, torch.Tensor] | None:
    """offset -> tensor of every sample -> offset -> stacked (B, ...); None unless all samples have it."""
    if not per_sample or any(x is None for x in per_sample):
        return None
    return {k: torch.stack([x[k] for x in per_sample]) for k in per_sample[0]}
