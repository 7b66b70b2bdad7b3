"""SCARED (EndoVis 2019) keyframes, in the reference's extracted layout and as downloaded.

Extracted layout (what users of the reference hold; also what ``recon synth`` writes)::

    keyframe/image_02/data/0000000001.png ...                  left frames, 1-based (.jpg accepted)
    keyframe/image_02/data/groundtruth/scene_points000000.tiff  0-based: PNG i <-> TIFF i-1
    keyframe/image_02/data/frame_data/frame_data000000.json     0-based like the TIFFs
    keyframe/endoscope_calibration.yaml                         optional (cv2.FileStorage)

Download layout, read in place (no extraction step)::

    keyframe/data/rgb.mp4                 W x 2H frames: left view on top, right view below
    keyframe/data/frame_data.tar.gz       members frame_data%06d.json (matched by basename)
    keyframe/data/scene_points.tar.gz     members scene_points%06d.tiff (matched by basename)
    keyframe/endoscope_calibration.yaml

Conventions:

* GT depth (mm) is the Z channel of the scene_points TIFF: OpenCV reads the XYZ image in BGR
  order, so Z is channel 0. Raw TIFFs cover the stacked left/right frame; only the top rows
  (the left view) are used when the TIFF is taller than the image. Zeros and NaN mark unknown
  points (NaN is documented as "unknown" for SCARED, so here it becomes 0 rather than an
  error); +-inf or negative depth is an error naming the file.
* ``camera-pose`` maps points of the keyframe's left camera into the current camera, so
  ``T_world_cam = inv(camera-pose)`` with **world = the keyframe camera** as the files define
  it (frame 0 is the origin only if its pose is the identity; nothing is re-based).
* Intrinsics (``intrinsics="auto"``): ``M1`` (or ``K1``) from ``endoscope_calibration.yaml``,
  else ``camera-calibration.KL`` of the first frame_data file, else the reference's normalised
  approximation (``Intrinsics.scared_normalised``); ``intrinsics="normalised"`` forces the
  latter (what released checkpoints were trained with). Calibration values are for the
  resolution named in the file (``width``/``height`` nodes) if present, else for the resolution
  whose centre the principal point is near: the frames read, or SCARED's 1280x1024 views; they
  are rescaled to the frames read. Distortion coefficients (``D1``/``D2``, ``DL``/``DR``) are
  kept; non-zero ones make ``frame()`` undistort (``recon.data.types.Sequence``). The parsers
  live in ``recon.data.intrinsics``.
* Side ``r`` reads ``image_03`` (or the bottom half of the video) with ``M2``/``K2``/``KR``; GT depth
  and poses are those of the left camera, so the right side has none.
"""

from __future__ import annotations

import json
import re
import tarfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.data.folder import ImageFileSequence
from recon.data.images import check_depth_values, check_frame_size, read_rgb
from recon.data.intrinsics import assumed_size, check_dist, check_K, opencv_nodes, read_opencv
from recon.data.stereo_calib import read_stereo_calibration
from recon.data.splits import SplitEntry, read_split
from recon.data.types import Intrinsics, Sequence
from recon.data.video import VideoFrames, bgr_to_rgb_float
from recon.errors import ReconError
from recon.provenance import display_path
from recon.data import _require_root, resolve_data_root
from recon.data import detect_layout, resolve_scared_folder

CALIBRATION_FILE = "endoscope_calibration.yaml"
NORMALISED_SOURCE = "normalised (fx=0.82W, fy=1.02H, centre)"  # intrinsics_source of the reference's K
_SIDES = {"l": "image_02", "r": "image_03"}
_FRAME_DATA_K = {"l": "KL", "r": "KR"}
_FRAME_DATA_D = {"l": "DL", "r": "DR"}
_FRAME_DATA_RE = re.compile(r"frame_data(\d+)\.json$")
_SCENE_POINTS_RE = re.compile(r"scene_points(\d+)\.tiff?$")


# --------------------------------------------------------------------------- shared helpers
def _check_side(side: str) -> str:
    if side not in _SIDES:
        raise ReconError(f"side {side!r}: unknown camera side; use 'l' (left) or 'r' (right)")
    return side


def calibration_size(K: np.ndarray, width: int, height: int) -> tuple[int, int]:
    """Resolution a calibration K without a stated size is for (``recon.data.intrinsics.assumed_size``)."""
    return assumed_size(K, width, height, "SCARED calibration")


def read_calibration(path: Path, side: str, width: int, height: int) -> Intrinsics:
    """Intrinsics (with D1/D2 distortion) of ``side`` from an OpenCV FileStorage calibration, at
    ``width x height``: ``recon.data.intrinsics.read_opencv``."""
    return read_opencv(path, width, height, side)


def read_stereo_rig(path: Path, width: int, height: int):
    """``recon.stereo.StereoRig`` at ``width x height`` from a calibration with M1/K1, M2/K2, R, T
    (D1/D2 optional: zeros), or None when it has no right camera or extrinsics. Read by the one
    stereo calibration reader (``recon.data.stereo_calib``: K's rescaled like ``read_calibration``'s,
    T in mm for SCARED's millimetre baselines)."""
    m = opencv_nodes(path, ("M2", "K2", "R", "T"))
    if (m["M2"] is None and m["K2"] is None) or m["R"] is None or m["T"] is None:
        return None
    return read_stereo_calibration([path], distortion_optional=True).rig(int(width), int(height))


def _scared_stereo_rig(seq):
    """The rig of a left-side SCARED sequence from its calibration file (read once), or None."""
    if seq.side != "l":
        return None
    if "_stereo_rig" not in seq.__dict__:
        calib = seq.root / CALIBRATION_FILE
        seq._stereo_rig = read_stereo_rig(calib, *seq._size) if calib.is_file() else None
    return seq._stereo_rig


def _frame_data_K(data: dict, side: str, source, width: int, height: int) -> Intrinsics | None:
    calib = data.get("camera-calibration")
    if not isinstance(calib, dict) or _FRAME_DATA_K[side] not in calib:
        return None
    try:
        K = check_K(np.asarray(calib[_FRAME_DATA_K[side]], dtype=np.float64), source)
    except (ValueError, TypeError):
        raise ReconError(f"{source}: malformed camera-calibration.{_FRAME_DATA_K[side]} (need a 3x3 matrix); "
                         "fix or remove the entry") from None
    dist = check_dist(calib.get(_FRAME_DATA_D[side]), f"{source}:camera-calibration.{_FRAME_DATA_D[side]}")
    return Intrinsics.from_K(K, *calibration_size(K, width, height), dist).scaled(width, height)


def pose_from_frame_data(data: dict, source) -> np.ndarray:
    """``T_world_cam`` (4, 4) float64 mm from a frame_data dict: the inverse of its ``camera-pose``."""
    try:
        T_cam_world = np.asarray(data["camera-pose"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise ReconError(f"{source}: no valid 'camera-pose' (4x4) entry; restore the file from the SCARED "
                         "download") from None
    if T_cam_world.shape != (4, 4) or not np.isfinite(T_cam_world).all() \
            or not np.allclose(T_cam_world[3], [0, 0, 0, 1]):
        raise ReconError(f"{source}: 'camera-pose' is not a finite rigid 4x4 transform; restore the file")
    R = T_cam_world[:3, :3]
    # rigid = a rotation (orthonormal, det +1); the tolerance allows poses printed with few digits
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > RIGID_TOL or abs(np.linalg.det(R) - 1) > RIGID_TOL:
        raise ReconError(f"{source}: 'camera-pose' rotation is not a rotation (|R^T R - I| = {err:.3g}, det "
                         f"{np.linalg.det(R):.3g}; scaled or sheared?); restore the file from the SCARED download")
    return np.linalg.inv(T_cam_world)


RIGID_TOL = 1e-2  # max deviation of R^T R from I and of det R from 1 for a camera-pose to count as rigid


def _parse_json(raw: bytes | str, source) -> dict:
    try:
        data = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise ReconError(f"{source}: malformed JSON (truncated?); restore the file from the SCARED download") from None
    if not isinstance(data, dict):
        raise ReconError(f"{source}: expected a JSON object with 'camera-pose'; restore the file")
    return data


def depth_from_scene_points(xyz: np.ndarray | None, source, size: tuple[int, int]) -> np.ndarray:
    """Z channel of a scene_points image read by OpenCV ([Z, Y, X]) -> (H, W) float32 mm, 0 = unknown.

    ``size = (W, H)`` of the frames; a taller TIFF (raw stacked stereo frame) keeps its top H rows.
    """
    if xyz is None:
        raise ReconError(f"{source}: cannot decode GT TIFF (corrupt or truncated?); restore the file")
    depth = xyz if xyz.ndim == 2 else xyz[..., 0]
    w, h = size
    if depth.shape[0] > h and depth.shape[1] == w:
        depth = depth[:h]
    if (depth.shape[1], depth.shape[0]) != (w, h):
        raise ReconError(f"{source}: GT is {depth.shape[1]}x{depth.shape[0]} but the frames are {w}x{h}; "
                         "use the scene_points of this keyframe")
    return check_depth_values(depth, source, nan_is_unknown=True)


def _keyframe_name(root: Path) -> str:
    return f"{root.parent.name}/{root.name}" if root.parent.name.startswith("dataset") else root.name


def _initial_intrinsics(root: Path, side: str, width: int, height: int, mode: str,
                        first_frame_data) -> tuple[Intrinsics, str]:
    """(intrinsics, where they came from) following the module docstring's order."""
    if mode not in ("auto", "calibration", "normalised"):
        raise ReconError(f"intrinsics {mode!r}: unknown choice; use auto, calibration or normalised")
    if mode != "normalised":
        calib = root / CALIBRATION_FILE
        if calib.is_file():
            return read_calibration(calib, side, width, height), display_path(calib)
        if first_frame_data is not None:
            data, source = first_frame_data()
            K = _frame_data_K(data, side, source, width, height) if data is not None else None
            if K is not None:
                return K, f"{display_path(source)}:camera-calibration"
        if mode == "calibration":
            raise ReconError(f"{root / CALIBRATION_FILE}: calibration file missing; add it or use "
                             "intrinsics='normalised'")
    return Intrinsics.scared_normalised(width, height), NORMALISED_SOURCE


def _finish(seq, root: Path) -> None:
    mesh = root / "gt_mesh.ply"
    seq.gt_mesh_path = mesh if mesh.is_file() else None
    meta = root / "sequence.json"
    seq.generator = None
    if meta.is_file():
        try:
            seq.generator = json.loads(meta.read_text())
        except ValueError:
            raise ReconError(f"{meta}: malformed JSON; regenerate the sequence with `recon synth`") from None
        fps = seq.generator.get("fps") if isinstance(seq.generator, dict) else None
        if isinstance(fps, (int, float)) and fps > 0:
            seq.fps = float(fps)  # the frame rate its video was written at (recon synth): one clock for both


# --------------------------------------------------------------------------- extracted layout
class ScaredSequence(ImageFileSequence):
    """A SCARED keyframe in the reference's extracted layout (``image_02/data/*.png``).

    folder: the keyframe folder, or its ``image_02`` / ``image_02/data`` subfolder.
    side: ``l`` (image_02) or ``r`` (image_03). intrinsics: ``auto`` | ``calibration`` | ``normalised``.
    ``frame_ids[i]`` is the number in frame i's file name (what split files refer to).
    """

    layout = "scared"

    def __init__(self, folder: str | Path, side: str = "l", intrinsics: str = "auto"):
        folder = Path(folder)
        side = _check_side(side)
        if folder.name == "data" and folder.parent.name in _SIDES.values():
            folder = folder.parent.parent
        elif folder.name in _SIDES.values():
            folder = folder.parent
        self.root, self.side = folder, side
        self.name = _keyframe_name(folder) + ("" if side == "l" else ":r")
        data_dir = folder / _SIDES[side] / "data"
        if not data_dir.is_dir():
            hint = "side r needs the right frames in image_03/data" if side == "r" else \
                "expected image_02/data/0000000001.png ... (see data/README.md)"
            raise ReconError(f"{data_dir}: folder not found; {hint}")
        files = [p for p in data_dir.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg")
                 and p.stem.isdigit() and p.is_file()]
        files.sort(key=lambda p: int(p.stem))
        for a, b in zip(files, files[1:]):
            if int(a.stem) == int(b.stem):
                raise ReconError(f"{b}: frame {int(b.stem)} is also {a.name}; keep one file per frame number")
        self.files = files
        self.frame_ids = [int(p.stem) for p in files]
        w, h = self._init_frames(f"{data_dir}: empty folder (no numbered .png/.jpg frames); "
                                 "extract the frames as 0000000001.png ...")
        gt_dir, fd_dir = data_dir / "groundtruth", data_dir / "frame_data"
        self._gt_dir = gt_dir if side == "l" and gt_dir.is_dir() and any(gt_dir.glob("scene_points*.tif*")) else None
        self._fd_dir = fd_dir if side == "l" and fd_dir.is_dir() and any(fd_dir.glob("frame_data*.json")) else None

        def first_frame_data():
            fd = data_dir.parent.parent / _SIDES["l"] / "data" / "frame_data"
            p = fd / f"frame_data{self.frame_ids[0] - 1:06d}.json"
            return (_parse_json(p.read_text(), p), p) if p.is_file() else (None, p)

        self.intrinsics, self.intrinsics_source = _initial_intrinsics(folder, side, w, h, intrinsics, first_frame_data)
        _finish(self, folder)

    @property
    def has_depth(self) -> bool:
        return self._gt_dir is not None

    @property
    def has_poses(self) -> bool:
        return self._fd_dir is not None

    def _gt_path(self, i: int) -> Path:
        stem = f"scene_points{self.frame_ids[i] - 1:06d}"
        p = self._gt_dir / f"{stem}.tiff"
        return p if p.is_file() or not (self._gt_dir / f"{stem}.tif").is_file() else self._gt_dir / f"{stem}.tif"

    def _load_depth(self, i: int) -> np.ndarray | None:
        import cv2

        if self._gt_dir is None:
            return None
        p = self._gt_path(i)
        if not p.is_file():
            raise ReconError(f"{p}: GT depth file missing for {self.files[i].name}; restore it from the "
                             "SCARED download")
        return depth_from_scene_points(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), p, self._size)

    def _load_pose(self, i: int) -> np.ndarray | None:
        if self._fd_dir is None:
            return None
        p = self._fd_dir / f"frame_data{self.frame_ids[i] - 1:06d}.json"
        if not p.is_file():
            raise ReconError(f"{p}: GT pose file missing for {self.files[i].name}; restore it from the "
                             "SCARED download")
        return pose_from_frame_data(_parse_json(p.read_text(), p), p)

    def _right_dir(self) -> Path | None:
        d = self.root / _SIDES["r"] / "data"
        return d if self.side == "l" and d.is_dir() else None

    def stereo_rig(self):
        """``StereoRig`` from ``endoscope_calibration.yaml`` (M1/D1/M2/D2/R/T) when ``image_03/data``
        holds the right frames (left side only); else None. An attached ``right_view`` wins."""
        if self.right_view is not None:
            return super().stereo_rig()
        return _scared_stereo_rig(self) if self._right_dir() is not None else None

    def _stereo_origin(self) -> tuple[str | None, str | None]:
        if self.right_view is not None:
            return super()._stereo_origin()
        return display_path(self.root / CALIBRATION_FILE), f"{_SIDES['r']}/data"

    def _load_right_image(self, i: int) -> np.ndarray | None:
        """``image_03/data/<the left frame's file name>``, raw; None without image_03."""
        if self.right_view is not None:
            return super()._load_right_image(i)
        d = self._right_dir()
        if d is None:
            return None
        p = d / self.files[i].name
        if not p.is_file():
            raise ReconError(f"{p}: right frame missing for {self.files[i].name}; restore image_03 from the "
                             "SCARED data or remove the image_03 folder")
        return check_frame_size(read_rgb(p), p, self._size, self.files[0])

    def summary(self) -> dict:
        d = super().summary()
        d["side"] = self.side
        d["intrinsics_source"] = self.intrinsics_source
        return d


# --------------------------------------------------------------------------- download layout
class TarMembers:
    """Sequential reader of the members of a (gzip) tar archive indexed by a number in their basename.

    gzip is not seekable, so the archive is read as a stream: ``get(i)`` reads forward from the
    current position, keeping at most ``cache_size`` members (those met before they are asked
    for, for archives not stored in order); asking for an index already passed reopens the
    stream. Memory does not grow with the archive's length.
    """

    def __init__(self, path: Path, pattern: re.Pattern, cache_size: int = 2):
        self.path, self.pattern, self.cache_size = Path(path), pattern, cache_size
        self._tar = None
        self._max_seen = -1
        self._cache: OrderedDict[int, bytes] = OrderedDict()

    def _reopen(self):
        self.close()
        try:
            self._tar = tarfile.open(self.path, mode="r|*")
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise ReconError(f"{self.path}: cannot read archive ({exc}); restore it from the SCARED download") from None
        self._max_seen = -1

    def _remember(self, index: int, data: bytes) -> None:
        self._cache[index] = data
        self._cache.move_to_end(index)
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)

    def get(self, index: int) -> bytes:
        """Bytes of the member whose basename number is ``index``; ReconError if there is none."""
        if index in self._cache:
            return self._cache[index]
        fresh = False
        if self._tar is None or index <= self._max_seen:
            self._reopen()
            fresh = True
        while True:
            try:
                member = self._tar.next()
                self._tar.members.clear()  # the stream TarFile would otherwise keep every header
            except (tarfile.TarError, OSError, EOFError, ValueError) as exc:
                self.close()
                raise ReconError(f"{self.path}: archive is corrupt or truncated ({exc}); restore it from "
                                 "the SCARED download") from None
            if member is None:
                if fresh:
                    self.close()
                    raise ReconError(f"{self.path}: no member for frame index {index} (archive incomplete "
                                     "or truncated?); restore it from the SCARED download")
                self._reopen()
                fresh = True
                continue
            m = self.pattern.search(Path(member.name).name) if member.isfile() else None
            if m is None:
                continue
            k = int(m.group(1))
            self._max_seen = max(self._max_seen, k)
            if k == index or index < k <= index + self.cache_size:
                f = self._tar.extractfile(member)
                try:
                    data = f.read()
                except (tarfile.TarError, OSError, EOFError) as exc:
                    self.close()
                    raise ReconError(f"{self.path}: archive is corrupt or truncated ({exc}); restore it") from None
                self._remember(k, data)
                if k == index:
                    return data

    def scan(self):
        """Yield ``(index, bytes)`` of every matching member in one pass (for small members)."""
        self._reopen()
        try:
            for member in self._tar:
                self._tar.members.clear()
                m = self.pattern.search(Path(member.name).name) if member.isfile() else None
                if m is not None:
                    yield int(m.group(1)), self._tar.extractfile(member).read()
        except (tarfile.TarError, OSError, EOFError) as exc:
            raise ReconError(f"{self.path}: archive is corrupt or truncated ({exc}); restore it") from None
        finally:
            self.close()

    def close(self) -> None:
        if self._tar is not None:
            self._tar.close()
        self._tar = None

    def __getstate__(self):
        return {**self.__dict__, "_tar": None, "_max_seen": -1, "_cache": OrderedDict()}


class ScaredDownloadSequence(Sequence):
    """A SCARED keyframe as downloaded: ``data/rgb.mp4`` + ``data/*.tar.gz``, read in place.

    Frame i is video frame i (``frame_ids[i] = i + 1``, the number the extracted PNG would have),
    with ``frame_data%06d.json`` / ``scene_points%06d.tiff`` number i. Poses are read in one pass
    over the small frame_data archive when the sequence is opened; GT depth is streamed.
    Sequential access decodes the video and the scene_points archive once; random access seeks
    the video and may re-read the archive from its start (extract the keyframe for shuffled training).
    """

    layout = "scared-download"

    def __init__(self, folder: str | Path, side: str = "l", intrinsics: str = "auto"):
        folder = Path(folder)
        side = _check_side(side)
        if folder.name == "data" and (folder / "rgb.mp4").is_file():
            folder = folder.parent
        self.root, self.side = folder, side
        self.name = _keyframe_name(folder) + ("" if side == "l" else ":r")
        data_dir = folder / "data"
        video = data_dir / "rgb.mp4"
        if not video.is_file():
            raise ReconError(f"{video}: video not found; expected the SCARED download layout (see data/README.md)")
        self._video = VideoFrames(video, fix="restore rgb.mp4 from the SCARED download")
        stacked = self._video.verify_ends()
        if stacked.shape[0] % 2:
            raise ReconError(f"{video}: frame height {stacked.shape[0]} is odd, not a left/right stacked video; "
                             "use the SCARED rgb.mp4")
        h, w = stacked.shape[0] // 2, stacked.shape[1]
        self._size = (w, h)

        self._poses: dict[int, np.ndarray] = {}
        first_data = None
        fd = data_dir / "frame_data.tar.gz"
        if fd.is_file():
            for k, raw in TarMembers(fd, _FRAME_DATA_RE).scan():
                data = _parse_json(raw, f"{fd}:frame_data{k:06d}.json")
                if side == "l":
                    self._poses[k] = pose_from_frame_data(data, f"{fd}:frame_data{k:06d}.json")
                if first_data is None or k < first_data[0]:
                    first_data = (k, data)
        sp = data_dir / "scene_points.tar.gz"
        self._depth = TarMembers(sp, _SCENE_POINTS_RE) if side == "l" and sp.is_file() else None
        self.frame_ids = [i + 1 for i in range(len(self))]

        def first_frame_data():
            return (first_data[1], f"{fd}:frame_data{first_data[0]:06d}.json") if first_data else (None, fd)

        self.intrinsics, self.intrinsics_source = _initial_intrinsics(folder, side, w, h, intrinsics, first_frame_data)
        _finish(self, folder)

    def __len__(self) -> int:
        return self._video.count

    @property
    def has_depth(self) -> bool:
        return self._depth is not None

    @property
    def has_poses(self) -> bool:
        return bool(self._poses)

    def _load_image(self, i: int) -> np.ndarray:
        stacked = self._video.read(i)
        h = self._size[1]
        view = stacked[:h] if self.side == "l" else stacked[h:2 * h]
        return bgr_to_rgb_float(view)

    def stereo_rig(self):
        """``StereoRig`` from ``endoscope_calibration.yaml`` (M1/D1/M2/D2/R/T) for side ``l``; else None.
        An attached ``right_view`` wins."""
        if self.right_view is not None:
            return super().stereo_rig()
        return _scared_stereo_rig(self)

    def _stereo_origin(self) -> tuple[str | None, str | None]:
        if self.right_view is not None:
            return super()._stereo_origin()
        return display_path(self.root / CALIBRATION_FILE), "bottom half of data/rgb.mp4"

    def _load_right_image(self, i: int) -> np.ndarray | None:
        """The bottom half of video frame i (raw right view) for side ``l``; else None."""
        if self.right_view is not None:
            return super()._load_right_image(i)
        if self.side != "l":
            return None
        h = self._size[1]
        return np.ascontiguousarray(self._video.read(i)[h:2 * h, :, ::-1], dtype=np.float32) / 255.0

    def _load_depth(self, i: int) -> np.ndarray | None:
        import cv2

        if self._depth is None:
            return None
        raw = self._depth.get(i)
        xyz = cv2.imdecode(np.frombuffer(raw, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        return depth_from_scene_points(xyz, f"{self._depth.path}:scene_points{i:06d}.tiff", self._size)

    def _load_pose(self, i: int) -> np.ndarray | None:
        if not self._poses:
            return None
        if i not in self._poses:
            raise ReconError(f"{self.root / 'data' / 'frame_data.tar.gz'}: no frame_data{i:06d}.json for "
                             f"video frame {i}; restore the archive")
        return self._poses[i]

    def summary(self) -> dict:
        d = super().summary()
        d.update(layout=self.layout, size=list(self._size), side=self.side,
                 intrinsics_source=self.intrinsics_source)
        return d


# --------------------------------------------------------------------------- split files
@dataclass(frozen=True, eq=False)
class SplitSample:
    """One line of a split file, resolved: its entry (``entry.line_no`` is the 1-based line),
    the keyframe sequence it names and the position of its frame in that sequence."""

    entry: SplitEntry
    seq: Sequence
    position: int


def _frame_file(seq: Sequence, frame_id: int) -> Path:
    """The file frame number ``frame_id`` of a SCARED sequence would be read from."""
    if isinstance(seq, ScaredDownloadSequence):
        return seq.root / "data" / "rgb.mp4"
    return seq.root / _SIDES[seq.side] / "data" / f"{frame_id:010d}.png"


def split_scared_root(data_root=None, scared_root: str | Path | None = None) -> Path:
    """The folder split lines are relative to: ``scared_root``, else ``<data root>/scared``."""
    if scared_root is None:
        root = resolve_data_root(data_root)
        _require_root(root)
        scared_root = root / "scared"
    scared_root = Path(scared_root)
    if not scared_root.is_dir():
        raise ReconError(f"{scared_root}: SCARED root not found; pass --data-root (with a scared/ folder) "
                         "or the SCARED root itself")
    return scared_root


def open_split(split_file: str | Path, data_root=None, scared_root: str | Path | None = None,
               intrinsics: str = "auto") -> list[SplitSample]:
    """Every line of a reference split file (``dataset3/keyframe4 390 l``), in order, resolved
    to its sequence (opened once per folder and side, either SCARED layout) and frame position.

    The frame index is the number in the PNG name (``frame_ids``). A line naming a folder or a
    frame that does not exist raises one ReconError naming ``<split file>:<line>`` and the file.
    """

    entries = read_split(split_file)
    root = split_scared_root(data_root, scared_root)
    cache: dict[tuple[str, str], Sequence] = {}
    out = []
    for e in entries:
        where = f"{split_file}:{e.line_no}"
        key = (e.folder, e.side)
        if key not in cache:
            try:
                folder = resolve_scared_folder(root, e.folder)
                loader = ScaredDownloadSequence if detect_layout(folder) == "scared-download" else ScaredSequence
                cache[key] = loader(folder, side=e.side, intrinsics=intrinsics)
            except ReconError as exc:
                raise ReconError(f"{where}: {exc}") from None
        seq = cache[key]
        i = seq.position_of(e.frame_id)
        if i is None:
            ids = seq.frame_ids
            raise ReconError(f"{where}: {_frame_file(seq, e.frame_id)}: frame {e.frame_id} of {e.folder} ({e.side}) "
                             f"not found ({len(ids)} frames numbered {ids[0]}..{ids[-1]}); fix the line or restore "
                             "the frame")
        out.append(SplitSample(e, seq, i))
    return out
