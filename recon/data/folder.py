"""Plain image folders (``*.png`` / ``*.jpg`` / ``*.bmp`` frames + an intrinsics file) and shared helpers.

Intrinsics of a folder, in order of preference: the ``intrinsics`` argument (``--intrinsics``),
else ``intrinsics.json``, ``intrinsics.txt``, ``K.txt``, ``intrinsics.yaml``, ``intrinsics.yml``,
``intrinsics.xml`` in the folder (formats: ``recon.data.intrinsics``; a file that states no
resolution is taken to be for the frames read).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from recon.data.images import check_frame_size, read_rgb
from recon.data.intrinsics import (check_K, find_intrinsics_file, read_intrinsics_file, read_json,
                                   read_matrix_file, resolve_intrinsics)
from recon.data.types import Intrinsics, Sequence
from recon.errors import ReconError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
INTRINSICS_FILES = ("intrinsics.json", "intrinsics.txt", "K.txt", "intrinsics.yaml", "intrinsics.yml",
                    "intrinsics.xml")

# older names of the parsers, now in recon.data.intrinsics
read_intrinsics_json = read_json
__all__ = ["check_K", "read_intrinsics_file", "read_intrinsics_json", "read_matrix_file", "list_images",
           "natural_key", "find_intrinsics", "ImageFileSequence", "FolderSequence", "IMAGE_SUFFIXES"]


def natural_key(path: Path) -> list:
    """Sort key: ``frame2.png`` before ``frame10.png``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def is_mask_name(path: Path) -> bool:
    """Whether an image's name says it is a mask, not a frame (``mask.png``, ``undistorted_mask.bmp``,
    ``fov_mask.png``: a scope's field of view kept beside the frames)."""
    return "mask" in path.stem.lower()


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder``, naturally sorted (hidden files and masks, ``is_mask_name``,
    ignored)."""
    if not folder.is_dir():
        return []
    files = [p for p in folder.iterdir()
             if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")
             and not is_mask_name(p)]
    return sorted(files, key=natural_key)


def find_intrinsics(folder: Path, width: int, height: int, names=INTRINSICS_FILES) -> Intrinsics | None:
    """Intrinsics from the first intrinsics file found in ``folder``, or None when there is none."""
    p = find_intrinsics_file(folder, names)
    return read_intrinsics_file(p, width, height) if p is not None else None


class ImageFileSequence(Sequence):
    """A sequence of image files of one size; sizes are checked lazily against frame 0.

    Subclasses set ``files`` (list of paths) before calling ``_init_frames``.
    """

    files: list[Path]
    layout: str = "folder"

    def _init_frames(self, empty_message: str) -> tuple[int, int]:
        if not self.files:
            raise ReconError(empty_message)
        first = read_rgb(self.files[0])  # validates frame 0 (corrupt, grayscale) up front
        self._size = (first.shape[1], first.shape[0])
        return self._size

    def __len__(self) -> int:
        return len(self.files)

    def _load_image(self, i: int) -> np.ndarray:
        return check_frame_size(read_rgb(self.files[i]), self.files[i], self._size, self.files[0])

    def summary(self) -> dict:
        d = super().summary()
        d["layout"] = self.layout
        d["size"] = list(self._size)
        return d


class FolderSequence(ImageFileSequence):
    """Plain folder of frames (or one image file) with an intrinsics file; no ground truth.

    Frames are numbered by their position in natural order (``frame_ids``), not by their names.

    intrinsics: a spec for ``parse_intrinsics`` (file or ``fx,fy,cx,cy``) or an ``Intrinsics``
    that replaces the folder's own file. require_intrinsics=False opens a folder without any
    (``calibration`` None), for commands that need no camera model.
    """

    layout = "folder"

    def __init__(self, folder: str | Path, intrinsics: str | Intrinsics | None = None, undistort: bool = True,
                 require_intrinsics: bool = True):
        folder = Path(folder)
        single = folder.is_file()
        if single and folder.suffix.lower() not in IMAGE_SUFFIXES:
            raise ReconError(f"{folder}: not an image ({', '.join(IMAGE_SUFFIXES)}); pass an image or a folder of frames")
        if not single and not folder.is_dir():
            raise ReconError(f"{folder}: folder not found; check the path")
        self.root = folder
        self.name = folder.stem if single else folder.name
        self.undistort = undistort
        self.files = [folder] if single else list_images(folder)
        # numbered by position: plain folders' names may be timestamps or anything else
        self.frame_ids = range(len(self.files))
        w, h = self._init_frames(f"{folder}: empty folder (no images: *.png / *.jpg / *.bmp frames); put the frames there")
        where = folder.parent if single else folder
        self.intrinsics, self.intrinsics_source = resolve_intrinsics(
            intrinsics, where, INTRINSICS_FILES, w, h, None if not require_intrinsics else
            f"{where}: no intrinsics file; add intrinsics.txt (3x3 K, 9 numbers) or intrinsics.json "
            '({"fx", "fy", "cx", "cy"}) next to the frames, or pass --intrinsics')
