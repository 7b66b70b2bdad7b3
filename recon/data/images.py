"""Image and depth-map I/O and resizing, with one-line errors for bad files."""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from pathlib import Path
from typing import Iterator

import numpy as np

from recon.data.badframes import BadFrameError
from recon.errors import ReconError


@contextlib.contextmanager
def native_stderr_captured() -> Iterator[list[str]]:
    """Capture what native decoders print on file descriptor 2 (libpng's "libpng error: ...",
    libjpeg's "Premature end of JPEG file") instead of letting it reach the terminal before
    recon's own one-line error. Yields a list that holds the captured lines after the block."""
    lines: list[str] = []
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real fd 2 (embedded interpreters): capture nothing
        yield lines
        return
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            lines.extend(ln.strip() for ln in sink.read().decode(errors="replace").splitlines() if ln.strip())


def _jpeg_truncated(data: bytes) -> bool:
    """True when a JPEG stream ends before its image does: no end-of-image marker (FF D9) after
    the last start-of-scan (FF DA). Entropy-coded data byte-stuffs FF, so neither marker can
    appear inside a scan; an EXIF thumbnail's markers come before the main image's scan."""
    return data[:2] == b"\xff\xd8" and data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda")


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an 8- or 16-bit colour image as (H, W, 3) float32 RGB in [0, 1].

    Missing, corrupt or truncated files raise ``BadFrameError`` (a ReconError) naming the file
    (``cv2.imread`` returns a JPEG cut short with grey rows and only a libjpeg warning); decoder
    messages are not printed."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise BadFrameError(f"{path}: image not found; check the sequence folder")
    data = np.fromfile(path, dtype=np.uint8)  # also reads names cv2.imread cannot (non-ASCII on some builds)
    with native_stderr_captured() as said:
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    said = [ln for ln in said if not ln.startswith("[")]  # the decoder's own words, not OpenCV's log lines
    if img is None:
        why = f": {said[0][:80]}" if said else ""
        raise BadFrameError(f"{path}: cannot decode image (corrupt or truncated?{why}); re-export or delete the frame")
    if _jpeg_truncated(data.tobytes()) or any("Premature end of JPEG" in ln for ln in said):
        raise BadFrameError(f"{path}: truncated JPEG (the image data ends early); re-export or delete the frame")
    if img.ndim == 2 or img.shape[2] == 1:
        raise BadFrameError(f"{path}: grayscale image, but recon needs RGB frames; convert it to 3-channel colour")
    if img.shape[2] == 4:
        img = img[..., :3]
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    return np.ascontiguousarray(img[..., ::-1], dtype=np.float32) / scale


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """image: (H, W, 3) float32 -> (size[1], size[0], 3); area filter when shrinking."""
    import cv2

    w, h = size
    interp = cv2.INTER_AREA if (w < image.shape[1] and h < image.shape[0]) else cv2.INTER_LINEAR
    return cv2.resize(image, (int(w), int(h)), interpolation=interp)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """depth: (H, W) mm, 0 = unknown -> (size[1], size[0]); nearest, so unknown stays unknown."""
    import cv2

    return cv2.resize(depth, (int(size[0]), int(size[1])), interpolation=cv2.INTER_NEAREST)


def check_frame_size(image: np.ndarray, path: str | Path, size: tuple[int, int], first_path: str | Path) -> np.ndarray:
    """Raise ``BadFrameError`` if ``image`` (H, W, 3) is not ``size = (W, H)``, the size of ``first_path``."""
    h, w = image.shape[:2]
    if (w, h) != tuple(size):
        raise BadFrameError(
            f"{path}: frame is {w}x{h} but {first_path} is {size[0]}x{size[1]}; all frames of a sequence "
            "must have the same size (resize or remove the odd frames)")
    return image


def check_depth_values(depth: np.ndarray, source: str | Path, nan_is_unknown: bool = False) -> np.ndarray:
    """Validate a GT depth map (H, W) in mm; returns a float32 copy with unknown pixels 0.

    NaN is an error unless ``nan_is_unknown`` (formats that document NaN as "unknown", such as
    SCARED's scene_points TIFFs); +-inf and negative values are always errors.
    """
    depth = np.asarray(depth, dtype=np.float32)
    nan = np.isnan(depth)
    if nan.any() and not nan_is_unknown:
        raise ReconError(f"{source}: GT depth contains {int(nan.sum())} NaN values; "
                         "re-export the depth with 0 for unknown pixels")
    if np.isinf(depth).any():
        raise ReconError(f"{source}: GT depth contains {int(np.isinf(depth).sum())} infinite values; "
                         "re-export the depth with 0 for unknown pixels")
    if (depth < 0).any():
        raise ReconError(f"{source}: GT depth contains negative values (min {float(np.nanmin(depth)):.3g}); "
                         "depth must be >= 0 mm with 0 for unknown pixels")
    return np.where(nan, np.float32(0), depth).astype(np.float32)
