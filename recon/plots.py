"""Plots as images (OpenCV drawing, no plotting library): the trajectory figure of ``recon
eval-pose --plot``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from recon.errors import ReconError


def write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), img):
        raise ReconError(f"{path}: cannot write image; use a .png path in a writable folder")


def _nice_step(span: float) -> float:
    raw = span / 5.0 if span > 0 else 1.0
    mag = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * mag:
            return float(m * mag)
    return float(10 * mag)


def _panel(img: np.ndarray, x0: int, y0: int, w: int, h: int, curves, ax: tuple[int, int],
           labels: tuple[str, str], title: str) -> None:
    """Draw one 2-D view into img[y0:y0+h, x0:x0+w]: axes with ticks, labels and the curves.
    curves: list of ((N, 3) points, BGR colour, line width); ax: which coordinates go right / down."""
    import cv2

    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
    ml, mr, mt, mb = 70, 20, 40, 50
    pw, ph = w - ml - mr, h - mt - mb
    allp = np.concatenate([c[0][:, list(ax)] for c in curves])
    lo, hi = allp.min(0), allp.max(0)
    span = float(max(hi - lo)) or 1.0
    centre = (lo + hi) / 2
    scale = min(pw, ph) / (span * 1.1)  # equal aspect

    def to_px(q):
        u = x0 + ml + pw / 2 + (q[:, 0] - centre[0]) * scale
        v = y0 + mt + ph / 2 + (q[:, 1] - centre[1]) * scale
        return np.stack([u, v], 1)

    cv2.rectangle(img, (x0 + ml, y0 + mt), (x0 + ml + pw, y0 + mt + ph), black, 1)
    step = _nice_step(span)
    for k, (npx, c0) in enumerate(((pw, centre[0]), (ph, centre[1]))):
        half = npx / 2 / scale
        for val in np.arange(np.ceil((c0 - half) / step) * step, c0 + half + 1e-9, step):
            val = round(val / step) * step + 0.0  # no "-0" or 1e-16 labels
            if k == 0:
                u = int(round(x0 + ml + pw / 2 + (val - c0) * scale))
                cv2.line(img, (u, y0 + mt + ph), (u, y0 + mt + ph + 5), black, 1)
                cv2.putText(img, f"{val:g}", (u - 15, y0 + mt + ph + 20), font, 0.4, black, 1, cv2.LINE_AA)
            else:
                v = int(round(y0 + mt + ph / 2 + (val - c0) * scale))
                cv2.line(img, (x0 + ml - 5, v), (x0 + ml, v), black, 1)
                cv2.putText(img, f"{val:g}", (x0 + 5, v + 4), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.putText(img, labels[0], (x0 + ml + pw // 2 - 20, y0 + h - 10), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, labels[1], (x0 + 5, y0 + mt - 10), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, title, (x0 + ml + pw // 2 - 40, y0 + 22), font, 0.6, black, 1, cv2.LINE_AA)
    for pts, colour, width in curves:
        px = np.round(to_px(pts[:, list(ax)])).astype(np.int32)
        cv2.polylines(img, [px.reshape(-1, 1, 2)], False, colour, width, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[0]), width + 2, colour, -1)


def draw_trajectories(gt_xyz: np.ndarray, pred_xyz: np.ndarray, size: tuple[int, int] = (1200, 600)) -> np.ndarray:
    """Two-panel BGR plot (uint8 (H, W, 3)) of GT (green) and aligned prediction (red) positions
    (N, 3), start marked with a dot: top view (x right, z down the page: looking down the camera's -y axis) and side view
    (z right, y down, OpenCV's y-down convention)."""
    import cv2

    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    # GT wide underneath, prediction thin on top: both stay visible where they coincide
    curves = [(np.asarray(gt_xyz, float), (0, 160, 0), 3), (np.asarray(pred_xyz, float), (0, 0, 220), 1)]
    _panel(img, 0, 0, W // 2, H - 30, curves, (0, 2), ("x", "z"), "top view (x-z)")
    _panel(img, W // 2, 0, W // 2, H - 30, curves, (2, 1), ("z", "y"), "side view (z-y)")
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, "GT", (20, H - 10), font, 0.5, (0, 160, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "prediction (Sim(3)-aligned)", (60, H - 10), font, 0.5, (0, 0, 220), 1, cv2.LINE_AA)
    return img
