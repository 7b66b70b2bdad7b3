"""The field-of-view and working-view options, declared once for every command that reads frames
(``recon run``, ``recon adapt``; ``recon predict`` shows the same help), and the stereo input
options (``StereoInputConfig``: ``recon run``, ``recon info``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from recon.cliargs import option

MASK_HELP = ("the scope's field of view: auto = found from the video once (its dark border: a circle, a rounded "
             "rectangle or none; static overlays such as burnt-in text); none = every pixel valid; FILE = a PNG of "
             "the frames' size, nonzero = valid. Pixels outside get no depth and are never fused, tracked or "
             "evaluated")
FIT_HELP = ("frames whose aspect differs from the working size: crop = the largest box of the working aspect, "
            "centred on the field of view (measured better: recon.data.intrinsics.working_view); pad = the whole "
            "frame with masked bars")

FitChoice = Literal["crop", "pad"]


def data_root_option():
    """The ``--data-root`` field: where sequence specs are looked up."""
    return option(None, "data root that specs are looked up in", default_text="$RECON_DATA, else ./data")


def intrinsics_option():
    """The ``--intrinsics`` field: a camera replacing the sequence's own."""
    return option(None, "camera intrinsics replacing the sequence's own: a 3x3 text matrix, an OpenCV YAML/XML "
                  "calibration (M1/D1, camera_matrix/distortion_coefficients), a JSON {fx, fy, cx, cy[, dist], "
                  "width, height}, or fx,fy,cx,cy inline; values for another resolution are rescaled",
                  metavar="FILE|fx,fy,cx,cy")


def undistort_option():
    """The ``--undistort`` / ``--no-undistort`` field."""
    return option(True, "undistort frames when distortion coefficients are known (--no-undistort: as recorded)")


@dataclass
class InputOptions:
    """How a ``--sequence`` / ``--input`` spec is opened, for the commands without a config of
    their own (``recon info``)."""

    data_root: str | None = data_root_option()
    intrinsics: str | None = intrinsics_option()
    undistort: bool = undistort_option()


def progress_option():
    """The ``--progress`` / ``--no-progress`` field."""
    return option(True, "show a progress bar (drawn only when stderr is a terminal)")


@dataclass
class ProgressOptions:
    """``--no-progress`` for the commands without a config of their own (``info``, ``export-gt``)."""

    progress: bool = progress_option()


def mask_option():
    """The ``--mask`` field (default ``auto``)."""
    return option("auto", MASK_HELP, metavar="auto|none|FILE")


def fit_option():
    """The ``--fit`` field (default ``crop``)."""
    return option("crop", FIT_HELP)


StereoLayoutChoice = Literal["side-by-side", "top-bottom"]


@dataclass
class StereoInputConfig:
    """A stereo scope's right view and calibration, for ``--scale-mode stereo`` on any input
    (``recon.data.stereo_input``; SCARED layouts carry their own)."""

    right: str | None = option(None, "the right view as its own frame folder or video (frame i beside the "
                                     "sequence's frame i; same count and size); needs --stereo-calib",
                               metavar="FOLDER|VIDEO")
    layout: StereoLayoutChoice | None = option(None, "the sequence holds both views in each frame: side-by-side "
                                                     "(left half = left view) or top-bottom (top half = left "
                                                     "view); needs --stereo-calib", flag="stereo")
    calibration: str | None = option(None, "the stereo calibration (cv2.stereoCalibrate's K1 D1 K2 D2 R T, "
                                           "also spelt M1/cameraMatrix1/camera_matrix_left..., optional image "
                                           "size and unit) as OpenCV YAML/XML, plain YAML or JSON; FILE1,FILE2 "
                                           "for intrinsics + extrinsics files; T in mm unless a unit field or a "
                                           "baseline < 1 (metres) says otherwise; the left view's intrinsics "
                                           "unless --intrinsics", flag="stereo-calib", metavar="FILE")

    def kwargs(self) -> dict:
        """The ``recon.data.open_sequence`` keywords."""
        return {"right": self.right, "stereo": self.layout, "stereo_calib": self.calibration}
