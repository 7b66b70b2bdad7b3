"""Training samples and batches: typed containers, not tuple-keyed dictionaries.

Frame offsets are the snippet's frame ids relative to the target (``0``), e.g. ``(0, -1, 1)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch


@dataclass
class Sample:
    """One snippet (no batch dimension), at the network resolution (H, W).

    images: offset -> (3, H, W) RGB in [0, 1], not colour-augmented (what the losses compare).
    images_aug: offset -> (3, H, W), colour-augmented (what the networks see).
    K: (S, 3, 3) intrinsics per pyramid scale s (resolution H/2^s x W/2^s).
    depth_gt: (1, H, W) mm, 0 where unknown, or None.
    index: position of the sample in its dataset.
    extras: name -> source offset -> tensor, what a dataset's ``SampleExtra``s add (an extension
    point: e.g. what a registered appearance or motion source of ``pipelines.sources`` reads);
    empty unless the dataset was given extras.
    """

    images: dict[int, torch.Tensor]
    images_aug: dict[int, torch.Tensor]
    K: torch.Tensor
    depth_gt: torch.Tensor | None = None
    index: int = -1
    extras: dict[str, dict[int, torch.Tensor]] = field(default_factory=dict)
    valid_mask: torch.Tensor | None = None
    """(1, H, W) float, 1 = valid pixel (the field of view, eroded by one pixel), flipped with the
    images; None: every pixel valid."""


@dataclass
class Batch:
    """A collated batch: like ``Sample`` with a leading batch dimension B.

    images / images_aug: offset -> (B, 3, H, W). K: (B, S, 3, 3). depth_gt: (B, 1, H, W) mm or None.
    index: (B,) long. extras: name -> source offset -> (B, ...), the extras every sample carried.
    """

    images: dict[int, torch.Tensor]
    images_aug: dict[int, torch.Tensor]
    K: torch.Tensor
    depth_gt: torch.Tensor | None = None
    index: torch.Tensor | None = None
    extras: dict[str, dict[int, torch.Tensor]] = field(default_factory=dict)
    valid_mask: torch.Tensor | None = None
    """(B, 1, H, W) float, 1 = valid pixel (the field-of-view mask), or None (all valid): the
    objective leaves the other pixels out of every loss term (``pipelines.objective``)."""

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
            extras={name: {k: mv(v) for k, v in per.items()} for name, per in self.extras.items()},
            valid_mask=mv(self.valid_mask),
        )


def collate(samples: list[Sample]) -> Batch:
    """Stack samples into a ``Batch`` (use as a DataLoader ``collate_fn``)."""
    offsets = list(samples[0].images)
    depth = None
    if all(s.depth_gt is not None for s in samples):
        depth = torch.stack([s.depth_gt for s in samples])
    names = set(samples[0].extras).intersection(*(s.extras for s in samples[1:]))
    return Batch(
        images={k: torch.stack([s.images[k] for s in samples]) for k in offsets},
        images_aug={k: torch.stack([s.images_aug[k] for s in samples]) for k in offsets},
        K=torch.stack([s.K for s in samples]),
        depth_gt=depth,
        index=torch.tensor([s.index for s in samples], dtype=torch.long),
        extras={n: _stack_per_offset([s.extras[n] for s in samples]) for n in sorted(names)},
        valid_mask=_stack_masks(samples),
    )


def _stack_masks(samples: list[Sample]) -> torch.Tensor | None:
    """(B, 1, H, W) of the samples' valid masks (all-ones for a sample without one); None when no
    sample has one."""
    if all(s.valid_mask is None for s in samples):
        return None
    ones = torch.ones_like(samples[0].images[0][:1])
    return torch.stack([ones if s.valid_mask is None else s.valid_mask for s in samples])


def _stack_per_offset(per_sample: list[dict[int, torch.Tensor]]) -> dict[int, torch.Tensor]:
    """offset -> tensor of every sample -> offset -> stacked (B, ...)."""
    return {k: torch.stack([x[k] for x in per_sample]) for k in per_sample[0]}
