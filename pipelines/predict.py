"""Prediction: per-frame disparity/depth and consecutive relative poses for images or a folder.

    summary = predict(PredictConfig(weights="weights/", input="frames/", out="pred/"))

Writes to ``out``: ``disp.npy`` (N, H, W) float32, the scale-0 sigmoid disparity at the network
resolution; ``depth.npy`` (N, H, W) float32, ``disp_to_depth`` with min 0.1 / max 150 (network
units); for a folder of N >= 2 frames ``poses.npy`` (N-1, 4, 4) float64, entry i = PoseNet on
the pair (source = frame i+1, target = frame i), channel order [source, target], as a matrix
``pose_vec_to_matrix(axis_angle, translation)`` (not inverted): it maps camera-i points into
camera i+1 (``T_next_prev``, ready for ``geometry.chain_relative_poses``); with ``png`` colour-
mapped disparity images ``png/<frame>.png``; and ``predict.json`` with the settings and frame
names. Every file is written atomically.
"""

from __future__ import annotations

import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from recon.errors import ReconError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
DEFAULT_SIZE = (320, 256)


@dataclass
class PredictConfig:
    weights: str
    """Reference weights folder (encoder.pth, depth.pth, ...) or a recon checkpoint file."""
    input: str
    """One image, or a folder of ordered frames (sorted in natural order: 2 before 10)."""
    out: str
    """Output folder."""
    size: tuple[int, int] | None = None
    """Network input size (W, H), multiples of 32; None: the weights' own size, else 320x256."""
    device: str = "auto"
    """auto | cpu | cuda."""
    precision: str = "auto"
    """auto | fp32 | bf16 | fp16 (see recon.inference.resolve_precision)."""
    batch_size: int = 8
    """Frames per forward pass."""
    png: bool = False
    """Also write colour-mapped disparity PNGs."""
    pose_scale: float | None = None
    monodepth2: bool = False
    """Weights are Monodepth2's: inputs normalised inside the encoders, pose scale 0.01 by default."""
    """PoseNet output scale; None: the checkpoint's (0.001 for reference folders; 0.01 for Monodepth2 weights)."""
    progress: bool = True
    """Show a progress bar."""


def natural_key(name: str) -> list:
    """Sort key in natural order: "frame2" < "frame10"."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_images(path: str | Path) -> list[Path]:
    """An image file -> [it]; a folder -> its image files (png/jpg/jpeg/bmp) in natural order."""
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            raise ReconError(f"{path}: not an image ({', '.join(IMAGE_SUFFIXES)}); pass an image or a folder of frames")
        return [path]
    if not path.is_dir():
        raise ReconError(f"{path}: input not found; pass an image file or a folder of frames")
    files = sorted((p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda p: natural_key(p.name))
    if not files:
        raise ReconError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder; pass the folder that "
                         f"holds the frames (for SCARED: .../image_02/data)")
    return files


def parse_size(text: str) -> tuple[int, int]:
    """'320x256' -> (320, 256), checked to be multiples of 32, at least 64."""
    from recon.config import parse_size as parse_wxh

    return check_size(parse_wxh(text))


def check_size(size: tuple[int, int]) -> tuple[int, int]:
    w, h = int(size[0]), int(size[1])
    # at 1/32 the features must be >= 2 pixels for the decoder's reflection padding
    if w < 64 or h < 64 or w % 32 or h % 32:
        raise ReconError(f"--size {w}x{h}: width and height must be multiples of 32 and at least 64 (e.g. 320x256)")
    return w, h


def colorize_disparity(disp: np.ndarray) -> np.ndarray:
    """disp: (H, W) -> (H, W, 3) uint8 BGR (OpenCV magma), normalised per frame to its 95th
    percentile like Monodepth2's visualisation (near = bright)."""
    import cv2

    vmin, vmax = float(disp.min()), float(np.percentile(disp, 95))
    scaled = np.clip((disp - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)


def _load_batch(files: list[Path], size: tuple[int, int]) -> torch.Tensor:
    from recon.data.images import read_rgb, resize_image

    imgs = [resize_image(read_rgb(f), size) for f in files]
    return torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous()


def predict(cfg: PredictConfig) -> dict:
    """Run DepthNet (every frame) and PoseNet (consecutive pairs) and write the outputs; returns
    the summary also written to ``predict.json``."""
    import cv2
    from tqdm import tqdm

    from recon.checkpoints import load_networks
    from recon.geometry import disp_to_depth
    from recon.inference import Predictor, resolve_device
    from recon.io import atomic_path, save_npy_atomic, write_json_atomic

    files = list_images(cfg.input)
    device = resolve_device(cfg.device)
    overrides = {"pose_scale": cfg.pose_scale}
    if cfg.monodepth2:
        overrides = {"normalize_input": True, "pose_scale": 0.01 if cfg.pose_scale is None else cfg.pose_scale}
    networks, info = load_networks(cfg.weights, "cpu", **overrides)
    size = check_size(cfg.size or info.get("size") or DEFAULT_SIZE)
    predictor = Predictor(networks, device=device, precision=cfg.precision, batch_size=cfg.batch_size)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    is_sequence = Path(cfg.input).is_dir() and len(files) >= 2

    start = time.perf_counter()
    disps: list[np.ndarray] = []
    poses: list[np.ndarray] = []
    prev: torch.Tensor | None = None
    bar = tqdm(total=len(files), desc="predict", unit="frame", disable=not cfg.progress)
    for i in range(0, len(files), cfg.batch_size):
        images = _load_batch(files[i : i + cfg.batch_size], size)
        disps.append(predictor.disparity(images)[:, 0].numpy())
        if is_sequence:
            frames = images if prev is None else torch.cat([prev, images])
            if frames.shape[0] >= 2:  # pairs (source = k+1, target = k)
                poses.append(predictor.relative_poses(frames[1:], frames[:-1]).numpy())
            prev = images[-1:]
        bar.update(images.shape[0])
    bar.close()
    seconds = time.perf_counter() - start

    disp = np.concatenate(disps).astype(np.float32)
    depth = disp_to_depth(disp.astype(np.float64))[1].astype(np.float32)
    written = {"disp": str(save_npy_atomic(out / "disp.npy", disp)),
               "depth": str(save_npy_atomic(out / "depth.npy", depth))}
    if is_sequence:
        written["poses"] = str(save_npy_atomic(out / "poses.npy", np.concatenate(poses).astype(np.float64)))
    if cfg.png:
        for f, d in zip(files, disp):
            with atomic_path(out / "png" / f"{f.stem}.png") as tmp:
                if not cv2.imwrite(str(tmp), colorize_disparity(d)):
                    raise ReconError(f"{out / 'png'}: could not write PNG files; check the folder is writable")
        written["png"] = str(out / "png")

    summary = {
        "command": "predict",
        "settings": {**asdict(cfg), "size": list(size)},
        "weights_source": info["source"],
        "net_config": info["net_config"],
        "device": str(predictor.device),
        "precision": predictor.precision,
        "frames": [f.name for f in files],
        "num_frames": len(files),
        "num_poses": int(sum(p.shape[0] for p in poses)),
        "pose_convention": "poses[i] = T_next_prev: maps camera-i points into camera i+1 "
                           "(PoseNet on source = frame i+1, target = frame i; Monodepth2 M = T R)",
        "depth_range": [0.1, 150.0],
        "seconds": round(seconds, 3),
        "frames_per_second": round(len(files) / max(seconds, 1e-9), 2),
        "outputs": written,
    }
    write_json_atomic(out / "predict.json", summary)
    return summary
