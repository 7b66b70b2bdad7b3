"""Typed containers that flow through the pipelines: ``Intrinsics``, ``Frame``, ``Sequence``.

Units: depth in millimetres, poses camera-to-world (``T_world_cam``) in millimetres, images RGB
float32 in [0, 1]. Invalid GT depth is 0 (``Frame.depth_valid`` gives the mask).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of images of ``width x height`` pixels (pixel-centre coordinates)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera with the image resized to ``width x height``.

        Multiplicative convention (``fx * W'/W``, ``cx * W'/W``), as the normalised SCARED
        intrinsics; see ``recon.geometry``.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height))

    def flipped_horizontally(self) -> "Intrinsics":
        """Intrinsics after mirroring the image left-right: pixel u -> W - 1 - u."""
        return replace(self, cx=self.width - 1 - self.cx)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "Intrinsics":
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def scared_normalised(cls, width: int, height: int) -> "Intrinsics":
        """The reference's fixed approximation: fx = 0.82 W, fy = 1.02 H, principal point at the centre."""
        return cls(0.82 * width, 1.02 * height, 0.5 * width, 0.5 * height, int(width), int(height))

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


@dataclass
class Frame:
    """One frame of a sequence.

    image: (H, W, 3) float32 RGB in [0, 1]. depth: (H, W) float32 mm, 0 where unknown.
    T_world_cam: (4, 4) float64 camera-to-world, mm.
    """

    index: int
    image: np.ndarray
    intrinsics: Intrinsics
    depth: np.ndarray | None = None
    T_world_cam: np.ndarray | None = None

    @property
    def depth_valid(self) -> np.ndarray | None:
        """(H, W) bool mask of known GT depth, or None without GT."""
        if self.depth is None:
            return None
        return np.isfinite(self.depth) & (self.depth > 0)


class Sequence(abc.ABC):
    """An ordered, lazily loaded endoscopic sequence.

    Subclasses implement ``__len__`` and ``_load_image`` (and, where the data has them,
    ``_load_depth`` / ``_load_pose``). Frames are read on access, so iterating a sequence of
    any length keeps memory flat.
    """

    name: str
    intrinsics: Intrinsics  # at the native resolution
    root: Path | None = None
    gt_mesh_path: Path | None = None

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def _load_image(self, i: int) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] at the native resolution."""

    def _load_depth(self, i: int) -> np.ndarray | None:
        """(H, W) float32 mm at the native resolution, 0 where unknown; None without GT."""
        return None

    def _load_pose(self, i: int) -> np.ndarray | None:
        """(4, 4) camera-to-world in mm, or None without GT."""
        return None

    def stereo_rig(self) -> "StereoRig | None":  # noqa: F821 (recon.stereo is imported only where needed)
        """The calibrated stereo rig (``recon.stereo.StereoRig``) at the native resolution, when
        the sequence has both a right view and its calibration; else None."""
        return None

    def _load_right_image(self, i: int) -> np.ndarray | None:
        """Right view of frame i: (H, W, 3) float32 RGB in [0, 1], native resolution, raw
        (distorted, unrectified); None without a right view."""
        return None

    @property
    def has_depth(self) -> bool:
        return False

    @property
    def has_poses(self) -> bool:
        return False

    def frame(self, i: int, size: tuple[int, int] | None = None, with_depth: bool = True) -> Frame:
        """Frame ``i``; with ``size = (W, H)`` image and depth are resized and K rescaled."""
        from recon.data.images import resize_depth, resize_image  # local: keeps import light

        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for {self.name} ({n} frames)")
        i = i % n
        image = self._load_image(i)
        depth = self._load_depth(i) if (with_depth and self.has_depth) else None
        K = self.intrinsics
        if size is not None and tuple(size) != (image.shape[1], image.shape[0]):
            image = resize_image(image, size)
            if depth is not None:
                depth = resize_depth(depth, size)
            K = K.scaled(*size)
        return Frame(index=i, image=image, intrinsics=K, depth=depth,
                     T_world_cam=self._load_pose(i) if self.has_poses else None)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    def poses(self) -> np.ndarray | None:
        """All GT camera-to-world poses (N, 4, 4), or None."""
        if not self.has_poses:
            return None
        return np.stack([self._load_pose(i) for i in range(len(self))])

    def summary(self) -> dict:
        return {
            "name": self.name,
            "root": str(self.root) if self.root else None,
            "frames": len(self),
            "intrinsics": self.intrinsics.to_dict(),
            "gt_depth": self.has_depth,
            "gt_poses": self.has_poses,
            "gt_mesh": str(self.gt_mesh_path) if self.gt_mesh_path else None,
        }
