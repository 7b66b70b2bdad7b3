"""Tiny sequence trees for the data-layer tests, written directly with OpenCV / tifffile / tarfile
(independently of the loaders). TIFFs are written in X, Y, Z channel order, as SCARED stores them.
"""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import tifffile

W, H = 32, 24


def frame_bgr(i: int, w: int = W, h: int = H) -> np.ndarray:
    """A smooth, frame-dependent colour image (BGR uint8) that survives video compression."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = 20 + 40 * i  # blue
    img[..., 1] = 100
    img[..., 2] = 200 - 30 * i  # red
    return img


def xyz_image(i: int, h: int = H, w: int = W) -> np.ndarray:
    """(h, w, 3) float32 X, Y, Z (mm) with distinct channels; Z = 40 + i + column/10."""
    xyz = np.empty((h, w, 3), np.float32)
    xyz[..., 0] = 3.0
    xyz[..., 1] = -7.0
    xyz[..., 2] = 40.0 + i + np.arange(w, dtype=np.float32)[None, :] / 10
    return xyz


def expected_depth(i: int) -> np.ndarray:
    return np.broadcast_to(40.0 + i + np.arange(W, dtype=np.float32)[None, :] / 10, (H, W))


def tiff_bytes(xyz: np.ndarray) -> bytes:
    buf = io.BytesIO()
    tifffile.imwrite(buf, xyz, photometric="rgb")
    return buf.getvalue()


def camera_pose(i: int) -> np.ndarray:
    """SCARED camera-pose of frame i: the camera at world x = 2i mm, rotated 10i deg about y.

    camera-pose maps keyframe (world) points into camera i: p_cam = R^T (p_world - c)."""
    a = np.deg2rad(10 * i)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # T_world_cam rotation
    c = np.array([2.0 * i, 0, 0])
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ c
    return T


def write_scared(kf: Path, n: int = 4, tall_gt: bool = True, calib_K: np.ndarray | None = None) -> Path:
    data = kf / "image_02" / "data"
    (data / "groundtruth").mkdir(parents=True)
    (data / "frame_data").mkdir()
    for i in range(n):
        cv2.imwrite(str(data / f"{i + 1:010d}.png"), frame_bgr(i))
        xyz = xyz_image(i, h=2 * H if tall_gt else H)  # raw TIFFs cover the stacked stereo frame
        tifffile.imwrite(data / "groundtruth" / f"scene_points{i:06d}.tiff", xyz, photometric="rgb")
        (data / "frame_data" / f"frame_data{i:06d}.json").write_text(json.dumps({
            "camera-pose": camera_pose(i).tolist(),
            "camera-calibration": {"KL": [[1000.0, 0, 640], [0, 1100, 512], [0, 0, 1]], "DL": [0] * 5}}))
    if calib_K is not None:
        fs = cv2.FileStorage(str(kf / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
        fs.write("M1", calib_K)
        fs.write("D1", np.zeros((1, 5)))
        fs.release()
    return kf


def write_download(kf: Path, n: int = 5, prefix: str = "keyframe_1/data/") -> Path:
    data = kf / "data"
    data.mkdir(parents=True)
    vw = cv2.VideoWriter(str(data / "rgb.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (W, 2 * H))
    for i in range(n):
        vw.write(np.concatenate([frame_bgr(i), np.full((H, W, 3), 128, np.uint8)], axis=0))
    vw.release()

    def add(tar, name, payload):
        info = tarfile.TarInfo(prefix + name)
        info.size = len(payload)
        tar.addfile(info, io.BytesIO(payload))

    with tarfile.open(data / "frame_data.tar.gz", "w:gz") as tar:
        for i in range(n):
            add(tar, f"frame_data{i:06d}.json", json.dumps({"camera-pose": camera_pose(i).tolist()}).encode())
    with tarfile.open(data / "scene_points.tar.gz", "w:gz") as tar:
        for i in range(n):
            add(tar, f"scene_points{i:06d}.tiff", tiff_bytes(xyz_image(i, h=2 * H)))
    return kf


def write_hamlyn(folder: Path, n: int = 3) -> Path:
    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    for i in range(n):
        cv2.imwrite(str(folder / "color" / f"{i:010d}.jpg"), frame_bgr(i))
        d = np.full((H, W), 120 + i, np.uint16)
        d[0, 0], d[0, 1] = 0, 400  # invalid: < 1 mm, > 300 mm
        cv2.imwrite(str(folder / "depth" / f"{i:010d}.png"), d)
    np.savetxt(folder / "intrinsics.txt", np.array([[30.0, 0, 16, 0], [0, 29, 12, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    return folder


def tiny_train_overrides(seq_dir: Path, *extra: str, batch_size: int = 2) -> list[str]:
    """`recon train` overrides for a seconds-long CPU run on a 64x64 synthetic sequence."""
    return [f"data.train=[{seq_dir}]", "data.width=64", "data.height=64", f"data.batch_size={batch_size}",
            "data.num_workers=0", "nets.width=0.25", "init.imagenet=none", "device.device=cpu",
            "device.precision=fp32", "device.channels_last=false", "device.threads=1", "log.progress=false",
            "log.every_steps=1", *extra]


def tiny_train_sequence(tmp_path_factory, frames: int, seed: int) -> Path:
    """A 64x64 synthetic `endoscope` sequence of ``frames`` frames for ``tiny_train_overrides``."""
    from recon.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("synth") / "seq"
    generate(SynthConfig(frames=frames, width=64, height=64, seed=seed, lighting="endoscope"), out, progress=False)
    return out
