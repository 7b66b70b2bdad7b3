"""How a run or a prediction saw its frames, as the summaries state it: ``FovInfo`` (the field of
view, ``--mask``) and ``ViewInfo`` (native frame -> working image, ``--fit``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.data.intrinsics import WorkingView
from recon.fov import FieldOfView


@dataclass(frozen=True)
class FovInfo:
    """``summary.json["fov"]``: --mask mode (auto | none | file), how the field of view was found
    (``recon.fov.FieldOfView.summary``) and the share masked at the working size."""

    mode: str
    found: dict[str, object]  # recon.fov.FieldOfView.summary(), at the same level in JSON
    masked_share_working: float
    mask_png: str | None = "mask.png"

    @property
    def masked_share(self) -> float:
        return float(self.found["masked_share"])

    def to_dict(self) -> dict:
        d = {"mode": self.mode, **self.found, "masked_share_working": self.masked_share_working}
        if self.mask_png is not None:
            d["mask_png"] = self.mask_png
        return d


@dataclass(frozen=True)
class ViewInfo:
    """``summary.json["view"]``: how native frames became the working images
    (``recon.data.intrinsics.WorkingView.summary``), the share of the field of view kept, K_working."""

    fit: str
    frame_size: list[int]
    size: list[int]
    box: dict[str, int]  # x0, y0, width, height in native pixels
    view_kept: float | None
    K_working: list[list[float]] | None = None

    def to_dict(self) -> dict:
        d = {"frame_size": self.frame_size, "size": self.size, "fit": self.fit, "box": dict(self.box),
             "view_kept": self.view_kept}
        if self.K_working is not None:
            d["K_working"] = self.K_working
        return d


def mask_mode(mask: str) -> str:
    """``--mask`` as the summaries name it: auto, none, or file."""
    return mask if mask in ("auto", "none") else "file"


def fov_info(mask_option: str, fov: FieldOfView, working_mask: np.ndarray | None, mask_png: str | None = "mask.png") -> FovInfo:
    """The field-of-view block of a run's or a prediction's summary."""
    working = 0.0 if working_mask is None else float(1.0 - working_mask.mean())
    return FovInfo(mask_mode(mask_option), fov.summary(), round(working, 6), mask_png)


def view_info(view: WorkingView, fov: FieldOfView | None, K: np.ndarray | None = None) -> ViewInfo:
    """The working-view block of a run's (with ``K``) or a prediction's summary."""
    kept = view.kept(fov.mask) if fov is not None else None
    s = view.summary()
    return ViewInfo(s["fit"], s["frame_size"], s["size"], s["box"], None if kept is None else round(kept, 6),
                    None if K is None else K.tolist())
