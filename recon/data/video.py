"""Video files (mp4, avi, mov, mkv) as sequences, decoded as a stream.

    seq = VideoSequence("clip.mp4", intrinsics="K.txt")   # or "fx,fy,cx,cy", or an Intrinsics

Frames are decoded in order with one frame held in memory; out-of-order access seeks. Frame i
is at ``i / fps`` seconds (``timestamps()``; None when the container states no frame rate).

Intrinsics: the ``intrinsics`` argument (a spec for ``recon.data.intrinsics.parse_intrinsics``
or an ``Intrinsics``), else the first of ``<stem>.txt``, ``<stem>.json``, ``<stem>.yaml``,
``K.txt``, ``intrinsics.txt``, ``intrinsics.json``, ``intrinsics.yaml``, ``intrinsics.yml`` next
to the video, else a ReconError asking for ``--intrinsics`` (``require_intrinsics=False`` opens
it without, for commands that need no camera model).

Damaged files: the frame count is the container's. A video that cannot be opened, states no
frames, or whose first or last stated frame cannot be decoded is refused when it is opened
(this catches truncated files, whose index promises frames that are gone); a frame that cannot
be decoded later raises ReconError naming the frame. Reading never silently yields fewer frames
than ``len()`` says.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from recon.data.intrinsics import resolve_intrinsics
from recon.data.types import Intrinsics, Sequence
from recon.errors import ReconError

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv")
_FIX = "re-encode it (e.g. ffmpeg -i IN -c:v libx264 OUT.mp4) or restore the file"


def intrinsics_files_for(video: Path) -> list[str]:
    """Names of the intrinsics files looked for next to ``video``, in order."""
    stem = video.stem
    return [f"{stem}.txt", f"{stem}.json", f"{stem}.yaml", "K.txt", "intrinsics.txt", "intrinsics.json",
            "intrinsics.yaml", "intrinsics.yml"]


class VideoFrames:
    """Sequential reader of a video's frames (BGR uint8), seeking only on non-sequential access.

    Holds one decoded frame; the capture is reopened after unpickling (DataLoader workers).
    ``fix`` ends the error messages (what the user should do about a damaged file).
    """

    MAX_SKIP = 64  # decode forward through short gaps instead of seeking

    def __init__(self, path: Path, fix: str = _FIX):
        import cv2

        self.path, self.fix = Path(path), fix
        if not self.path.is_file():
            raise ReconError(f"{self.path}: video not found; check the path")
        self._cap = None
        self._next = 0
        self._last: tuple[int, np.ndarray] | None = None
        cap = self._open()
        self.count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        self.fps = fps if math.isfinite(fps) and fps > 0 else None
        if self.count <= 0:
            self.close()
            raise ReconError(f"{self.path}: video has no frames (empty, corrupt or truncated?); {fix}")

    def _open(self):
        import cv2

        if self._cap is None:
            # FFmpeg's own log lines ("moov atom not found") would precede the one-line ReconError that
            # says what is wrong; read once, at the process's first capture. A user's setting wins.
            os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
            cap = cv2.VideoCapture(str(self.path))
            if not cap.isOpened():
                raise ReconError(f"{self.path}: cannot open video (corrupt, truncated, empty or unsupported "
                                 f"codec?); {self.fix}")
            self._cap, self._next = cap, 0
        return self._cap

    def verify_ends(self) -> np.ndarray:
        """Decode the first and the last stated frame; returns the first. ReconError if either fails
        (a truncated file keeps its promise of ``count`` frames but not their data)."""
        last = self.read(self.count - 1, what="last")
        del last
        return self.read(0, what="first")

    def read(self, i: int, what: str | None = None) -> np.ndarray:
        """Frame i (0-based) as (H, W, 3) BGR uint8."""
        import cv2

        if self._last is not None and self._last[0] == i:
            return self._last[1]
        cap = self._open()
        if i < self._next or i - self._next > self.MAX_SKIP:
            cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            self._next = i
        while self._next < i:
            if not cap.grab():
                break
            self._next += 1
        ok, frame = cap.read() if self._next == i else (False, None)
        if not ok or frame is None:
            self.close()
            which = f"its {what} frame ({i} of {self.count})" if what else f"frame {i} of {self.count}"
            raise ReconError(f"{self.path}: cannot decode {which} (truncated or damaged video?); {self.fix}")
        self._next = i + 1
        self._last = (i, frame)
        return frame

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap, self._last = None, None

    def __getstate__(self):
        return {**self.__dict__, "_cap": None, "_last": None, "_next": 0}


def bgr_to_rgb_float(frame: np.ndarray) -> np.ndarray:
    """(H, W, 3) BGR uint8 -> (H, W, 3) float32 RGB in [0, 1]."""
    return np.ascontiguousarray(frame[..., ::-1], dtype=np.float32) / 255.0


class VideoSequence(Sequence):
    """A video file as a sequence (no ground truth). See the module docstring."""

    layout = "video"

    def __init__(self, path: str | Path, intrinsics: str | Intrinsics | None = None, undistort: bool = True,
                 require_intrinsics: bool = True):
        path = Path(path)
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise ReconError(f"{path}: not a video file ({', '.join(VIDEO_SUFFIXES)}); pass a video or a folder")
        self.root, self.name, self.undistort = path, path.stem, undistort
        self._video = VideoFrames(path)
        first = self._video.verify_ends()
        self._size = (first.shape[1], first.shape[0])
        names = intrinsics_files_for(path)
        self.intrinsics, self.intrinsics_source = resolve_intrinsics(
            intrinsics, path.parent, names, *self._size, None if not require_intrinsics else
            f"{path}: no intrinsics for this video; pass --intrinsics FILE or fx,fy,cx,cy (or put {names[0]} "
            "or K.txt with the 3x3 K next to it)")

    @property
    def fps(self) -> float | None:
        """Frames per second the container states, or None."""
        return self._video.fps

    def __len__(self) -> int:
        return self._video.count

    def timestamps(self) -> np.ndarray | None:
        if self.fps is None:
            return None
        return np.arange(len(self), dtype=np.float64) / self.fps

    def _load_image(self, i: int) -> np.ndarray:
        return bgr_to_rgb_float(self._video.read(i))

    def summary(self) -> dict:
        d = super().summary()
        d.update(layout=self.layout, size=list(self._size), fps=self.fps)
        return d
