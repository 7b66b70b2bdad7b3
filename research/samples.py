"""Sample sheets of the ablation experiment: one held-out frame's prediction next to its GT (PNG)."""

from __future__ import annotations

from pathlib import Path


def _colorize(x, lo: float | None = None, hi: float | None = None):
    """(H, W) float -> (H, W, 3) uint8 BGR (OpenCV's magma colour map), normalised to [lo, hi]."""
    import cv2
    import numpy as np

    lo = float(np.percentile(x, 1)) if lo is None else lo
    hi = float(np.percentile(x, 99)) if hi is None else hi
    u8 = (np.clip((x - lo) / max(hi - lo, 1e-9), 0, 1) * 255).astype(np.uint8)
    return cv2.applyColorMap(u8, cv2.COLORMAP_MAGMA)


def _labelled(img, text: str):
    import cv2
    import numpy as np

    scale = 4 if img.shape[1] < 200 else 2  # enlarge small panels so the PNGs are readable
    big = cv2.resize(img, (img.shape[1] * scale, img.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
    bar = np.full((22, big.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, big], 0)


def write_sample(networks, pred, images, k: int, path: Path) -> None:
    """One held-out frame: target | disparity | appearance flow |C| | visibility V, as one PNG.

    AF/V come from ``Predictor.appearance`` when the run has AFNet and OFNet; with AFNet alone
    (AM only) AFNet is run on the raw pair (as that variant trains it) and there is no V; without
    AFNet the panels say "n/a".
    """
    import cv2
    import numpy as np
    import torch

    from recon.io import write_atomic

    k = max(0, min(k, len(images) - 2))
    tgt, src = images[k : k + 1], images[k + 1 : k + 2]
    disp = pred.disparity(tgt)[0, 0].numpy()
    h, w = disp.shape
    na = np.full((h, w, 3), 200, np.uint8)
    af = vis = None
    if getattr(networks, "af", None) is not None and getattr(networks, "of", None) is not None:
        out = pred.appearance(src, tgt)
        af, vis = out.af[0].numpy(), out.visibility[0, 0].numpy()
    elif getattr(networks, "af", None) is not None:
        with torch.inference_mode():  # adapter: Predictor.appearance needs OFNet
            af = networks.af.float()(src.float(), tgt.float()).flow[0][0].numpy()
        vis = None  # no OFNet: no visibility mask (the variant trains unmasked)
    rgb = cv2.cvtColor((tgt[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)
    panels = [_labelled(rgb, "target"), _labelled(_colorize(disp), "disparity")]
    if af is not None:
        mag = np.abs(af).mean(0)
        panels.append(_labelled(_colorize(mag, 0.0, max(float(mag.max()), 1e-6)), f"|C| (max {mag.max():.3f})"))
        panels.append(_labelled(na, "V: n/a (no OFNet)") if vis is None else
                      _labelled(cv2.cvtColor((vis * 255).astype(np.uint8), cv2.COLOR_GRAY2BGR), "visibility V"))
    else:
        panels += [_labelled(na, "|C|: n/a (no AFNet)"), _labelled(na, "V: n/a (no OFNet)")]
    sheet = np.concatenate(panels, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda p: cv2.imwrite(str(p), sheet))


# --------------------------------------------------------------------------- report
def copy_png(src: Path, dst: Path, max_width: int = 1100) -> None:
    """Copy a sample sheet for the docs, halved while wider than ``max_width`` (keeps the repo small)."""
    import cv2

    from recon.io import write_atomic

    img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    while img.shape[1] > max_width:
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    write_atomic(dst, lambda p: cv2.imwrite(str(p), img))
