"""Trajectory files in the TUM format, as evo reads them.

One pose per line, ``timestamp tx ty tz qx qy qz qw``, separated by exactly one space (evo
rejects double spaces, trailing spaces and commas). Poses are camera-to-world.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon.errors import ReconError
from recon.geometry import matrix_to_quaternion_xyzw_np, quaternion_xyzw_to_matrix_np
from recon.io import write_text_atomic


def format_tum(T_world_cam: np.ndarray, timestamps: np.ndarray | None = None) -> str:
    """T_world_cam: (N, 4, 4) -> TUM text (one line per pose, newline-terminated)."""
    T = np.asarray(T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
    ts = np.arange(len(T), dtype=np.float64) if timestamps is None else np.asarray(timestamps, dtype=np.float64)
    q = matrix_to_quaternion_xyzw_np(T[:, :3, :3])
    lines = [" ".join(f"{v:.9g}" for v in (t, *T[i, :3, 3], *q[i])) for i, t in enumerate(ts)]
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, T_world_cam: np.ndarray, timestamps: np.ndarray | None = None) -> Path:
    """Write camera-to-world poses (N, 4, 4) to ``path`` atomically."""
    return write_text_atomic(path, format_tum(T_world_cam, timestamps))


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file. Returns ``(timestamps (N,), T_world_cam (N, 4, 4))``; '#' lines skipped."""
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: trajectory file not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise ReconError(f"{path}:{lineno}: expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(parts)}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise ReconError(f"{path}:{lineno}: non-numeric value in TUM line") from None
    if not rows:
        raise ReconError(f"{path}: no poses in trajectory file")
    a = np.asarray(rows)
    if not np.all(np.isfinite(a)):
        raise ReconError(f"{path}: NaN or inf in trajectory; regenerate it")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = quaternion_xyzw_to_matrix_np(a[:, 4:8])
    T[:, :3, 3] = a[:, 1:4]
    return a[:, 0], T
