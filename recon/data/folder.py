"""Plain image folders (``*.png`` / ``*.jpg`` frames + an intrinsics file) and shared helpers.

Intrinsics files, in order of preference:

* ``intrinsics.json``: ``{"fx", "fy", "cx", "cy"}`` (or ``{"K": 3x3}``) and optionally ``"width"``,
  ``"height"`` (the resolution the values are for; they are rescaled to the frames read);
* ``intrinsics.txt`` or ``K.txt``: a 3x3 matrix (whitespace separated, 9 numbers; a 3x4 or 4x4
  matrix is accepted and its upper-left 3x3 used), for the resolution of the frames.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from recon.data.images import check_frame_size, read_rgb
from recon.data.types import Intrinsics, Sequence
from recon.errors import ReconError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
INTRINSICS_FILES = ("intrinsics.json", "intrinsics.txt", "K.txt")


def natural_key(path: Path) -> list:
    """Sort key: ``frame2.png`` before ``frame10.png``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder``, naturally sorted (hidden files ignored)."""
    if not folder.is_dir():
        return []
    files = [p for p in folder.iterdir()
             if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")]
    return sorted(files, key=natural_key)


def read_matrix_file(path: Path) -> np.ndarray:
    """A 3x3 camera matrix from a text file holding 9 (3x3), 12 (3x4) or 16 (4x4) numbers."""
    try:
        values = np.array([float(v) for v in path.read_text().replace(",", " ").split()], dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        raise ReconError(f"{path}: malformed intrinsics file (non-numeric entries); write the 3x3 K as "
                         "9 whitespace-separated numbers") from None
    shapes = {9: (3, 3), 12: (3, 4), 16: (4, 4)}
    if values.size not in shapes:
        raise ReconError(f"{path}: malformed intrinsics file ({values.size} numbers); write the 3x3 K as "
                         "9 whitespace-separated numbers (3x4/4x4 also accepted)")
    K = values.reshape(shapes[values.size])[:3, :3]
    return check_K(K, path)


def check_K(K: np.ndarray, source) -> np.ndarray:
    """Raise ReconError unless K is a finite pinhole matrix with positive focal lengths."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ReconError(f"{source}: malformed intrinsics (need a finite 3x3 K with fx, fy > 0); fix the file")
    return K


def read_intrinsics_json(path: Path, width: int, height: int) -> Intrinsics:
    """``intrinsics.json`` -> Intrinsics at ``width x height`` (rescaled if the file names its size).

    Holds ``fx, fy, cx, cy`` or ``K`` (3x3; a 3x4/4x4 matrix's upper-left 3x3 is used).
    """
    try:
        d = json.loads(path.read_text())
        if "K" in d:
            K = np.asarray(d["K"], dtype=np.float64)
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        else:
            fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
        w0, h0 = int(d.get("width", width)), int(d.get("height", height))
    except (ValueError, KeyError, TypeError, AttributeError, IndexError):
        raise ReconError(f'{path}: malformed intrinsics file; expected {{"fx": .., "fy": .., "cx": .., "cy": ..}} '
                         'or {"K": 3x3} (optionally "width", "height")') from None
    check_K(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), path)
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), w0, h0).scaled(width, height)


def read_intrinsics_file(path: Path, width: int, height: int) -> Intrinsics:
    """Intrinsics at ``width x height`` from one file, by its suffix: ``.json`` (see
    ``read_intrinsics_json``), OpenCV ``.yaml``/``.yml``/``.xml`` calibration (``M1``/``K1``, as
    ``recon.data.scared.read_calibration``), else a text matrix (``read_matrix_file``, taken to be
    for ``width x height``)."""
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: intrinsics file not found; check the path")
    suffix = path.suffix.lower()
    if suffix == ".json":
        return read_intrinsics_json(path, width, height)
    if suffix in (".yaml", ".yml", ".xml"):
        from recon.data.scared import read_calibration  # local: scared imports this module

        return read_calibration(path, "l", width, height)
    return Intrinsics.from_K(read_matrix_file(path), width, height)


def find_intrinsics(folder: Path, width: int, height: int, names=INTRINSICS_FILES) -> Intrinsics | None:
    """Intrinsics from the first intrinsics file found in ``folder``, or None when there is none."""
    for name in names:
        p = folder / name
        if p.is_file():
            return read_intrinsics_file(p, width, height)
    return None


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
    """Plain folder of frames with an intrinsics file; no ground truth."""

    layout = "folder"

    def __init__(self, folder: str | Path):
        folder = Path(folder)
        if not folder.is_dir():
            raise ReconError(f"{folder}: folder not found; check the path")
        self.root = folder
        self.name = folder.name
        self.files = list_images(folder)
        self.frame_ids = list(range(len(self.files)))
        w, h = self._init_frames(f"{folder}: empty folder (no *.png / *.jpg frames); put the frames there")
        K = find_intrinsics(folder, w, h)
        if K is None:
            raise ReconError(
                f"{folder}: no intrinsics file; add intrinsics.txt (3x3 K, 9 numbers) or intrinsics.json "
                '({"fx", "fy", "cx", "cy"}) next to the frames')
        self.intrinsics = K
