"""The field-of-view and working-view options, declared once for every command that reads frames
(``recon run``, ``recon adapt``; ``recon predict`` shows the same help)."""

from __future__ import annotations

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


def mask_option():
    """The ``--mask`` field (default ``auto``)."""
    return option("auto", MASK_HELP, metavar="auto|none|FILE")


def fit_option():
    """The ``--fit`` field (default ``crop``)."""
    return option("crop", FIT_HELP)
