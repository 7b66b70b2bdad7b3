"""Image and depth-map I/O and resizing, with one-line errors for bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon.errors import ReconError


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an 8- or 16-bit colour image as (H, W, 3) float32 RGB in [0, 1]."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: image not found; check the sequence folder")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ReconError(f"{path}: cannot decode image (corrupt or truncated?); re-export or delete the frame")
    if img.ndim == 2 or img.shape[2] == 1:
        raise ReconError(f"{path}: grayscale image, but recon needs RGB frames; convert it to 3-channel colour")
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
