"""Typed containers that flow through the pipelines: ``Intrinsics``, ``Frame``, ``Sequence``.

Units: depth in millimetres, poses camera-to-world (``T_world_cam``) in millimetres, images RGB
float32 in [0, 1]. Invalid GT depth is 0 (``Frame.depth_valid`` gives the mask).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator

import numpy as np
from recon.errors import ReconError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of images of ``width x height`` pixels (pixel-centre coordinates).

    ``dist``: lens distortion coefficients in OpenCV's order (k1, k2, p1, p2[, k3[, k4, k5, k6
    [, s1, s2, s3, s4[, tx, ty]]]]), acting on normalised coordinates; None (or all zero) for a
    pinhole camera.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] | None = None

    @property
    def has_distortion(self) -> bool:
        """Whether non-zero distortion coefficients are known."""
        return self.dist is not None and any(d != 0 for d in self.dist)

    @property
    def pinhole(self) -> "Intrinsics":
        """The same K without distortion coefficients (the camera of undistorted frames)."""
        return replace(self, dist=None)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera with the image resized to ``width x height``.

        Multiplicative convention (``fx * W'/W``, ``cx * W'/W``), as the normalised SCARED
        intrinsics; see ``recon.geometry``. ``dist`` is kept: it acts on normalised coordinates.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height), self.dist)

    def flipped_horizontally(self) -> "Intrinsics":
        """Intrinsics after mirroring the image left-right: pixel u -> W - 1 - u.

        Mirroring x -> -x flips the sign of the distortion terms odd in x (p2, s1, s2).
        """
        dist = self.dist
        if dist is not None:
            dist = tuple(-d if j in (3, 8, 9) else d for j, d in enumerate(dist))
        return replace(self, cx=self.width - 1 - self.cx, dist=dist)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int, dist=None) -> "Intrinsics":
        """From a (3, 3) K (skew ignored) and optional distortion coefficients (any array shape)."""
        K = np.asarray(K, dtype=np.float64)
        if dist is not None:
            dist = tuple(float(d) for d in np.asarray(dist, dtype=np.float64).ravel())
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height),
                   dist or None)

    @classmethod
    def scared_normalised(cls, width: int, height: int) -> "Intrinsics":
        """The reference's fixed approximation: fx = 0.82 W, fy = 1.02 H, principal point at the centre."""
        return cls(0.82 * width, 1.02 * height, 0.5 * width, 0.5 * height, int(width), int(height))

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height,
                "dist": list(self.dist) if self.dist is not None else None}


@dataclass
class Frame:
    """One frame of a sequence.

    image: (H, W, 3) float32 RGB in [0, 1]. depth: (H, W) float32 mm, 0 where unknown.
    T_world_cam: (4, 4) float64 camera-to-world, mm.
    """

    index: int
    image: np.ndarray
    intrinsics: Intrinsics | None  # of this image (pinhole when undistorted); None if the sequence has none
    depth: np.ndarray | None = None
    T_world_cam: np.ndarray | None = None

    @property
    def depth_valid(self) -> np.ndarray | None:
        """(H, W) bool mask of known GT depth, or None without GT."""
        if self.depth is None:
            return None
        return np.isfinite(self.depth) & (self.depth > 0)


class Sequence(abc.ABC):
    """An ordered, lazily loaded endoscopic sequence.

    Subclasses implement ``__len__`` and ``_load_image`` (and, where the data has them,
    ``_load_depth`` / ``_load_pose``). Frames are read on access, so iterating a sequence of
    any length keeps memory flat.

    Camera: subclasses assign ``self.intrinsics = <calibration at the native resolution>``; that
    value, possibly with distortion coefficients, is kept as ``calibration``. When it has non-zero
    coefficients and ``undistort`` is on, ``frame()`` undistorts images and GT depth with one remap
    table per output size (``Undistorter``: same K, same size) and
    ``intrinsics`` reads back the pinhole K (``dist=None``) of the frames ``frame()`` returns.
    ``_load_image`` / ``_load_depth`` stay raw. ``calibration`` is None only for sequences opened
    without intrinsics (``require_intrinsics=False``, for ``recon predict``).

    Frame numbers: position ``i`` (what ``frame(i)`` takes) holds frame number ``frame_ids[i]``
    (strictly increasing): the number in the file name for SCARED (``0000000390.png`` -> 390)
    and Hamlyn, the position for videos and plain folders (whose names may be anything, e.g.
    timestamps). Temporal neighbours are paired by number (``neighbour``), never by position,
    so a missing file shows up as a gap (``gaps``) instead of a silent two-frame step.

    Bad frames (``recon.data.badframes``): a reader raises ``BadFrameError`` for a frame it cannot
    use; with a rule attached (``guard_frames``: ``--on-bad-frame``) ``frame(i)`` raises
    ``SkippedFrame`` instead, and the frame keeps its position: the others are not renumbered.
    """

    name: str
    calibration: Intrinsics | None = None  # as read, at the native resolution, with any distortion
    undistort: bool = True  # undistort frames when ``calibration`` has distortion coefficients
    intrinsics_source: str | None = None  # where the calibration came from (file, "inline", ...)
    right_view: "RightView | None" = None  # noqa: F821 (recon.data.stereo_input): a right view attached to any layout
    root: Path | None = None
    gt_mesh_path: Path | None = None
    bad_frames: BadFrames | None = None  # noqa: F821 (recon.data.badframes.guard_frames attaches the rule)

    @property
    def intrinsics(self) -> Intrinsics | None:
        """Intrinsics of the frames ``frame()`` returns at the native resolution: the calibration,
        or its pinhole K (``dist=None``) when frames are undistorted."""
        return self.calibration.pinhole if self.undistorting else self.calibration

    @intrinsics.setter
    def intrinsics(self, value: Intrinsics | None) -> None:
        self.calibration = value
        self._undistorters = {}

    @property
    def undistorting(self) -> bool:
        """Whether ``frame()`` undistorts (distortion coefficients known and ``undistort`` on)."""
        return bool(self.undistort and self.calibration is not None and self.calibration.has_distortion)

    def _undistorter(self, size: tuple[int, int]):
        """The cached remap table for frames of ``size = (W, H)``."""
        cache = self.__dict__.setdefault("_undistorters", {})
        key = (self.calibration, tuple(size))
        if key not in cache:
            cache.clear()  # one calibration at a time; tables of other sizes are rebuilt on demand
            cache[key] = Undistorter(self.calibration.scaled(*size))
        return cache[key]

    def timestamps(self) -> np.ndarray | None:
        """(N,) float64 time of each frame in seconds from the first, or None when unknown."""
        return None

    @property
    def frame_ids(self) -> list[int]:
        """Frame number of each position (see the class docstring); default: the positions."""
        ids = self.__dict__.get("_frame_ids")
        return list(range(len(self))) if ids is None else ids

    @frame_ids.setter
    def frame_ids(self, value) -> None:
        ids = [int(v) for v in value]
        if any(b <= a for a, b in zip(ids, ids[1:])):
            raise ValueError(f"{getattr(self, 'name', 'sequence')}: frame numbers must increase strictly")
        self._frame_ids = ids
        self._positions = {f: i for i, f in enumerate(ids)}

    def position_of(self, frame_id: int) -> int | None:
        """Position of frame number ``frame_id``, or None when the sequence lacks it."""
        positions = self.__dict__.get("_positions")
        if positions is None:  # default numbering: frame number = position
            return int(frame_id) if 0 <= int(frame_id) < len(self) else None
        return positions.get(int(frame_id))

    def neighbour(self, i: int, offset: int) -> int | None:
        """Position of the frame numbered ``frame_ids[i] + offset``, or None when it is missing."""
        return self.position_of(self.frame_ids[i] + int(offset))

    def gaps(self, n: int | None = None) -> list[tuple[int, int]]:
        """``(frame number, next frame number present)`` for each pair of consecutive positions
        among the first ``n`` (default all) whose numbers are not consecutive."""
        ids = self.frame_ids[:n]
        return [(a, b) for a, b in zip(ids, ids[1:]) if b != a + 1]

    def one_frame_pairs(self, n: int | None = None) -> list[int]:
        """Positions ``k`` (among the first ``n``) whose next position holds the next frame number:
        the pairs ``(k, k + 1)`` that make one-frame motions (the others span a gap)."""
        ids = self.frame_ids[:n]
        return [k for k in range(len(ids) - 1) if ids[k + 1] == ids[k] + 1]

    def frame_steps(self, n: int | None = None) -> np.ndarray:
        """(n,) int64 frame numbers of the first ``n`` positions minus the first one: the
        frame-rate clock in frames (``/ fps`` gives seconds; missing frames leave gaps)."""
        ids = np.asarray(self.frame_ids[:n], dtype=np.int64)
        return ids - ids[0] if len(ids) else ids

    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def _load_image(self, i: int) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] at the native resolution."""
    def _load_depth(self, i: int) -> np.ndarray | None:
        """(H, W) float32 mm at the native resolution, 0 where unknown; None without GT."""
        return None

    def _load_pose(self, i: int) -> np.ndarray | None:
        """(4, 4) camera-to-world in mm, or None without GT."""
        return None

    def stereo_rig(self) -> "StereoRig | None":  # noqa: F821 (recon.data.rig)
        """The calibrated stereo rig (``recon.data.rig.StereoRig``) at the native resolution, when
        the sequence has both a right view and its calibration (its own, as SCARED's, or an
        attached ``right_view``); else None."""
        return self.right_view.rig if self.right_view is not None else None

    def _load_right_image(self, i: int) -> np.ndarray | None:
        """Right view of frame i: (H, W, 3) float32 RGB in [0, 1], native resolution, raw
        (distorted, unrectified); None without a right view."""
        return self.right_view.image(i) if self.right_view is not None else None

    def _stereo_origin(self) -> tuple[str | None, str | None]:
        """(where the rig's calibration came from, where the right view is read from), for summaries."""
        rv = self.right_view
        return (rv.calibration, rv.description) if rv is not None else (None, None)

    def stereo_info(self) -> "StereoInfo | None":  # noqa: F821 (recon.data.rig)
        """The stereo rig as ``recon info`` states it (``recon.data.rig.StereoInfo``: baseline in mm,
        T's unit, the calibration file, the right view), None without one, or one whose ``unusable``
        says why the calibration cannot make a rig (stated instead of raised: a run's summary is
        written at its end)."""
        from recon.data.rig import StereoInfo  # local: keeps import light

        try:
            rig = self.stereo_rig()
        except ReconError as exc:
            return StereoInfo(None, None, None, None, None, None, unusable=str(exc))
        return None if rig is None else rig.info(*self._stereo_origin())

    @property
    def has_depth(self) -> bool:
        return False

    @property
    def has_poses(self) -> bool:
        return False

    def frame(self, i: int, size: tuple[int, int] | None = None, with_depth: bool = True) -> Frame:
        """Frame ``i``; with ``size = (W, H)`` image and depth are resized and K rescaled.

        Undistortion (see the class docstring) runs after the resize, at the output size: the
        area filter of a downscale comes first, and the distortion coefficients act on
        normalised coordinates, so they hold at any size.
        """
        from recon.data.images import resize_depth, resize_image  # local: keeps import light

        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for {self.name} ({n} frames)")
        i = i % n
        image = self._guarded_image(i)
        depth = self._load_depth(i) if (with_depth and self.has_depth) else None
        K = self.calibration
        if size is not None and tuple(size) != (image.shape[1], image.shape[0]):
            image = resize_image(image, size)
            if depth is not None:
                depth = resize_depth(depth, size)
            K = K.scaled(*size) if K is not None else None
        if self.undistorting:
            und = self._undistorter((image.shape[1], image.shape[0]))
            image, K = und.image(image), und.output_intrinsics
            depth = und.depth(depth) if depth is not None else None
        return Frame(index=i, image=image, intrinsics=K, depth=depth,
                     T_world_cam=self._load_pose(i) if self.has_poses else None)

    def _guarded_image(self, i: int) -> np.ndarray:
        """``_load_image(i)`` under the bad-frame rule (``bad_frames``, ``recon.data.badframes``):
        a bad frame raises ``SkippedFrame`` (known ones without being read again), or the error
        that stops the command; without a rule the reader's ``BadFrameError`` itself."""
        from recon.data.badframes import BadFrameError  # local: keeps import light

        log = self.bad_frames
        if log is not None and log.is_bad(i):
            raise log.skipped(i)
        try:
            return self._load_image(i)
        except BadFrameError as exc:
            if log is None:
                raise
            raise log.record(i, self.frame_ids[i], exc) from None

    def gt_depth(self, i: int) -> np.ndarray | None:
        """GT depth (H, W) mm of frame ``i`` at the native resolution, undistorted as ``frame(i)``
        would, without decoding the image; None without GT."""
        if not self.has_depth:
            return None
        depth = self._load_depth(i % len(self))
        if depth is not None and self.undistorting:
            depth = self._undistorter((depth.shape[1], depth.shape[0])).depth(depth)
        return depth

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self.frame(i)

    def poses(self) -> np.ndarray | None:
        """All GT camera-to-world poses (N, 4, 4), or None."""
        if not self.has_poses:
            return None
        return np.stack([self._load_pose(i) for i in range(len(self))])

    def summary(self) -> dict:
        """What the sequence holds. ``intrinsics``: those of the frames ``frame()`` returns;
        ``undistorted``: whether frames are undistorted, ``distortion``: the coefficients known
        (OpenCV order; None when there are none), applied or not; ``frame_numbers``: the first and
        last frame number, ``missing_frames``: how many numbers between them have no frame."""
        from recon.provenance import display_path  # no absolute machine paths in summaries

        cal = self.calibration
        ids, gaps = self.frame_ids, self.gaps()
        stereo = self.stereo_info()
        return {
            "name": self.name,
            "root": display_path(self.root),
            "frames": len(self),
            "frame_numbers": [ids[0], ids[-1]] if ids else None,
            "missing_frames": sum(b - a - 1 for a, b in gaps),  # inside the numbered range
            "intrinsics": self.intrinsics.to_dict() if self.intrinsics is not None else None,
            "intrinsics_source": self.intrinsics_source,
            "undistorted": self.undistorting,
            "distortion": list(cal.dist) if cal is not None and cal.has_distortion else None,
            "gt_depth": self.has_depth,
            "gt_poses": self.has_poses,
            "gt_mesh": display_path(self.gt_mesh_path),
            "stereo": stereo.to_dict() if stereo is not None else None,
        }


# --------------------------------------------------------------------------- undistortion
@dataclass
class Undistorter:
    """One remap table for frames of ``intrinsics.size``: raw (distorted) -> pinhole, same K.

    Built once per sequence and output size (``Sequence.frame`` caches them).
    """

    intrinsics: Intrinsics  # with the distortion coefficients, at the output size
    _maps: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False)

    def __post_init__(self):
        import cv2

        if not self.intrinsics.has_distortion:
            raise ValueError("Undistorter needs non-zero distortion coefficients")
        K = self.intrinsics.K
        dist = np.asarray(self.intrinsics.dist, np.float64)
        # float maps: exact nearest-neighbour lookup for depth (fixed-point maps would floor)
        self._maps = cv2.initUndistortRectifyMap(K, dist, None, K, self.intrinsics.size, cv2.CV_32FC1)

    @property
    def output_intrinsics(self) -> Intrinsics:
        """Pinhole intrinsics of the undistorted frames (``dist=None``)."""
        return self.intrinsics.pinhole

    def image(self, image: np.ndarray) -> np.ndarray:
        """(H, W, C) raw frame -> undistorted (H, W, C), bilinear; pixels with no source are 0."""
        import cv2

        self._check(image)
        out = cv2.remap(image, *self._maps, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return out.reshape(image.shape)  # cv2 drops a trailing channel axis of size 1

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) GT depth (mm, 0 = unknown) -> undistorted, nearest-neighbour (Z is unchanged by the
        remap: the pixel moves, the 3D point does not); pixels with no source are 0."""
        import cv2

        self._check(depth)
        return cv2.remap(depth, *self._maps, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)

    def _check(self, array: np.ndarray) -> None:
        if (array.shape[1], array.shape[0]) != self.intrinsics.size:
            raise ValueError(f"array of {array.shape[1]}x{array.shape[0]} for an undistortion table of "
                             f"{self.intrinsics.width}x{self.intrinsics.height}")

    def summary(self) -> dict:
        return {"method": "cv2.initUndistortRectifyMap, new K = calibration K (same size)",
                "dist": list(self.intrinsics.dist)}
