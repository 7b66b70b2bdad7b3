"""A scope's field of view on synthetic frames (``recon synth --fov circle``).

The image is multiplied by a gain (H, W) in [0, 1]: 1 inside a centred disc of radius
``FOV_RADIUS`` x the short side, falling linearly to 0 over a soft edge of ``2 m`` pixels centred
on the disc's rim (``m = max(1, FOV_SOFT_EDGE x short side)``), 0 beyond (the dark border), and
inside the disc an extra vignetting ``1 - FOV_VIGNETTING (r / R)^2``. The GT field of view
(``fov_mask``, written as ``fov_mask.png``) is where the soft edge has not begun: ``r <= R - m``
(pixel centres). ``recon.fov``'s detector shrinks what it finds by the same fraction
(``recon.fov.EDGE_MARGIN``): the soft edge is dimmed, not trusted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon.io import write_image

FOV_RADIUS = 0.47  # disc radius / the image's short side
FOV_SOFT_EDGE = 0.005  # half-width of the soft edge / the short side (at least 1 px)
FOV_VIGNETTING = 0.3  # brightness lost at the rim by the extra vignetting


def fov_geometry(width: int, height: int) -> dict:
    """Centre (cx, cy) px (pixel centres), radius R px and soft-edge half-width m px of the disc."""
    short = min(width, height)
    return {"cx": (width - 1) / 2, "cy": (height - 1) / 2, "radius": FOV_RADIUS * short,
            "soft_edge": max(1.0, FOV_SOFT_EDGE * short)}


def _radius_map(width: int, height: int) -> tuple[np.ndarray, dict]:
    g = fov_geometry(width, height)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    return np.hypot(xs - g["cx"], ys - g["cy"]), g


def fov_weights(shape: str, width: int, height: int) -> np.ndarray:
    """(H, W) float32 gain in [0, 1] of the ``shape`` ("circle") field of view (module docstring)."""
    if shape != "circle":
        raise ValueError(f"fov shape {shape!r}: expected circle")
    r, g = _radius_map(width, height)
    R, m = g["radius"], g["soft_edge"]
    edge = np.clip((R + m - r) / (2 * m), 0.0, 1.0)
    vignette = 1.0 - FOV_VIGNETTING * np.clip(r / R, 0.0, 1.0) ** 2
    return (edge * vignette).astype(np.float32)


def fov_mask(shape: str, width: int, height: int) -> np.ndarray:
    """(H, W) bool GT field of view: True where the soft edge has not begun (``r <= R - m``)."""
    if shape != "circle":
        raise ValueError(f"fov shape {shape!r}: expected circle")
    r, g = _radius_map(width, height)
    return r <= g["radius"] - g["soft_edge"]


def apply_fov(image: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB x (H, W) gain -> uint8 (rounded)."""
    return np.clip(np.rint(image.astype(np.float32) * gain[..., None]), 0, 255).astype(np.uint8)


def write_fov_mask(path: Path, mask: np.ndarray) -> None:
    """(H, W) bool -> 8-bit PNG, 255 = inside the field of view (a refused write raises OSError)."""
    write_image(path, np.where(mask, 255, 0).astype(np.uint8))
