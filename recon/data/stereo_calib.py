"""Stereo calibrations as OpenCV and common scripts write them (``recon run --stereo-calib``).

``read_stereo_calibration(path)`` reads what ``cv2.stereoCalibrate`` returns, stored as

* an OpenCV FileStorage YAML or XML file (``%YAML:1.0`` / ``%YAML 1.2`` header, ``!!opencv-matrix``
  nodes), read with ``cv2.FileStorage``;
* a plain YAML file (``yaml.safe_dump`` of nested lists; no OpenCV header), read with PyYAML;
* JSON: nested lists, flat lists, or ``{"rows", "cols", "data"}`` maps (as FileStorage writes JSON).

Two files may be given together (OpenCV's stereo sample writes ``intrinsics.yml`` with M1 D1 M2 D2
and ``extrinsics.yml`` with R T): ``--stereo-calib intrinsics.yml,extrinsics.yml``.

Names (case, ``_``, ``-`` and ``.`` ignored, so ``camera_matrix_left`` = ``cameraMatrixLeft``):
the left camera matrix is ``K``, ``M``, ``cameraMatrix``, ``camera_matrix``, ``mtx``,
``intrinsics`` (also 4 numbers fx, fy, cx, cy) followed or preceded by ``1``, ``l`` or ``left``
(``K1``, ``M1``, ``cameraMatrix1``, ``camera_matrix_left``, ``left_camera_matrix``, ``mtxL``,
``KL``), or ``K`` / ``camera_matrix`` inside a ``left`` map; the distortion ``D``, ``dist``,
``distCoeffs``, ``distortion``, ``distortion_coefficients`` likewise; the right camera with
``2``, ``r`` or ``right``; ``R`` (``rotation``; 9 numbers, or 3 for a Rodrigues vector ``om`` /
``rvec``) and ``T`` (``translation``, ``tvec``) map left-camera points into the right camera:
``X_right = R @ X_left + T``, OpenCV's convention. Optional: the image size the K's are for
(``image_size`` / ``imageSize`` / ``size`` as [width, height], or ``image_width`` +
``image_height`` / ``width`` + ``height``) and the unit of T (``unit`` / ``units``: mm, cm or m).

T's unit: the ``unit`` field when there is one; else a baseline under 1 is taken to be metres
(no stereo endoscope has a sub-millimetre baseline; a 4 mm one written in metres reads 0.004),
else millimetres. ``StereoCalibration.unit`` says which rule decided, and every summary states it.

Sizes: without a stated size the K's are taken to be for the frames read (or SCARED's 1280x1024
views), by the principal point, as for intrinsics files (``recon.data.intrinsics.assumed_size``);
values for another resolution of the same aspect are rescaled (``recon.data.intrinsics.rescale``).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from recon.data.intrinsics import (
    _open_storage,
    assumed_size,
    check_dist,
    check_K,
    rescale,
)
from recon.data.rig import StereoRig
from recon.data.types import Intrinsics
from recon.errors import ReconError
from recon.provenance import display_path

# the spellings of each entry, normalised (``_norm``): "{side}" is 1/l/left or 2/r/right, before or after
_SIDE_TOKENS = {"left": ("1", "l", "left"), "right": ("2", "r", "right")}
_K_BASES = ("k", "m", "cameramatrix", "cammatrix", "mtx", "intrinsics", "intrinsicmatrix")
_D_BASES = ("d", "dist", "distcoeffs", "distcoeff", "distortion", "distortioncoefficients", "distortioncoeffs")
_R_NAMES = ("r", "rot", "rotation", "rotationmatrix", "om", "rvec", "rightr", "rightrotation")
_T_NAMES = ("t", "trans", "translation", "translationvector", "tvec", "rightt", "righttranslation")
_UNIT_NAMES = ("unit", "units", "tunit", "translationunit", "lengthunit")
_SIZE_NAMES = ("imagesize", "imgsize", "size", "resolution")
_SIZE_PAIRS = (("imagewidth", "imageheight"), ("imgwidth", "imgheight"), ("width", "height"))
UNITS_MM = {"mm": 1.0, "millimeter": 1.0, "millimetre": 1.0, "millimeters": 1.0, "millimetres": 1.0,
            "cm": 10.0, "centimeter": 10.0, "centimetre": 10.0, "centimeters": 10.0, "centimetres": 10.0,
            "m": 1000.0, "meter": 1000.0, "metre": 1000.0, "meters": 1000.0, "metres": 1000.0}
# what the error messages list (the rule above accepts more)
SPELLINGS = {
    "K1": "K1, M1, cameraMatrix1, camera_matrix_left, left_camera_matrix, mtxL, KL or left: {K}",
    "D1": "D1, dist1, distCoeffs1, distortion_coefficients_left, left_distortion, DL or left: {D}",
    "K2": "K2, M2, cameraMatrix2, camera_matrix_right, right_camera_matrix, mtxR, KR or right: {K}",
    "D2": "D2, dist2, distCoeffs2, distortion_coefficients_right, right_distortion, DR or right: {D}",
    "R": "R, rotation (3x3, or a 3-vector om/rvec)",
    "T": "T, translation, tvec",
}
METRE_BASELINE = 1.0  # a baseline under this, with no unit field, is read as metres


def _norm(key: str) -> str:
    """``camera_matrix_Left`` -> ``cameramatrixleft``: the form names are matched in."""
    return re.sub(r"[^a-z0-9]", "", str(key).lower())


def _sided(bases: tuple[str, ...], side: str) -> tuple[str, ...]:
    tokens = _SIDE_TOKENS[side]
    return tuple(b + t for b in bases for t in tokens) + tuple(t + b for b in bases for t in tokens)


NAMES = {"K1": _sided(_K_BASES, "left"), "D1": _sided(_D_BASES, "left"), "K2": _sided(_K_BASES, "right"),
         "D2": _sided(_D_BASES, "right"), "R": _R_NAMES, "T": _T_NAMES}


# --------------------------------------------------------------------------- reading the files
def _fs_tree(node):
    """A cv2.FileNode as plain Python: dict, list, str, float, or an ndarray for matrix nodes."""
    if node.isMap():
        keys = node.keys()
        if "data" in keys:  # !!opencv-matrix, or a ROS-style {rows, cols, data} map
            data = node.getNode("data")
            if not data.isSeq():
                return node.mat()
            values = np.array([data.at(j).real() for j in range(data.size())], dtype=np.float64)
            rows, cols = (int(node.getNode(n).real()) for n in ("rows", "cols"))
            return values.reshape(rows, cols) if rows * cols == values.size else values
        return {k: _fs_tree(node.getNode(k)) for k in keys}
    if node.isSeq():
        return [_fs_tree(node.at(j)) for j in range(node.size())]
    if node.isString():
        return node.string()
    if node.isInt() or node.isReal():
        return float(node.real())
    return None


def _read_opencv(path: Path) -> dict:
    fs = _open_storage(path)
    try:
        root = fs.root()
        return {k: _fs_tree(root.getNode(k)) for k in root.keys()}  # noqa: SIM118 (a cv2.FileNode, not a dict)
    finally:
        fs.release()


def _read_plain(path: Path, suffix: str) -> dict:
    """JSON, or YAML without OpenCV's header (PyYAML)."""
    import yaml

    try:
        text = path.read_text()
        tree = json.loads(text) if suffix == ".json" else yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError):
        what = "JSON" if suffix == ".json" else "YAML (OpenCV FileStorage or plain)"
        raise ReconError(f"{path}: cannot read the stereo calibration (not valid {what}); fix or re-export it") from None
    if not isinstance(tree, dict):
        raise ReconError(f"{path}: the stereo calibration is not a map of named entries (K1, D1, K2, D2, R, T); "
                         "fix or re-export it")
    return tree


def _read_tree(path: Path) -> dict:
    if not path.is_file():
        raise ReconError(f"{path}: stereo calibration file not found; check --stereo-calib")
    suffix = path.suffix.lower()
    if suffix == ".json":
        return _read_plain(path, suffix)
    try:
        return _read_opencv(path)
    except ReconError:
        if suffix == ".xml":
            raise ReconError(f"{path}: cannot read the stereo calibration (not an OpenCV FileStorage XML file); "
                             "fix or re-export it") from None
        return _read_plain(path, suffix)  # YAML written without OpenCV's header


def _plain_matrix(v):
    """A JSON / PyYAML ``{rows, cols, data}`` map -> ndarray; anything else unchanged."""
    if isinstance(v, dict) and "data" in v:
        a = np.asarray(v["data"], dtype=np.float64) if isinstance(v["data"], list) else v["data"]
        r, c = v.get("rows"), v.get("cols")
        if isinstance(a, np.ndarray) and isinstance(r, (int, float)) and isinstance(c, (int, float)) \
                and int(r) * int(c) == a.size:
            a = a.reshape(int(r), int(c))
        return a
    return v


def _flatten(tree: dict, prefix: str = "", where: str = "") -> dict[str, tuple[str, object]]:
    """{normalised name: (name as written, value)}; maps that are not matrices are flattened with
    their name as a prefix (``left: {K: ...}`` -> ``leftk``); the first of equal names wins."""
    out: dict[str, tuple[str, object]] = {}
    for k, v in tree.items():
        v = _plain_matrix(v)
        key, shown = prefix + _norm(k), f"{where}{k}"
        if isinstance(v, dict):
            for kk, vv in _flatten(v, key, shown + ".").items():
                out.setdefault(kk, vv)
        else:
            out.setdefault(key, (shown, v))
    return out


def _numbers(value, name: str, source) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ReconError(f"{source}: {name} is not a matrix of numbers; fix the entry") from None
    if a.dtype == object or not np.isfinite(a).all():
        raise ReconError(f"{source}: {name} is not a matrix of finite numbers; fix the entry")
    return a.ravel()


# --------------------------------------------------------------------------- the calibration
@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A stereo calibration as read (``read_stereo_calibration``), at its own resolution.

    K1, K2: (3, 3) pinhole matrices; D1, D2: OpenCV distortion tuples or None; R: (3, 3), T: (3,)
    mm, right-from-left (``X_right = R @ X_left + T``); size: (W, H) the K's are for, or None when
    the file states none; paths: the file(s) read; unit: how T's unit was decided; names: {K1, D1,
    K2, D2, R, T: the entry's name as found in the file}.
    """

    K1: np.ndarray
    D1: tuple[float, ...] | None
    K2: np.ndarray
    D2: tuple[float, ...] | None
    R: np.ndarray
    T: np.ndarray
    size: tuple[int, int] | None
    paths: tuple[Path, ...]
    unit: str
    names: dict

    @property
    def source(self) -> str:
        """The file(s), as error messages name them."""
        return " + ".join(str(p) for p in self.paths)

    def display(self) -> str:
        """The file(s) as summaries show them (no absolute machine paths)."""
        return " + ".join(display_path(p) for p in self.paths)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    def _base_size(self, width: int, height: int) -> tuple[int, int]:
        return self.size if self.size is not None else assumed_size(self.K1, width, height, self.source)

    def left_intrinsics(self, width: int, height: int) -> Intrinsics:
        """The left camera (K1, D1) for frames of ``width x height``."""
        return rescale(Intrinsics.from_K(self.K1, *self._base_size(width, height), self.D1), width, height,
                       self.source)

    def rig(self, width: int, height: int) -> StereoRig:
        """The ``StereoRig`` for views of ``width x height`` (both K's rescaled alike; ReconError
        naming the file when the calibration's aspect differs from the frames')."""
        base = self._base_size(width, height)
        left = rescale(Intrinsics.from_K(self.K1, *base, self.D1), width, height, self.source)
        right = rescale(Intrinsics.from_K(self.K2, *base, self.D2), width, height, self.source)
        return StereoRig(left.K, left.dist, right.K, right.dist, self.R, self.T, int(width), int(height),
                         source=self.source, note=self.unit)


def _find(entries: dict, key: str):
    for name in NAMES[key]:
        if name in entries:
            return entries[name]
    return None


def _stated_size(entries: dict, source) -> tuple[int, int] | None:
    for name in _SIZE_NAMES:
        if name in entries:
            shown, v = entries[name]
            a = _numbers(v, shown, source)
            if a.size != 2 or (a <= 0).any() or (a != np.round(a)).any():
                raise ReconError(f"{source}: {shown} must be [width, height] in pixels, got {a.tolist()}; fix the entry")
            return int(a[0]), int(a[1])
    for wn, hn in _SIZE_PAIRS:
        if wn in entries and hn in entries:
            w = _numbers(entries[wn][1], entries[wn][0], source)
            h = _numbers(entries[hn][1], entries[hn][0], source)
            if w.size != 1 or h.size != 1 or w[0] <= 0 or h[0] <= 0:
                raise ReconError(f"{source}: {entries[wn][0]}/{entries[hn][0]} must be positive pixel counts; fix them")
            return int(w[0]), int(h[0])
    return None


def _camera_matrix(a: np.ndarray, shown: str, source) -> np.ndarray:
    if a.size == 4:  # fx, fy, cx, cy (Kalibr-style "intrinsics")
        fx, fy, cx, cy = a
        a = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1.0])
    if a.size != 9:
        raise ReconError(f"{source}: {shown} holds {a.size} numbers; a camera matrix needs 9 (3x3) or fx, fy, cx, cy")
    return check_K(a.reshape(3, 3), f"{source}: {shown}")


def _rotation(a: np.ndarray, shown: str, source) -> np.ndarray:
    import cv2

    if a.size == 3:
        return cv2.Rodrigues(a.reshape(3, 1))[0]
    if a.size != 9:
        raise ReconError(f"{source}: {shown} holds {a.size} numbers; R needs 9 (3x3) or 3 (a Rodrigues vector)")
    return a.reshape(3, 3)


def t_unit(T: np.ndarray, unit_value, unit_name: str | None, source) -> tuple[float, str]:
    """(factor to mm, the sentence saying how it was decided) for a translation ``T`` as written."""
    baseline = float(np.linalg.norm(T))
    if unit_value is not None:
        u = str(unit_value).strip().lower()
        if u not in UNITS_MM:
            raise ReconError(f"{source}: {unit_name} {unit_value!r} is not a length unit; use mm, cm or m")
        return UNITS_MM[u], f"T in {u} ({unit_name} field)"
    if 0 < baseline < METRE_BASELINE:
        return 1000.0, (f"T read as metres (no unit field; baseline {baseline:g} < {METRE_BASELINE:g}); add "
                        "unit: mm to the file if it is millimetres")
    return 1.0, "T read as mm (no unit field; baseline >= 1)"


def split_calibration_paths(spec: str) -> list[Path]:
    """``FILE`` or ``FILE1,FILE2`` (an existing file whose name holds a comma is one file)."""
    text = str(spec).strip()
    if not text:
        raise ReconError("--stereo-calib is empty; pass the stereo calibration file (YAML/XML/JSON)")
    if Path(text).expanduser().is_file() or "," not in text:
        return [Path(text).expanduser()]
    return [Path(p.strip()).expanduser() for p in text.split(",") if p.strip()]


def read_stereo_calibration(spec: str | Path | list, distortion_optional: bool = False) -> StereoCalibration:
    """The stereo calibration in ``spec`` (a file, ``FILE1,FILE2``, or a list of files); see the
    module docstring. ReconError naming the file and the entry (with its accepted names) when
    something is missing or malformed. ``distortion_optional``: a missing D1/D2 means none (SCARED's
    ``endoscope_calibration.yaml`` was always read so); else it is an error, since a misspelt
    distortion entry would otherwise be silently dropped."""
    paths = [Path(p) for p in spec] if isinstance(spec, (list, tuple)) else split_calibration_paths(str(spec))
    entries: dict = {}
    for p in paths:
        for k, v in _flatten(_read_tree(p)).items():
            entries.setdefault(k, v)
    source = " + ".join(str(p) for p in paths)
    found: dict[str, tuple[str, np.ndarray]] = {}
    for key in ("K1", "D1", "K2", "D2", "R", "T"):
        hit = _find(entries, key)
        if hit is None and distortion_optional and key in ("D1", "D2"):
            hit = (f"{key} (none: zeros)", [])
        if hit is None:
            raise ReconError(f"{source}: no {key} in the stereo calibration (accepted names: {SPELLINGS[key]}; case "
                             "and _ ignored); add it or rename the entry")
        found[key] = (hit[0], _numbers(hit[1], hit[0], source))
    K1 = _camera_matrix(found["K1"][1], found["K1"][0], source)
    K2 = _camera_matrix(found["K2"][1], found["K2"][0], source)
    D1 = check_dist(found["D1"][1], f"{source}: {found['D1'][0]}")
    D2 = check_dist(found["D2"][1], f"{source}: {found['D2'][0]}")
    R = _rotation(found["R"][1], found["R"][0], source)
    T = found["T"][1]
    if T.size != 3:
        raise ReconError(f"{source}: {found['T'][0]} holds {T.size} numbers; T needs 3 (the right camera's translation)")
    unit = next(((entries[n][0], entries[n][1]) for n in _UNIT_NAMES if n in entries), (None, None))
    factor, note = t_unit(T, unit[1], unit[0], source)
    return StereoCalibration(K1, D1, K2, D2, R, T * factor, _stated_size(entries, source), tuple(paths), note,
                             {k: v[0] for k, v in found.items()})
