"""Video files (mp4, avi, mov, mkv) as sequences, decoded as a stream.

    seq = VideoSequence("clip.mp4", intrinsics="K.txt")   # or "fx,fy,cx,cy", or an Intrinsics

Frames are decoded in order with one frame held in memory; out-of-order access seeks (or, in a
video with an undecodable packet, where seeking by frame count is unreliable, decodes forward
from the start).

Opening scans the video's packets once (``VideoFrames.scan``: demuxed, not decoded) for each
frame's own time (``cv2.CAP_PROP_POS_MSEC``) and the frames the file has lost.
The clock (``timestamps()``, ``clock``): frame i at ``i / fps`` seconds when every decodable
frame's own time is within half a frame of that (constant frame rate), else each frame's own
time (variable frame rate; NaN for a frame that does not decode); None without a stated rate and
without own times. Frames are positions in the file, never renumbered: a frame that does not
decode keeps its position (``known_bad_frames``; ``recon.data.badframes`` decides whether the
command skips it or stops).

Intrinsics: the ``intrinsics`` argument (a spec for ``recon.data.intrinsics.parse_intrinsics``
or an ``Intrinsics``), else the first of ``<stem>.txt``, ``<stem>.json``, ``<stem>.yaml``,
``K.txt``, ``intrinsics.txt``, ``intrinsics.json``, ``intrinsics.yaml``, ``intrinsics.yml`` next
to the video, else a ReconError asking for ``--intrinsics`` (``require_intrinsics=False`` opens
it without, for commands that need no camera model).

Damaged files: a video that cannot be opened (an mp4 cut before its index), states no frames or
decodes none is refused when it is opened. The frame count is the container's; frames it states
that do not decode (a truncated file's lost tail, a corrupt packet) are bad frames, except past
the last decodable frame of a variable-frame-rate video, whose stated count is an estimate
(Matroska states duration x rate): the sequence ends there. Reading a bad frame raises
``BadFrameError`` naming the frame; reading never silently yields another frame than asked (each
decoded frame's time is checked against the scan's).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.data.badframes import BadFrameError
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


@dataclass(frozen=True)
class VideoScan:
    """One pass over a video (``VideoFrames.scan``). times_ms: (N,) each position's own time in ms
    (``CAP_PROP_POS_MSEC``), NaN where the file has no frame for it; N is the stated frame count, or
    more when the file holds more frames; stated: the container's frame count."""

    times_ms: np.ndarray
    stated: int

    @property
    def decoded(self) -> np.ndarray:
        """(N,) bool: the position's frame decoded."""
        return np.isfinite(self.times_ms)

    @property
    def last_decoded(self) -> int:
        """Position of the last frame that decoded, -1 when none did."""
        ok = np.flatnonzero(self.decoded)
        return int(ok[-1]) if len(ok) else -1

    def variable_rate(self, fps: float | None) -> bool:
        """Whether the decoded frames' own times depart from ``position / fps`` by more than half a
        frame anywhere (True without a stated rate when there are own times)."""
        ok = self.decoded
        if not ok.any():
            return False
        if fps is None:
            return True
        k = np.flatnonzero(ok)
        return bool(np.max(np.abs(self.times_ms[k] / 1000.0 - k / fps)) > 0.5 / fps)


FIRST_FRAME_TRIES = 10  # leading frames tried for the first decodable one (a video that decodes none is refused)
TIME_TOLERANCE_MS = 0.5  # a decoded frame's own time against the scan's (same source: exact up to rounding)


class VideoFrames:
    """Sequential reader of a video's frames (BGR uint8), seeking only on non-sequential access.

    Holds one decoded frame; the capture is reopened after unpickling (DataLoader workers).
    ``fix`` ends the error messages (what the user should do about a damaged file). After
    ``expect(times_ms)`` (a scan's), every decoded frame's own time is checked against it, and a
    video with undecodable positions is never sought by frame count (unreliable past them).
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
        self._times: np.ndarray | None = None  # expected own time (ms) per position, NaN = not decodable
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

    def scan(self) -> VideoScan:
        """Each position's own time, NaN where the video has no frame for it (a truncated file's lost
        tail). Reads the packets only (OpenCV's raw stream mode: demuxed, not decoded; 150 frames of
        1280x1024 mp4v in 0.03 s here, against 3 s decoded), their presentation times sorted (a
        codec with B-frames stores packets out of order); a packet that is there but does not decode
        is found when its frame is read. Where raw mode is not available, every frame is grabbed
        (decoded) instead, and a frame that does not decode is NaN too."""
        import cv2

        self.close()
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        raw = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_FORMAT, -1])
        try:
            if raw.isOpened() and raw.get(cv2.CAP_PROP_FORMAT) == -1:
                times = []
                while raw.grab():
                    times.append(float(raw.get(cv2.CAP_PROP_POS_MSEC)))
                times = sorted(times) + [math.nan] * max(0, self.count - len(times))
                return VideoScan(np.asarray(times, np.float64), self.count)
        finally:
            raw.release()
        cap = self._open()
        times = []
        while True:
            ok = cap.grab()
            if not ok and len(times) >= self.count:
                break
            times.append(float(cap.get(cv2.CAP_PROP_POS_MSEC)) if ok else math.nan)
        self.close()
        return VideoScan(np.asarray(times, np.float64), self.count)

    def expect(self, times_ms: np.ndarray) -> None:
        """Check decoded frames against these own times (ms per position, NaN = not decodable)."""
        self._times = np.asarray(times_ms, np.float64)

    @property
    def seekable(self) -> bool:
        """Seeking by frame count is trusted: no position failed to decode in the scan."""
        return self._times is None or bool(np.isfinite(self._times).all())

    def verify_ends(self) -> np.ndarray:
        """Decode the first and the last stated frame; returns the first. ReconError if either fails
        (a truncated file keeps its promise of ``count`` frames but not their data)."""
        last = self.read(self.count - 1, what="last")
        del last
        return self.read(0, what="first")

    def _seek(self, i: int):
        import cv2

        if self.seekable:
            cap = self._open()
            cap.set(cv2.CAP_PROP_POS_FRAMES, i)
            self._next = i
            return cap
        self.close()  # from the start, grabbing forward as the scan did
        return self._open()

    def _decode(self, i: int):
        """(ok, frame, own time in ms) of position i, moving the capture there first."""
        import cv2

        cap = self._open()
        if i < self._next or i - self._next > self.MAX_SKIP:
            cap = self._seek(i)
        while self._next < i:
            cap.grab()  # an undecodable frame is passed over too, as in the scan: positions stay aligned
            self._next += 1
        ok, frame = cap.read()
        self._next = i + 1
        return ok and frame is not None, frame, float(cap.get(cv2.CAP_PROP_POS_MSEC))

    def read(self, i: int, what: str | None = None) -> np.ndarray:
        """Frame i (0-based) as (H, W, 3) BGR uint8; ``BadFrameError`` when it does not decode."""
        if self._last is not None and self._last[0] == i:
            return self._last[1]
        ok, frame, t = self._decode(i)
        expected = self._times[i] if self._times is not None and i < len(self._times) else math.nan
        if ok and math.isfinite(expected) and abs(t - expected) > TIME_TOLERANCE_MS:
            ok, frame, t = self._from_start(i)  # the seek landed elsewhere: decode forward from the start
            if ok and abs(t - expected) > TIME_TOLERANCE_MS:
                self.close()
                raise ReconError(f"{self.path}: frame {i} decodes at {t:.1f} ms, not at its own time "
                                 f"{expected:.1f} ms (damaged index?); {self.fix}")
        if not ok:
            self._last = None
            which = f"its {what} frame ({i} of {self.count})" if what else f"frame {i} of {self.count}"
            raise BadFrameError(f"{self.path}: cannot decode {which} (truncated or damaged video?); {self.fix}")
        self._last = (i, frame)
        return frame

    def _from_start(self, i: int):
        """Decode position i by grabbing forward from the start (no seek)."""
        self.close()
        saved, self.MAX_SKIP = self.MAX_SKIP, 1 << 62
        try:
            return self._decode(i)
        finally:
            self.MAX_SKIP = saved

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap, self._last, self._next = None, None, 0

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
        scan = self._video.scan()
        last = scan.last_decoded
        if last < 0:
            raise ReconError(f"{path}: no frame of the video decodes (corrupt, truncated or unsupported codec?); "
                             f"{_FIX}")
        self.variable_rate = scan.variable_rate(self._video.fps)
        # a variable-rate container's count is an estimate: the sequence ends at its last decodable frame
        self._count = last + 1 if self.variable_rate else len(scan.times_ms)
        self._times_ms = scan.times_ms[:self._count]
        self._stated = scan.stated
        self._video.expect(self._times_ms)
        self._undecodable: list[tuple[int, BadFrameError]] = []  # leading frames whose packet does not decode
        first = None
        for k in np.flatnonzero(scan.decoded)[:FIRST_FRAME_TRIES]:  # the first decodable frame sets the size
            try:
                first = self._video.read(int(k))
                break
            except BadFrameError as exc:
                self._undecodable.append((int(k), exc))
        if first is None:
            raise self._undecodable[-1][1]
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
        return self._count

    @property
    def clock(self) -> str:
        """Which clock ``timestamps()`` gives (the summary records it)."""
        if self.variable_rate:
            t = self._times_ms[np.isfinite(self._times_ms)]
            dt = np.diff(t)
            spacing = f"; spacing {dt.min():.1f}-{dt.max():.1f} ms" if len(dt) else ""
            return f"variable frame rate: each frame's own time (CAP_PROP_POS_MSEC){spacing}"
        return f"constant frame rate: position / {self.fps:g} fps" if self.fps else "unknown"

    def timestamps(self) -> np.ndarray | None:
        if self.variable_rate:
            return self._times_ms / 1000.0  # NaN for a frame that does not decode: it has no time of its own
        if self.fps is None:
            return None
        return np.arange(len(self), dtype=np.float64) / self.fps

    def known_bad_frames(self) -> list[tuple[int, BadFrameError]]:
        """(position, error) of the frames the scan found missing (a packet that is there but does
        not decode is found when its frame is read)."""
        missing = [(int(k), BadFrameError(f"{self.root}: frame {k} of {self._stated} is not in the file (truncated "
                                          f"or damaged video?); {_FIX}"))
                   for k in np.flatnonzero(~np.isfinite(self._times_ms))]
        return sorted(self._undecodable + missing, key=lambda item: item[0])

    def _load_image(self, i: int) -> np.ndarray:
        return bgr_to_rgb_float(self._video.read(i))

    def summary(self) -> dict:
        d = super().summary()
        undecodable = int((~np.isfinite(self._times_ms)).sum())
        d.update(layout=self.layout, size=list(self._size), fps=self.fps, clock=self.clock,
                 frames_stated=self._stated, frames_undecodable=undecodable)
        return d
