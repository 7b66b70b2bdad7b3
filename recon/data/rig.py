"""The calibrated stereo rig of a sequence (a data type: ``Sequence.stereo_rig``; matching is
``recon.stereo``'s).

Conventions (OpenCV, as ``stereoCalibrate`` and SCARED's ``endoscope_calibration.yaml``):
``X_right = R @ X_left + T`` (T in mm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recon.errors import ReconError


def checked_matrix(a, shape: tuple[int, ...], name: str, source: str) -> np.ndarray:
    try:
        m = np.asarray(a, dtype=np.float64).reshape(shape)
    except (ValueError, TypeError):
        raise ReconError(f"{source}: {name} must hold {int(np.prod(shape))} numbers; fix the calibration") from None
    if not np.isfinite(m).all():
        raise ReconError(f"{source}: {name} has NaN/inf entries; fix the calibration")
    return m


def _distortion(d, name: str, source: str) -> np.ndarray:
    d = np.zeros(0) if d is None else np.asarray(d, dtype=np.float64).ravel()
    if d.size not in (0, 4, 5, 8, 12, 14) or not np.isfinite(d).all():
        raise ReconError(f"{source}: {name} must be 4, 5, 8, 12 or 14 finite OpenCV distortion coefficients "
                         f"(got {d.size}); fix the calibration")
    return np.zeros(5) if d.size == 0 else d


@dataclass(frozen=True, eq=False)
class StereoRig:
    """A calibrated stereo pair at ``width x height`` pixels (the resolution the K's are for).

    K_left, K_right: (3, 3) pinhole matrices (pixel-centre coordinates). D_left, D_right: OpenCV
    distortion vectors (4-14 values; zeros or empty for none). R: (3, 3) and T: (3,) mm, the
    right-from-left extrinsics: ``X_right = R @ X_left + T``. ``source`` names where the rig came
    from, for error messages; ``note`` says how T's unit was decided (``recon.data.stereo_calib``).
    Invalid values raise ReconError on construction.
    """

    K_left: np.ndarray
    D_left: np.ndarray
    K_right: np.ndarray
    D_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    width: int
    height: int
    source: str = field(default="stereo rig", compare=False)
    note: str = field(default="T in mm", compare=False)

    def __post_init__(self):
        src = self.source
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen dataclass)
        for name in ("K_left", "K_right"):
            K = checked_matrix(getattr(self, name), (3, 3), name, src)
            if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
                raise ReconError(f"{src}: {name} is not a pinhole matrix with fx, fy > 0; fix the calibration")
            put(name, K)
        put("D_left", _distortion(self.D_left, "D_left", src))
        put("D_right", _distortion(self.D_right, "D_right", src))
        R = checked_matrix(self.R, (3, 3), "R", src)
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
            raise ReconError(f"{src}: R is not a rotation matrix (orthonormal, det +1); fix the calibration")
        put("R", R)
        T = checked_matrix(self.T, (3,), "T", src)
        if np.linalg.norm(T) < 1e-6:
            raise ReconError(f"{src}: T is zero (no stereo baseline); fix the calibration")
        put("T", T)
        if not all(isinstance(v, (int, np.integer)) and v > 0 for v in (self.width, self.height)):
            raise ReconError(f"{src}: image size {self.width}x{self.height} must be positive integers")
        put("width", int(self.width))
        put("height", int(self.height))

    @property
    def baseline_mm(self) -> float:
        """Distance between the two camera centres, mm."""
        return float(np.linalg.norm(self.T))

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    def scaled(self, width: int, height: int) -> "StereoRig":
        """The same rig for images resized to ``width x height``: K's scaled multiplicatively (as
        ``Intrinsics.scaled``); distortion (normalised coordinates) and extrinsics unchanged."""
        S = np.diag([width / self.width, height / self.height, 1.0])
        return StereoRig(S @ self.K_left, self.D_left, S @ self.K_right, self.D_right, self.R, self.T,
                         int(width), int(height), self.source, self.note)

    def info(self, calibration: str | None, right_view: str | None) -> "StereoInfo":
        """What ``recon info`` and a run's summary state about the rig; ``calibration`` and
        ``right_view`` say where the rig and the right frames come from (display paths)."""
        return StereoInfo(round(self.baseline_mm, 6), [round(float(t), 6) for t in self.T], [self.width, self.height],
                          self.note, calibration, right_view)


@dataclass(frozen=True)
class StereoInfo:
    """A sequence's stereo rig as ``recon info`` and ``summary.json`` state it: baseline (mm), T (mm),
    the views' size, how T's unit was decided, the calibration file(s) and the right view; or only
    ``unusable`` (why the calibration makes no rig) with the other fields None."""

    baseline_mm: float | None
    T_mm: list[float] | None
    size: list[int] | None
    T_unit: str | None
    calibration: str | None
    right_view: str | None
    unusable: str | None = None

    def to_dict(self) -> dict:
        if self.unusable is not None:
            return {"unusable": self.unusable}
        return {"baseline_mm": self.baseline_mm, "T_mm": self.T_mm, "size": self.size, "T_unit": self.T_unit,
                "calibration": self.calibration, "right_view": self.right_view}
