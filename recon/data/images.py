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


def check_frame_size(image: np.ndarray, path: str | Path, size: tuple[int, int], first_path: str | Path) -> np.ndarray:
    """Raise ReconError if ``image`` (H, W, 3) is not ``size = (W, H)``, the size of ``first_path``."""
    h, w = image.shape[:2]
    if (w, h) != tuple(size):
        raise ReconError(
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
