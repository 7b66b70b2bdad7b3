"""Trajectories: TUM / KITTI / numpy files as evo reads them, motions <-> poses, association.

Inside recon poses are camera-to-world ``T_world_cam`` (N, 4, 4) in **millimetres**; files
follow evo's conventions instead:

* TUM: one pose per line, ``timestamp tx ty tz qx qy qz qw`` separated by exactly one space
  (evo rejects double spaces, trailing spaces and commas), positions in **metres**, timestamps
  in **seconds**. ``write_tum`` converts mm -> m, ``read_tum`` m -> mm. recon's files open with a
  ``#`` comment line (``tum_header``) naming the columns, the convention (camera-to-world) and
  the unit (metres, or relative units from ``recon run``'s relative scale mode); evo and
  ``read_tum`` skip ``#`` lines.
* KITTI: 12 values per line, the top 3x4 of ``T_world_cam``, metres, no timestamps.
* ``.npy`` / ``.npz`` (key ``data``, ``poses`` or ``arr_0``; optional ``timestamps`` in
  seconds): (N, 4, 4) in mm, recon's own unit and the reference's GT exports'.

Frame-rate timestamps: sequences carry no clock, so ``frame_timestamps`` numbers frame i as
``i / fps`` seconds with the nominal ``NOMINAL_FPS`` unless the caller knows better; at 30 fps
consecutive frames are 33 ms apart, far more than evo's default association window of 10 ms.

Association (``associate``) is evo's ``sync.associate_trajectories`` with the nearest-time
method: each pose of the shorter trajectory (the estimate when lengths are equal) is paired
with the nearest timestamp of the other when it is within ``max_diff`` seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.errors import ReconError
from recon.geometry import (
    chain_relative_poses_np,
    matrix_to_quaternion_xyzw_np,
    quaternion_xyzw_to_matrix_np,
)
from recon.io import write_text_atomic

MM_PER_M = 1000.0
NOMINAL_FPS = 30.0  # frame rate assumed for sequences without timestamps (da Vinci endoscope video)
DEFAULT_MAX_DIFF_S = 0.01  # evo's --t_max_diff default
NPZ_POSE_KEYS = ("data", "poses", "arr_0")


@dataclass
class Trajectory:
    """T_world_cam: (N, 4, 4) camera-to-world, mm; timestamps: (N,) seconds or None; source: a
    label for messages (the file name)."""

    T_world_cam: np.ndarray
    timestamps: np.ndarray | None
    source: str

    def __len__(self) -> int:
        return len(self.T_world_cam)


# --------------------------------------------------------------------------- motions
def trajectory_from_motions(T_next_prev: np.ndarray, T_world_first: np.ndarray | None = None) -> np.ndarray:
    """Camera-to-world poses (N+1, 4, 4) from relative motions (N, 4, 4).

    Entry i of ``T_next_prev`` maps camera-i points into camera i+1 (PoseNet's output for the
    pair source = i+1, target = i; the reference's GT pose export). Camera 0 is at
    ``T_world_first`` (4, 4), the origin by default. (``geometry.chain_relative_poses_np``.)
    """
    T = np.asarray(T_next_prev, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"trajectory_from_motions: need motions (N, 4, 4), got {T.shape}")
    return chain_relative_poses_np(T, T_world_first)


def motions_from_trajectory(T_world_cam: np.ndarray) -> np.ndarray:
    """Relative motions (N-1, 4, 4) ``inv(T_{i+1}) @ T_i`` of camera-to-world poses (N, 4, 4):
    entry i maps camera-i points into camera i+1 (the inverse of ``trajectory_from_motions``)."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"motions_from_trajectory: need poses (N, 4, 4), got {T.shape}")
    return np.linalg.inv(T[1:]) @ T[:-1]


def frame_timestamps(frame_indices, fps: float = NOMINAL_FPS) -> np.ndarray:
    """Seconds of frames numbered ``frame_indices`` (N,) at ``fps`` frames per second."""
    if not fps > 0:
        raise ReconError(f"--fps {fps}: must be positive")
    return np.asarray(frame_indices, dtype=np.float64) / float(fps)


def sequence_timestamps(seq, n: int | None = None, fps: float | None = None) -> tuple[np.ndarray, str]:
    """The one clock of a sequence's frames, (n,) seconds and where it came from: the sequence's own
    timestamps (a video's) where it has them for every frame, else frame number / fps, with fps the
    caller's, else the sequence's own (``seq.fps``: a video's, a synthetic tree's), else
    ``NOMINAL_FPS``. By frame number, so a missing frame leaves a gap in time too. ``recon run``,
    ``export-gt`` and ``eval-pose`` all time frames with it, so their TUM files associate."""
    n = len(seq) if n is None else int(n)
    own = seq.timestamps() if hasattr(seq, "timestamps") else None
    if own is not None and len(own) >= n:
        clock = getattr(seq, "clock", None)  # a video's: constant or variable frame rate
        return np.asarray(own[:n], np.float64), "the sequence's own timestamps" + (f" ({clock})" if clock else "")
    rate = float(fps or getattr(seq, "fps", None) or NOMINAL_FPS)
    return frame_timestamps(seq.frame_steps(n), rate), f"frame number / {rate:g} fps"


# --------------------------------------------------------------------------- TUM / KITTI text
def _fmt(v: float) -> str:
    return repr(float(v))  # shortest exact round trip; evo parses any Python float literal


TUM_UNITS = {"m": "positions in metres", "relative": "positions in relative units (no metric scale: 1 = the "
                                                     "median network depth of the first frame)"}


def tum_header(units: str = "m") -> str:
    """The comment line opening recon's TUM files (evo and ``read_tum`` skip lines starting with '#'):
    the columns, the convention and the unit (``units``: "m" or "relative", ``TUM_UNITS``)."""
    if units not in TUM_UNITS:
        raise ValueError(f"TUM units {units!r}: expected one of {', '.join(TUM_UNITS)}")
    return (f"# recon trajectory (TUM): timestamp tx ty tz qx qy qz qw; camera-to-world poses (T_world_cam), "
            f"{TUM_UNITS[units]}, timestamps in s, quaternion xyzw")


def format_tum(T_world_cam_mm: np.ndarray, timestamps_s: np.ndarray | None = None, units: str = "m") -> str:
    """T_world_cam_mm: (N, 4, 4) camera-to-world in mm; timestamps_s: (N,) seconds (default:
    0, 1, 2, ... s, i.e. frame numbers at 1 frame/s; pass real ones). Returns TUM text in metres
    (``units="relative"``: the positions are relative units and are written as they are), a
    ``tum_header`` comment line then one newline-terminated line per pose."""
    T = np.asarray(T_world_cam_mm, dtype=np.float64).reshape(-1, 4, 4)
    header = tum_header(units)
    ts = np.arange(len(T), dtype=np.float64) if timestamps_s is None else np.asarray(timestamps_s, np.float64).ravel()
    if len(ts) != len(T):
        raise ValueError(f"format_tum: {len(T)} poses but {len(ts)} timestamps")
    if not (np.all(np.isfinite(T)) and np.all(np.isfinite(ts))):
        raise ReconError("trajectory has NaN/inf poses or timestamps; nothing written")
    q = matrix_to_quaternion_xyzw_np(T[:, :3, :3])
    t_m = T[:, :3, 3] / MM_PER_M if units == "m" else T[:, :3, 3]
    lines = [header] + [" ".join(_fmt(v) for v in (ts[i], *t_m[i], *q[i])) for i in range(len(T))]
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, T_world_cam_mm: np.ndarray, timestamps_s: np.ndarray | None = None,
              units: str = "m") -> Path:
    """Write camera-to-world poses (N, 4, 4, mm) as a TUM file in metres / seconds, atomically.
    ``timestamps_s`` (N,): see ``format_tum`` and ``frame_timestamps``; ``units="relative"``: the
    poses are in relative units, written as they are (the header says so)."""
    return write_text_atomic(path, format_tum(T_world_cam_mm, timestamps_s, units))


def _read_rows(path: Path) -> list[tuple[int, list[float]]]:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ReconError(f"{path}: not a text trajectory; pass TUM (8 values a line), KITTI (12) or .npy/.npz") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            rows.append((lineno, [float(p) for p in line.replace(",", " ").split()]))
        except ValueError:
            raise ReconError(f"{path}:{lineno}: non-numeric value; pass TUM (8 values a line) or KITTI (12)") from None
    if not rows:
        raise ReconError(f"{path}: no poses in trajectory file")
    return rows


def _rows_array(path: Path, rows, n: int, what: str) -> np.ndarray:
    for lineno, r in rows:
        if len(r) != n:
            raise ReconError(f"{path}:{lineno}: expected {n} values ({what}), got {len(r)}")
    a = np.asarray([r for _, r in rows])
    if not np.all(np.isfinite(a)):
        raise ReconError(f"{path}: NaN or inf in trajectory; regenerate it")
    return a


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file (metres, seconds). Returns ``(timestamps (N,) s, T_world_cam (N, 4, 4) mm)``;
    '#' lines skipped."""
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: trajectory file not found")
    a = _rows_array(path, _read_rows(path), 8, "TUM 'timestamp tx ty tz qx qy qz qw'")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = quaternion_xyzw_to_matrix_np(a[:, 4:8])
    T[:, :3, 3] = a[:, 1:4] * MM_PER_M
    return a[:, 0], T


def read_kitti(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file (12 values a line: the top 3x4 of T_world_cam, metres). Returns
    T_world_cam (N, 4, 4) mm."""
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: trajectory file not found")
    a = _rows_array(path, _read_rows(path), 12, "KITTI 'r11 r12 r13 tx ... r33 tz'")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :] = a.reshape(-1, 3, 4)
    T[:, :3, 3] *= MM_PER_M
    return T


def check_poses(T: np.ndarray, source: str) -> np.ndarray:
    """A writable float64 copy of poses (N, 4, 4); ReconError naming ``source`` if not finite rigid 4x4s."""
    T = np.array(T, dtype=np.float64)  # a writable copy (inputs may be read-only memmaps)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ReconError(f"{source}: poses must be an array (N, 4, 4), got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        bad = np.unique(np.nonzero(~np.isfinite(T))[0]).tolist()
        raise ReconError(f"{source}: NaN/inf in poses {bad[:10]}; regenerate the trajectory")
    if not np.allclose(T[:, 3], [0, 0, 0, 1], atol=1e-6):
        raise ReconError(f"{source}: poses are not rigid 4x4 transforms (last row != [0 0 0 1])")
    return T


def _read_array(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                key = next((k for k in NPZ_POSE_KEYS if k in z.files), None)
                if key is None:
                    raise ReconError(f"{path}: no key {' / '.join(NPZ_POSE_KEYS)} in .npz (has {z.files}); "
                                     "save the poses under key 'data'")
                ts = np.asarray(z["timestamps"], np.float64) if "timestamps" in z.files else None
                return np.asarray(z[key]), ts
        return np.asarray(np.load(path, allow_pickle=False)), None
    except ReconError:
        raise
    except Exception as exc:
        raise ReconError(f"{path}: cannot read array ({type(exc).__name__}: {exc}); re-export the file") from None


def read_trajectory(path: str | Path, relative: bool = False) -> Trajectory:
    """A trajectory file in any supported format (see the module doc), poses in mm.

    ``.npy`` / ``.npz``: (N, 4, 4) camera-to-world, or with ``relative`` motions (N-1, 4, 4)
    (entry i maps camera i into camera i+1; chained from the origin). Any other file is sniffed:
    8 values a line is TUM, 12 KITTI. Raises ReconError naming the file otherwise.
    """
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: trajectory file not found")
    if path.suffix in (".npy", ".npz"):
        a, ts = _read_array(path)
        T = check_poses(a, str(path))
        if relative:
            T = trajectory_from_motions(T)
            if ts is not None and len(ts) == len(T) - 1:
                ts = None  # motion timestamps do not name the poses
        if ts is not None and len(ts) != len(T):
            raise ReconError(f"{path}: {len(ts)} timestamps for {len(T)} poses; fix the 'timestamps' key")
        return Trajectory(T, ts, str(path))
    if relative:
        raise ReconError(f"{path}: --relative applies to .npy/.npz motion arrays, not to text trajectories")
    rows = _read_rows(path)
    n = len(rows[0][1])
    if n == 8:
        ts, T = read_tum(path)
        return Trajectory(check_poses(T, str(path)), ts, str(path))
    if n == 12:
        return Trajectory(check_poses(read_kitti(path), str(path)), None, str(path))
    raise ReconError(f"{path}:{rows[0][0]}: unknown trajectory format ({n} values a line); pass TUM "
                     "(8: timestamp tx ty tz qx qy qz qw), KITTI (12) or .npy/.npz (N, 4, 4)")


# --------------------------------------------------------------------------- association
def associate(ts_est: np.ndarray, ts_ref: np.ndarray, max_diff: float = DEFAULT_MAX_DIFF_S) -> tuple[np.ndarray, np.ndarray]:
    """evo's nearest-time association. ts_est: (M,), ts_ref: (K,) seconds.

    Each stamp of the shorter list (``ts_est`` when M == K) is matched to the nearest stamp of
    the other (ties to the earlier) when ``|dt| <= max_diff``. Returns ``(idx_est, idx_ref)``
    (int arrays of equal length, in the shorter list's order).
    """
    ts_est = np.asarray(ts_est, np.float64).ravel()
    ts_ref = np.asarray(ts_ref, np.float64).ravel()
    est_short = len(ts_est) <= len(ts_ref)
    short, long_ = (ts_est, ts_ref) if est_short else (ts_ref, ts_est)
    order = np.argsort(long_, kind="stable")
    s_long = long_[order]
    pos = np.clip(np.searchsorted(s_long, short, side="left"), 0, len(s_long) - 1)
    lower = np.clip(pos - 1, 0, len(s_long) - 1)
    d_pos, d_low = np.abs(s_long[pos] - short), np.abs(s_long[lower] - short)
    best = np.where(d_low <= d_pos, lower, pos)
    ok = np.minimum(d_pos, d_low) <= max_diff
    idx_short, idx_long = np.flatnonzero(ok), order[best[ok]]
    return (idx_short, idx_long) if est_short else (idx_long, idx_short)
