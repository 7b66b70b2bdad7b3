"""The Python API for notebooks and scripts (re-exported as ``recon.predict_depth`` and
``recon.reconstruct``):

    import recon
    depth = recon.predict_depth(image_rgb_uint8)               # (H, W) float32, network units
    summary = recon.reconstruct("clip.mp4", intrinsics="K.txt", out="outputs/clip")
    summary.scale.mode, summary.units.name, summary.mesh.vertices.shape

Both use the shipped demo model unless ``weights`` names a recon checkpoint or a released
AF-SfMLearner / Monodepth2 weights folder.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import ReconError


@functools.lru_cache(maxsize=4)
def _predictor(weights: str, device: str, precision: str):
    from recon.checkpoints import load_weights
    from recon.inference import Predictor, resolve_device

    dev = resolve_device(device)
    loaded = load_weights(weights, device=dev)
    return loaded, Predictor(loaded.networks, device=dev, precision=precision, batch_size=8)


def _default_weights() -> str:
    from recon.checkpoints import DEMO_WEIGHTS

    return str(DEMO_WEIGHTS)


def as_unit_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8, uint16 or float in [0, 1] -> float32 in [0, 1]. A float image that looks
    like 0-255 (its maximum above 1.5) is refused rather than clipped to white."""
    a = np.asarray(image)
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float32) / 65535.0
    if not np.issubdtype(a.dtype, np.floating):
        raise ReconError(f"image of dtype {a.dtype}: pass uint8 RGB or float RGB in [0, 1]")
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise ReconError("image has NaN/inf pixels: pass finite RGB values")
    top = float(a.max()) if a.size else 0.0
    if top > 1.5:
        raise ReconError(f"float image with values up to {top:g}: it looks like 0-255; pass image / 255 "
                         "(float RGB in [0, 1]) or the uint8 image")
    return np.clip(a, 0.0, 1.0)


def predict_depth(image: np.ndarray, weights: str | Path | None = None, scale: float | None = None,
                  device: str = "auto", precision: str = "auto") -> np.ndarray:
    """DepthNet's depth for one RGB image, at the image's own size.

    image: (H, W, 3) RGB, uint8 or float in [0, 1] (a float image in 0-255 is refused). The image is resized to the size the weights
    were trained at; the network's disparity is resized back to (H, W) bilinearly and then
    inverted (the reference's order). Returns (H, W) float32 depth in network units (up to
    scale, within the network's range 0.1-150), or in mm when ``scale`` (network units -> mm,
    e.g. a run's ``summary.scale.factor``) is given.
    """
    import cv2
    import torch

    from recon.data.images import resize_image
    from recon.geometry import disp_to_depth

    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 2 or a.shape[1] < 2:
        raise ReconError(f"image of shape {a.shape}: expected an (H, W, 3) RGB image")
    a = as_unit_rgb(a)
    loaded, predictor = _predictor(str(weights or _default_weights()), device, precision)
    W, H = loaded.input_size
    x = torch.from_numpy(np.ascontiguousarray(resize_image(a, (W, H)))).permute(2, 0, 1)[None].contiguous()
    sigmoid = predictor.disparity(x)[0, 0].cpu().numpy().astype(np.float64)
    disp = disp_to_depth(sigmoid)[0]
    disp = cv2.resize(disp, (a.shape[1], a.shape[0]), interpolation=cv2.INTER_LINEAR)
    depth = (1.0 / disp).astype(np.float32)
    return depth * np.float32(scale) if scale is not None else depth


def reconstruct(sequence: str, **settings: Any):
    """``recon run`` from Python: returns a ``pipelines.reconstruct.RunSummary`` (the mesh in
    ``.mesh``, everything in ``summary.json`` in ``.to_dict()``).

    settings: any ``RunConfig`` field (``intrinsics="K.txt"``, ``out=...``, ``weights=...``) or
    a nested field by its section, e.g. ``fusion={"voxel_size": 0.5}``, ``scale={"mode": "relative"}``.
    Progress bars and messages are off unless ``verbose=True`` / ``progress=True``.
    """
    from pipelines.reconstruct import RunConfig
    from pipelines.reconstruct import reconstruct as _run
    from recon.config import from_dict, to_dict

    settings.setdefault("verbose", False)
    settings.setdefault("progress", False)
    data = {k: (to_dict(v) if dataclasses.is_dataclass(v) else v) for k, v in settings.items()}
    cfg = from_dict(RunConfig, {"sequence": str(sequence), **data})
    return _run(cfg)
