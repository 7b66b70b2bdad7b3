"""Camera intrinsics from files or inline specs, one parser per format, and lens undistortion.

``parse_intrinsics(spec, width, height)`` accepts (by the file's suffix):

* ``.json``: ``{"fx", "fy", "cx", "cy"}`` or ``{"K": 3x3}``, optional ``"dist"`` (OpenCV order)
  and ``"width"``/``"height"`` (the resolution the values are for);
* ``.yaml`` / ``.yml`` / ``.xml``: an OpenCV FileStorage calibration: ``M1``/``D1`` (SCARED;
  ``M2``/``D2`` for the right side), ``K1``/``K2``, or the names OpenCV's calibration tools write,
  ``camera_matrix`` / ``distortion_coefficients`` with ``image_width``/``image_height`` (also as
  ROS ``camera_info`` maps with ``data``); optional ``width``/``height``;
* any other file: a text matrix, 9 (3x3), 12 (3x4) or 16 (4x4) numbers, upper-left 3x3 used;
* inline ``fx,fy,cx,cy`` (optionally followed by 4, 5, 8, 12 or 14 distortion coefficients),
  for the frames' resolution.

Values stated for another resolution are rescaled to ``width x height`` when the aspect ratios
agree within 1 % (else a "size mismatch" error). A file (or inline spec) that states no
resolution is taken to be for the frames, unless its principal point is far from their centre:
then it is taken to be for SCARED's 1280x1024 views when it is near their centre (SCARED's files
state no size) and rescaled to the frames, and otherwise refused (the values are for some other,
unstated resolution). Bad input raises ReconError naming the file and the fix.

Undistortion (``Undistorter``) keeps the calibration's K as the camera of the undistorted frames
(``cv2.initUndistortRectifyMap`` with ``newCameraMatrix = K``): the numbers the user gave stay
valid and the image size is unchanged. With barrel distortion (k1 < 0, usual for endoscopes) the
outermost raw pixels fall outside the undistorted frame; with pincushion distortion the corners
have no source pixels and become black (GT depth 0 = unknown there).
``cv2.getOptimalNewCameraMatrix(alpha=0)`` would instead zoom in and change K.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from recon.data.images import resize_depth, resize_image
from recon.data.types import Intrinsics
from recon.errors import ReconError
from recon.fov import resize_mask
from recon.provenance import display_path

SCARED_VIEW_SIZE = (1280, 1024)
ASPECT_TOLERANCE = 0.01  # relative difference of W/H that still counts as the same camera, rescaled
DIST_LENGTHS = (4, 5, 8, 12, 14)  # OpenCV's distortion models
_K_NODES = {"l": ("M1", "K1", "camera_matrix", "cameraMatrix", "K"), "r": ("M2", "K2")}
_D_NODES = {"l": ("D1", "distortion_coefficients", "dist_coeffs", "distCoeffs", "D"), "r": ("D2",)}
_SIZE_NODES = (("width", "height"), ("image_width", "image_height"))
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_INLINE = re.compile(rf"^\s*{_NUMBER}(?:\s*,\s*{_NUMBER})+\s*$")


# --------------------------------------------------------------------------- checks
def check_K(K: np.ndarray, source) -> np.ndarray:
    """Raise ReconError unless K is a finite (3, 3) pinhole matrix with positive focal lengths."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ReconError(f"{source}: malformed intrinsics (need a finite 3x3 K); fix the file")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ReconError(f"{source}: malformed intrinsics (focal length fx={K[0, 0]:g}, fy={K[1, 1]:g}; both "
                         "must be > 0); fix the file")
    return K


def check_dist(dist, source) -> tuple[float, ...] | None:
    """Distortion coefficients as a tuple in OpenCV's order, or None for none / all zero."""
    if dist is None:
        return None
    try:
        d = np.asarray(dist, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ReconError(f"{source}: malformed distortion coefficients (need numbers); fix the file") from None
    if d.size == 0:
        return None
    if d.size not in DIST_LENGTHS or not np.isfinite(d).all():
        raise ReconError(f"{source}: malformed distortion coefficients ({d.size} values); need {DIST_LENGTHS} "
                         "finite numbers in OpenCV order k1, k2, p1, p2[, k3, ...]")
    return tuple(float(v) for v in d) if d.any() else None


def _offcentre(cx: float, cy: float, size: tuple[int, int]) -> float:
    """How far the principal point is from the centre of ``size``: 0 at the centre, 1 at an edge."""
    return max(abs(2 * cx / size[0] - 1), abs(2 * cy / size[1] - 1))


def assumed_size(K: np.ndarray, width: int, height: int, source) -> tuple[int, int]:
    """Resolution a K that states none is for (see the module docstring)."""
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if _offcentre(cx, cy, (width, height)) < 0.25:
        return width, height
    if _offcentre(cx, cy, SCARED_VIEW_SIZE) < 0.25:
        return SCARED_VIEW_SIZE
    if _offcentre(cx, cy, (width, height)) < 0.5:
        return width, height
    raise ReconError(
        f"{source}: principal point ({cx:g}, {cy:g}) is far from the centre of the {width}x{height} frames: the "
        "intrinsics are for another, unstated resolution; state it (JSON width/height, YAML image_width/"
        "image_height) or give K for the frames")


def rescale(intrinsics: Intrinsics, width: int, height: int, source) -> Intrinsics:
    """``intrinsics`` at ``width x height``; ReconError if the aspect ratio differs by > 1 %."""
    if intrinsics.size == (width, height):
        return intrinsics
    a0, a1 = intrinsics.width / intrinsics.height, width / height
    if abs(a0 / a1 - 1) > ASPECT_TOLERANCE:
        raise ReconError(
            f"{source}: size mismatch: intrinsics are for {intrinsics.width}x{intrinsics.height} (aspect {a0:.3f}) "
            f"but the frames are {width}x{height} (aspect {a1:.3f}), which cannot be rescaled; give intrinsics "
            f"for {width}x{height}")
    return intrinsics.scaled(width, height)


def _finish(K, dist, size, width: int, height: int, source) -> Intrinsics:
    K = check_K(K, source)
    dist = check_dist(dist, source)
    if size is None:  # a guess (see assumed_size): scaled like SCARED's own files always were
        return Intrinsics.from_K(K, *assumed_size(K, width, height, source), dist).scaled(width, height)
    w0, h0 = size
    if w0 <= 0 or h0 <= 0:
        raise ReconError(f"{source}: stated image size {w0}x{h0} must be positive; fix the file")
    return rescale(Intrinsics.from_K(K, int(w0), int(h0), dist), width, height, source)


# --------------------------------------------------------------------------- formats
def read_matrix_file(path: str | os.PathLike) -> np.ndarray:
    """A (3, 3) camera matrix from a text file of 9 (3x3), 12 (3x4) or 16 (4x4) numbers."""
    path = Path(path)
    try:
        values = np.array([float(v) for v in path.read_text().replace(",", " ").split()], dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        raise ReconError(f"{path}: malformed intrinsics file (non-numeric entries); write the 3x3 K as "
                         "9 whitespace-separated numbers") from None
    shapes = {9: (3, 3), 12: (3, 4), 16: (4, 4)}
    if values.size not in shapes:
        raise ReconError(f"{path}: malformed intrinsics file ({values.size} numbers); write the 3x3 K as "
                         "9 whitespace-separated numbers (3x4/4x4 also accepted)")
    return check_K(values.reshape(shapes[values.size])[:3, :3], path)


def read_json(path: str | os.PathLike, width: int, height: int) -> Intrinsics:
    """JSON ``{fx, fy, cx, cy}`` or ``{K}``, optional ``dist``, ``width``, ``height``."""
    path = Path(path)
    expected = '{"fx": .., "fy": .., "cx": .., "cy": ..} or {"K": 3x3} (optionally "dist", "width", "height")'
    try:
        d = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        raise ReconError(f"{path}: malformed intrinsics file (not JSON); expected {expected}") from None
    if not isinstance(d, dict):
        raise ReconError(f"{path}: malformed intrinsics file (not a JSON object); expected {expected}")
    try:
        if "K" in d:
            K = np.asarray(d["K"], dtype=np.float64)
            if K.shape not in ((3, 3), (3, 4), (4, 4)):
                raise ValueError
            K = K[:3, :3]
        else:
            missing = [k for k in ("fx", "fy", "cx", "cy") if k not in d]
            if missing:
                raise ReconError(f"{path}: malformed intrinsics file (missing {', '.join(missing)}); expected {expected}")
            fx, fy, cx, cy = (float(d[k]) for k in ("fx", "fy", "cx", "cy"))
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        size = None
        if "width" in d or "height" in d:
            size = (int(d["width"]), int(d["height"]))
    except (ValueError, KeyError, TypeError):
        raise ReconError(f"{path}: malformed intrinsics file; expected {expected}") from None
    return _finish(K, d.get("dist"), size, width, height, path)


def _node_matrix(node) -> np.ndarray | None:
    """An OpenCV matrix node, a plain sequence, or a ROS-style ``{rows, cols, data}`` map."""
    if node.empty():
        return None
    if node.isMap():
        data = node.getNode("data")
        if data.empty():
            return node.mat()
        node = data
    if node.isSeq():
        return np.array([node.at(j).real() for j in range(node.size())], dtype=np.float64)
    return node.mat()


def _open_storage(path: Path):
    """An open ``cv2.FileStorage`` for reading; ReconError naming the file when it is not one."""
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except Exception:  # cv2.error, or SystemError from the OpenCV bindings on parse errors
        ok = False
    if not ok:
        raise ReconError(f"{path}: malformed calibration file (not an OpenCV FileStorage YAML/XML); "
                         "fix or restore it")
    return fs


def opencv_nodes(path: str | os.PathLike, names: tuple[str, ...]) -> dict[str, np.ndarray | None]:
    """The named matrix nodes of an OpenCV FileStorage file (None where a node is missing)."""
    fs = _open_storage(Path(path))
    try:
        return {n: _node_matrix(fs.getNode(n)) for n in names}
    finally:
        fs.release()


def read_opencv(path: str | os.PathLike, width: int, height: int, side: str = "l") -> Intrinsics:
    """An OpenCV FileStorage calibration (YAML/XML): K, distortion and stated size of ``side``."""
    path = Path(path)
    fs = _open_storage(path)
    try:
        K = next((m for m in (_node_matrix(fs.getNode(n)) for n in _K_NODES[side]) if m is not None), None)
        dist = next((m for m in (_node_matrix(fs.getNode(n)) for n in _D_NODES[side]) if m is not None), None)
        size = None
        for wn, hn in _SIZE_NODES:
            w, h = fs.getNode(wn), fs.getNode(hn)
            if not w.empty() and not h.empty():
                size = (int(w.real()), int(h.real()))
                break
    finally:
        fs.release()
    if K is None:
        raise ReconError(f"{path}: calibration has no {' or '.join(_K_NODES[side])} matrix; add the camera matrix "
                         "or fix the node names")
    if np.size(K) != 9:
        raise ReconError(f"{path}: malformed intrinsics ({np.size(K)} values in the camera matrix, need 3x3); fix the file")
    return _finish(np.asarray(K, np.float64).reshape(3, 3), dist, size, width, height, path)


def read_intrinsics_file(path: str | os.PathLike, width: int, height: int, side: str = "l") -> Intrinsics:
    """Intrinsics at ``width x height`` from one file, by its suffix (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise ReconError(f"{path}: intrinsics file not found; check the path")
    suffix = path.suffix.lower()
    if suffix == ".json":
        return read_json(path, width, height)
    if suffix in (".yaml", ".yml", ".xml"):
        return read_opencv(path, width, height, side)
    return _finish(read_matrix_file(path), None, None, width, height, path)


def parse_inline(spec: str, width: int, height: int) -> Intrinsics:
    """``fx,fy,cx,cy[,k1,k2,p1,p2[,k3...]]`` for the frames' resolution."""
    values = [float(v) for v in spec.split(",")]
    if len(values) - 4 not in (0,) + DIST_LENGTHS:
        raise ReconError(f"--intrinsics {spec!r}: need fx,fy,cx,cy (4 numbers, optionally followed by 4, 5, 8, 12 or "
                         f"14 distortion coefficients), got {len(values)} numbers")
    fx, fy, cx, cy = values[:4]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    source = f"--intrinsics {spec!r}"
    return _finish(K, values[4:] or None, None, width, height, source)


def parse_intrinsics(spec: str | os.PathLike, width: int, height: int, side: str = "l") -> Intrinsics:
    """Intrinsics at ``width x height`` from a file path or an inline ``fx,fy,cx,cy`` spec."""
    text = str(spec).strip()
    if not text:
        raise ReconError("--intrinsics is empty; pass a file (K.txt, calibration.yaml, intrinsics.json) or fx,fy,cx,cy")
    path = Path(text).expanduser()
    if path.is_file():
        return read_intrinsics_file(path, width, height, side)
    if _INLINE.match(text):
        return parse_inline(text, width, height)
    raise ReconError(f"{text}: intrinsics file not found (and not an inline fx,fy,cx,cy); check the path")


def find_intrinsics_file(folder: Path, names) -> Path | None:
    """The first of ``names`` that is a file in ``folder``, or None."""
    for name in names:
        p = Path(folder) / name
        if p.is_file():
            return p
    return None


def resolve_intrinsics(spec, folder: Path, names, width: int, height: int,
                       missing: str | None) -> tuple[Intrinsics | None, str | None]:
    """(intrinsics at ``width x height``, where they came from) for a sequence of plain frames.

    ``spec`` (an ``Intrinsics``, a file, or inline ``fx,fy,cx,cy``) wins; else the first of
    ``names`` found in ``folder``; else ReconError(``missing``), or (None, None) if ``missing`` is None.
    """

    if isinstance(spec, Intrinsics):
        return rescale(spec, width, height, "the given intrinsics"), "given"
    if spec is not None:
        return parse_intrinsics(spec, width, height), display_path(spec) if Path(str(spec)).is_file() else "inline"
    found = find_intrinsics_file(folder, names)
    if found is not None:
        return read_intrinsics_file(found, width, height), display_path(found)
    if missing is not None:
        raise ReconError(missing)
    return None, None


def describe(intrinsics: Intrinsics | None) -> str:
    """One line for messages and summaries: ``fx=.. fy=.. cx=.. cy=.. (WxH)[, dist=(...)]``."""
    if intrinsics is None:
        return "unknown"
    k = intrinsics
    text = f"fx={k.fx:.6g} fy={k.fy:.6g} cx={k.cx:.6g} cy={k.cy:.6g} ({k.width}x{k.height})"
    return text + (f", dist=({', '.join(f'{d:.6g}' for d in k.dist)})" if k.has_distortion else "")


# --------------------------------------------------------------------------- working view
FitMode = Literal["resize", "crop", "pad"]  # resize: same aspect, the whole frame


@dataclass(frozen=True)
class WorkingView:
    """How frames of ``frame_size`` become the networks' working images of ``size`` (both (W, H)):
    the pixel box ``box = (x0, y0, w, h)`` of the frame is cut out, then resized to ``size``. The
    box may reach beyond the frame (``fit = "pad"``): those pixels are 0 (black, unknown depth,
    outside the field of view).

    The one formula of the working camera (``K``): a crop shifts the principal point by the box's
    corner, a resize scales focal length and principal point by ``size / box`` (the project's
    multiplicative convention, ``Intrinsics.scaled``): ``fx' = fx * sx``, ``cx' = (cx - x0) * sx``,
    ``sx = W' / w`` (and the same in y). The box has the working aspect up to the rounding of its
    integer sides, so ``sx`` and ``sy`` differ by less than a pixel's worth: the image is not
    squashed (before, a 16:9 frame went to 5:4 as is, fx and fy scaled by 0.167 and 0.237).
    """

    frame_size: tuple[int, int]
    box: tuple[int, int, int, int]
    size: tuple[int, int]
    fit: FitMode

    @property
    def is_whole_frame(self) -> bool:
        """The box is the whole frame: a plain resize (the path of same-aspect inputs)."""
        return self.box == (0, 0, self.frame_size[0], self.frame_size[1])

    @property
    def scale(self) -> tuple[float, float]:
        """(sx, sy) working px per frame px."""
        return self.size[0] / self.box[2], self.size[1] / self.box[3]

    def intrinsics(self, native: Intrinsics) -> Intrinsics:
        """The working camera of ``native`` (the frames' pinhole intrinsics at ``frame_size``)."""
        if tuple(native.size) != tuple(self.frame_size):
            native = native.scaled(*self.frame_size)
        if self.is_whole_frame:
            return native.scaled(*self.size)
        x0, y0 = self.box[:2]
        sx, sy = self.scale
        return Intrinsics(native.fx * sx, native.fy * sy, (native.cx - x0) * sx, (native.cy - y0) * sy,
                          int(self.size[0]), int(self.size[1]), native.dist)

    def cut(self, array: np.ndarray, fill=0) -> np.ndarray:
        """(H, W, ...) at ``frame_size`` -> the box's pixels (h, w, ...), ``fill`` outside the frame."""
        x0, y0, w, h = self.box
        H, W = array.shape[:2]
        if (W, H) != tuple(self.frame_size):
            raise ValueError(f"array of {W}x{H} for a working view of {self.frame_size[0]}x{self.frame_size[1]} frames")
        out = np.full((h, w) + array.shape[2:], fill, dtype=array.dtype)
        sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(W, x0 + w), min(H, y0 + h)
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = array[sy0:sy1, sx0:sx1]
        return out

    def image(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) float32 frame -> (size[1], size[0], 3) working image."""

        return resize_image(self.cut(image), self.size)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) depth (0 = unknown) -> working size, nearest (unknown stays unknown)."""

        return resize_depth(self.cut(depth, 0), self.size)

    def mask(self, mask: np.ndarray) -> np.ndarray:
        """(H, W) bool valid mask at ``frame_size`` -> working size (outside the frame: invalid)."""

        return resize_mask(self.cut(mask.astype(bool), False), self.size)

    def kept(self, mask: np.ndarray) -> float:
        """Share of the valid pixels of ``mask`` ((H, W) bool at ``frame_size``) inside the box."""
        total = int(np.count_nonzero(mask))
        return float(np.count_nonzero(self.cut(mask.astype(bool), False)) / total) if total else 0.0

    def summary(self) -> dict:
        x0, y0, w, h = self.box
        return {"frame_size": list(self.frame_size), "size": list(self.size), "fit": self.fit,
                "box": {"x0": x0, "y0": y0, "width": w, "height": h}}

    def describe(self) -> str:
        x0, y0, w, h = self.box
        what = {"resize": "resized", "crop": "cropped", "pad": "padded"}[self.fit]
        return (f"working view {self.size[0]}x{self.size[1]}: {self.frame_size[0]}x{self.frame_size[1]} frames "
                f"{what} to the box x {x0}..{x0 + w}, y {y0}..{y0 + h} ({w}x{h}) and resized")


def working_view(frame_size: tuple[int, int], size: tuple[int, int], view_box: tuple[int, int, int, int] | None = None,
                 fit: str = "crop") -> WorkingView:
    """The ``WorkingView`` of frames of ``frame_size`` for networks of ``size`` (both (W, H)).

    Same aspect (the box of the working aspect is the whole frame after rounding): a plain
    resize, as before. Otherwise ``crop``: the largest box of the working aspect inside the frame,
    centred on ``view_box`` (x0, y0, x1, y1: the field of view's bounding box; default the frame)
    and shifted to stay inside; ``pad``: the smallest box of the working aspect around the whole
    frame, centred (the bars are outside the field of view).

    Why crop is the default (``--fit``), measured with the demo model (160x128) on 16:9 synthetic
    clips with square pixels (560x448 renders cut to 560x316, 40 frames, abdomen and colon, with
    and without a circular field of view of radius 0.47 x 448 px, seeds 0-2, mean abs_rel of the
    depth over the evaluated pixels / Sim(3) ATE mm), crop vs pad: abdomen + circle 0.067 / 2.24
    vs 0.070 / 1.98; abdomen 0.072 / 1.52 vs 0.074 / 1.19; colon + circle 0.231 / 2.19 vs 0.271 /
    3.48; colon 0.213 / 1.43 vs 0.281 / 2.55. Crop gives the better depth on all four (the view
    spans 1.4x the working pixels) and the better trajectory in the colon, pad the better one in
    the abdomen; crop keeps 98 % of the circular view (the disc is wider than the 5:4 box) and
    70.5 % of a borderless 16:9 frame, pad all of it (``WorkingView.kept``; both stated per run).
    ``benchmarks/fov_fit.py`` reproduces it (``benchmarks/results/fov_fit.json``).
    """
    W, H = int(frame_size[0]), int(frame_size[1])
    a = size[0] / size[1]
    cw, ch = min(W, int(round(H * a))), min(H, int(round(W / a)))
    if (cw, ch) == (W, H):
        return WorkingView((W, H), (0, 0, W, H), tuple(size), "resize")
    if fit == "pad":
        pw, ph = max(W, int(round(H * a))), max(H, int(round(W / a)))
        return WorkingView((W, H), (-((pw - W) // 2), -((ph - H) // 2), pw, ph), tuple(size), "pad")
    if fit != "crop":
        raise ValueError(f"fit {fit!r}: expected crop or pad")
    x0, y0, x1, y1 = view_box if view_box is not None else (0, 0, W, H)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    bx = int(np.clip(round(cx - cw / 2), 0, W - cw))
    by = int(np.clip(round(cy - ch / 2), 0, H - ch))
    return WorkingView((W, H), (bx, by, cw, ch), tuple(size), "crop")
