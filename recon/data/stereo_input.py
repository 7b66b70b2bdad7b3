"""Stereo input from any stereo scope (``--right``, ``--stereo``, ``--stereo-calib``).

Two ways to hand over the right view, both with a stereo calibration
(``recon.data.stereo_calib``: OpenCV's K1 D1 K2 D2 R T as YAML/XML/JSON):

* ``right``: the right view as its own frame folder or video, frame i beside frame i of the
  sequence (any layout: a video, a frame folder, Hamlyn, ...); same frame count and size;
* ``layout``: one video or frame folder whose frames hold both views, ``side-by-side`` (left
  half = left view) or ``top-bottom`` (top half = left view); ``SplitStereoSequence`` is its
  left view.

The left view's intrinsics are the calibration's K1/D1 (rescaled to the frames), unless
``intrinsics`` (``--intrinsics``) is given. The result is an ordinary ``Sequence`` whose
``stereo_rig()`` and ``_load_right_image`` feed ``recon.stereo`` exactly as SCARED's own right
view does: one rectification (``recon.stereo.rectify``), one factor estimate.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.data.folder import IMAGE_SUFFIXES, FolderSequence, list_images
from recon.data.intrinsics import resolve_intrinsics
from recon.data.rig import StereoRig
from recon.data.stereo_calib import StereoCalibration, read_stereo_calibration
from recon.data.types import Sequence
from recon.data.video import VIDEO_SUFFIXES, VideoSequence
from recon.errors import ReconError
from recon.provenance import display_path
from recon.data import open_folder

STEREO_LAYOUTS = ("side-by-side", "top-bottom")


# --------------------------------------------------------------------------- splitting one frame
def view_size(frame_size: tuple[int, int], layout: str, source) -> tuple[int, int]:
    """(W, H) of each view of ``frame_size = (W, H)`` frames holding both: side-by-side halves W,
    top-bottom halves H. ReconError naming ``source`` when that side is odd (no equal halves)."""
    if layout not in STEREO_LAYOUTS:
        raise ReconError(f"--stereo {layout!r}: unknown layout; use side-by-side or top-bottom")
    w, h = int(frame_size[0]), int(frame_size[1])
    side, n = ("width", w) if layout == "side-by-side" else ("height", h)
    if n % 2:
        crop = f"{w - 1}:{h}:0:0" if side == "width" else f"{w}:{h - 1}:0:0"
        raise ReconError(f"--stereo {layout}: {source} frames are {w}x{h}, an odd {side} that does not split "
                         f"into two equal views; crop it to an even {side} (e.g. ffmpeg -vf crop={crop}) or pass "
                         "the views separately with --right")
    return (w // 2, h) if layout == "side-by-side" else (w, h // 2)


def split_views(frame: np.ndarray, layout: str, source="frame") -> tuple[np.ndarray, np.ndarray]:
    """(H, W, ...) frame holding both views -> (left, right), each a contiguous copy:
    side-by-side: columns [0, W/2) and [W/2, W); top-bottom: rows [0, H/2) and [H/2, H)."""
    w, h = view_size((frame.shape[1], frame.shape[0]), layout, source)
    if layout == "side-by-side":
        return np.ascontiguousarray(frame[:, :w]), np.ascontiguousarray(frame[:, w:2 * w])
    return np.ascontiguousarray(frame[:h]), np.ascontiguousarray(frame[h:2 * h])


# --------------------------------------------------------------------------- the right view
@dataclass(eq=False)
class RightView:
    """The right view attached to a sequence (``Sequence.right_view``).

    frames: the sequence read raw for it (``_load_image``); layout: None when ``frames`` is the
    right view itself, else how each frame holds both views (the right one is the second half);
    rig: the calibrated rig at the views' size; calibration, description: where the rig and the
    right frames come from (display paths, for summaries).
    """

    frames: Sequence
    rig: StereoRig
    calibration: str
    description: str
    layout: str | None = None

    def image(self, i: int) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1], raw: the right view of frame i."""
        img = self.frames._load_image(i)
        return img if self.layout is None else split_views(img, self.layout, self.frames.root)[1]


class SplitStereoSequence(Sequence):
    """The left view of a video or frame folder whose frames hold both views (``layout``); frame
    numbers, timestamps and frame rate are the base's. Its ``right_view`` reads the other half."""

    def __init__(self, base: VideoSequence | FolderSequence, layout: str):
        self._base, self.stereo_layout = base, layout
        self.root, self.name, self.layout = base.root, base.name, f"{base.layout}, {layout}"
        self._frame_size = tuple(base._size)
        self._size = view_size(self._frame_size, layout, base.root)
        self.fps = getattr(base, "fps", None)

    def __len__(self) -> int:
        return len(self._base)

    @property
    def frame_ids(self) -> list[int]:
        return self._base.frame_ids

    def timestamps(self) -> np.ndarray | None:
        return self._base.timestamps()

    def _load_image(self, i: int) -> np.ndarray:
        return split_views(self._base._load_image(i), self.stereo_layout, self.root)[0]

    def summary(self) -> dict:
        d = super().summary()
        d.update(layout=self.layout, size=list(self._size), frame_size=list(self._frame_size), fps=self.fps)
        return d


# --------------------------------------------------------------------------- opening
def check_stereo_options(right, layout, calibration) -> None:
    """One-line errors for combinations no data could make valid."""
    if right is not None and layout is not None:
        raise ReconError(f"--right {right} with --stereo {layout}: --right is a separate right view, --stereo one "
                         "video or folder holding both views; use one of them")
    if layout is not None and layout not in STEREO_LAYOUTS:
        raise ReconError(f"--stereo {layout!r}: unknown layout; use side-by-side or top-bottom")
    if (right is not None or layout is not None) and calibration is None:
        flag = "--right" if right is not None else "--stereo"
        raise ReconError(f"{flag} needs --stereo-calib FILE: the stereo calibration (K1 D1 K2 D2 R T from "
                         "cv2.stereoCalibrate, as OpenCV YAML/XML or JSON)")
    if calibration is not None and right is None and layout is None:
        raise ReconError(f"--stereo-calib {calibration} needs the right view: --right FOLDER|VIDEO, or --stereo "
                         "side-by-side|top-bottom for one video holding both views")


def _plain_frames(path: Path, flag: str) -> VideoSequence | FolderSequence:
    """A video file, one image, a folder of images or a folder holding one video, read raw."""
    path = Path(path).expanduser()
    if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
        return VideoSequence(path, undistort=False, require_intrinsics=False)
    if (path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES) or (path.is_dir() and list_images(path)):
        return FolderSequence(path, undistort=False, require_intrinsics=False)
    if path.is_dir():
        videos = [p for p in path.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES
                  and not p.name.startswith(".")]
        if len(videos) == 1:
            return VideoSequence(videos[0], undistort=False, require_intrinsics=False)
        raise ReconError(f"{flag} {path}: no frames there (no images, and not exactly one video); pass a frame "
                         "folder or a video")
    if not path.exists():
        raise ReconError(f"{flag} {path}: not found; check the path")
    raise ReconError(f"{flag} {path}: not a video ({', '.join(VIDEO_SUFFIXES)}), an image or a frame folder")


def _frame_size(seq: Sequence) -> tuple[int, int]:
    img = seq._load_image(0)
    return int(img.shape[1]), int(img.shape[0])


def _set_left_intrinsics(seq: Sequence, calib: StereoCalibration, intrinsics, size: tuple[int, int]) -> None:
    """``--intrinsics`` when given, else the calibration's K1/D1, at the left view's ``size``."""
    if intrinsics is not None:
        seq.intrinsics, seq.intrinsics_source = resolve_intrinsics(intrinsics, Path("."), (), *size, None)
        return
    seq.intrinsics = calib.left_intrinsics(*size)
    seq.intrinsics_source = f"{calib.display()} ({calib.names['K1']}, {calib.names['D1']})"


def open_stereo(path: str | Path, *, right: str | None = None, layout: str | None = None,
                calibration: str | None = None, intrinsics=None, undistort: bool = True) -> Sequence:
    """The left view of a stereo input with its ``right_view`` attached (see the module docstring).

    path: the sequence (for ``layout``: the video or frame folder holding both views); right: the
    right view's folder or video; calibration: ``--stereo-calib`` (a file or ``FILE1,FILE2``).
    ReconError for: a bad combination (``check_stereo_options``), an unreadable calibration or a
    missing entry, a right view whose frame count or size differs from the left's, an odd side
    to split, and a calibration for another aspect ratio.
    """

    check_stereo_options(right, layout, calibration)
    calib = read_stereo_calibration(calibration)
    path = Path(path)
    if layout is not None:
        base = _plain_frames(path, f"--stereo {layout}:")
        seq: Sequence = SplitStereoSequence(base, layout)
        half = "right half" if layout == "side-by-side" else "bottom half"
        frames, description = base, f"{half} of {display_path(base.root)}"
        size = seq._size
    else:
        seq = open_folder(path, intrinsics=intrinsics, undistort=undistort, require_intrinsics=False)
        frames = _plain_frames(Path(right), "--right")
        description = display_path(frames.root)
        size = _frame_size(seq)
        if len(frames) != len(seq):
            raise ReconError(f"--right {right}: {len(frames)} frames but the left view {seq.name} has {len(seq)}; pass "
                             "the right view of the same recording, frame for frame")
        if tuple(frames._size) != tuple(size):
            raise ReconError(f"--right {right}: frames are {frames._size[0]}x{frames._size[1]} but the left view's are "
                             f"{size[0]}x{size[1]}; pass both views at the same size")
    seq.undistort = undistort
    if layout is not None or intrinsics is None:
        _set_left_intrinsics(seq, calib, intrinsics, size)
    seq.right_view = RightView(frames, calib.rig(*size), calib.display(), description, layout)
    return seq
