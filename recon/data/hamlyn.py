"""Hamlyn rectified sequences, as distributed with Endo-Depth-and-Motion.

Layout: ``rectifiedNN/color/%010d.jpg`` (``frame_ids`` are these numbers), ``rectifiedNN/depth/%010d.png`` (uint16, mm, from
stereo; optional; float ``.tiff`` in mm also accepted), ``rectifiedNN/intrinsics.txt`` (3x3 or 4x4). Depth under 1 mm or over
300 mm is invalid (set to 0), as in that dataset's evaluation. No GT poses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon.data.folder import ImageFileSequence, list_images
from recon.data.images import check_depth_values
from recon.data.intrinsics import resolve_intrinsics
from recon.data.types import Intrinsics
from recon.errors import ReconError

MIN_VALID_MM = 1.0
MAX_VALID_MM = 300.0


class HamlynSequence(ImageFileSequence):
    layout = "hamlyn"

    def __init__(self, folder: str | Path, intrinsics: str | Intrinsics | None = None, undistort: bool = True):
        """intrinsics: a spec (``recon.data.intrinsics.parse_intrinsics``) replacing intrinsics.txt."""
        folder = Path(folder)
        self.root, self.undistort = folder, undistort
        self.name = folder.name
        self.files = list_images(folder / "color")
        # frames are numbered by their names (%010d.jpg), so a missing file is a gap, not a step
        numbers = [int(f.stem) if f.stem.isdigit() else -1 for f in self.files]
        numbered = numbers[0] >= 0 and all(b > a for a, b in zip(numbers, numbers[1:]))
        self.frame_ids = numbers if numbered else range(len(self.files))
        w, h = self._init_frames(f"{folder / 'color'}: empty folder (no *.jpg / *.png frames); "
                                 "copy the rectified colour frames there")
        k_path = folder / "intrinsics.txt"
        self.intrinsics, self.intrinsics_source = resolve_intrinsics(
            intrinsics, folder, ("intrinsics.txt",), w, h,
            f"{k_path}: intrinsics file missing; copy intrinsics.txt (3x3 or 4x4 K) from the rectified Hamlyn "
            "release into the sequence folder, or pass --intrinsics")
        depth_dir = folder / "depth"
        self._depth_dir = depth_dir if depth_dir.is_dir() and any(depth_dir.iterdir()) else None

    @property
    def has_depth(self) -> bool:
        return self._depth_dir is not None

    def _depth_path(self, i: int) -> Path:
        """``depth/<stem>.png`` (uint16 mm), or ``<stem>.tiff`` (float mm) where only that exists."""
        png = self._depth_dir / (self.files[i].stem + ".png")
        tiff = self._depth_dir / (self.files[i].stem + ".tiff")
        return tiff if not png.is_file() and tiff.is_file() else png

    def _load_depth(self, i: int) -> np.ndarray | None:
        """(H, W) float32 mm; pixels outside [1, 300] mm are 0 (unknown)."""
        import cv2

        if self._depth_dir is None:
            return None
        p = self._depth_path(i)
        if not p.is_file():
            raise ReconError(f"{p}: GT depth file missing for {self.files[i].name}; restore it or remove "
                             "the depth/ folder")
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ReconError(f"{p}: cannot decode depth image (corrupt or truncated?); restore the file")
        if raw.ndim != 2:
            raise ReconError(f"{p}: depth must be a single-channel image (uint16 mm), got {raw.shape[2]} channels")
        if (raw.shape[1], raw.shape[0]) != self._size:
            raise ReconError(f"{p}: depth is {raw.shape[1]}x{raw.shape[0]} but the frames are "
                             f"{self._size[0]}x{self._size[1]}; use the depth of the rectified frames")
        depth = check_depth_values(raw.astype(np.float32), p)  # float depth files could hold NaN/inf
        depth[(depth < MIN_VALID_MM) | (depth > MAX_VALID_MM)] = 0.0
        return depth
