"""Scores of the estimated intermediates (OFNet's flow, the visibility V, AFNet's C) against the GT
ones ``recon synth --intermediates`` writes (``recon.synth.intermediates``), per held-out pair.

One implementation for ``benchmarks/diagnostics.py`` (the demo model's diagnostics) and the
ablation experiment (``pipelines.experiment``: the shared OFNet's stopping rule and the
diagnostics table). Evaluation only: nothing at use time reads GT.

Every score is per pair, on the GT-visible pixels (``visible``: the target pixel's surface point
is seen by the source camera), as a (P,) float64 array; callers average over pairs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from recon import geometry, losses

PAIR_BATCH = 16  # pairs per AFNet forward pass (bounds memory at the paper's 320x256)


# --------------------------------------------------------------------------- data
def read_pairs(seq: str | Path) -> dict:
    """Every GT pair of a sequence generated with intermediates, as tensors.

    Returns ``pairs`` [(target, source)], images ``source`` / ``target`` (P, 3, H, W) in [0, 1],
    ``depth`` (P, 1, H, W) mm GT of the targets, ``flow`` (P, 2, H, W) px (target pixel -> source),
    ``visible`` (P, 1, H, W) float {0, 1}, ``brightness`` / ``lighting`` (P, 3, H, W) (I_t - I_{s->t};
    its noise-free part), ``T_src_tgt`` (P, 4, 4) mm and ``K`` (P, 3, 3). ReconError (from
    ``recon.synth.intermediates``) when the sequence has no intermediates.
    """
    import cv2

    from recon.synth.intermediates import list_pairs, load_pair

    seq = Path(seq)
    d = seq / "image_02" / "data"
    image = lambda i: cv2.imread(str(d / f"{i + 1:010d}.png"), cv2.IMREAD_COLOR)[..., ::-1] / 255.0  # noqa: E731
    depth = lambda i: cv2.imread(str(d / "groundtruth" / f"scene_points{i:06d}.tiff"),  # noqa: E731
                                 cv2.IMREAD_UNCHANGED)[..., 0]  # channel 0 of the [Z, Y, X] TIFF
    pairs = list_pairs(seq)
    gts = [load_pair(seq, t, s) for t, s in pairs]
    f32 = lambda xs: torch.as_tensor(np.stack(xs), dtype=torch.float32)  # noqa: E731
    return {"pairs": pairs,
            "source": f32([image(s).transpose(2, 0, 1) for _, s in pairs]),
            "target": f32([image(t).transpose(2, 0, 1) for t, _ in pairs]),
            "depth": f32([depth(t)[None] for t, _ in pairs]),
            "flow": f32([g.flow for g in gts]), "visible": f32([g.visible[None] for g in gts]),
            "brightness": f32([g.brightness for g in gts]), "lighting": f32([g.lighting for g in gts]),
            "T_src_tgt": torch.as_tensor(np.stack([g.T_src_tgt for g in gts])),
            "K": torch.as_tensor(np.stack([g.K for g in gts]))}


# --------------------------------------------------------------------------- per-pair reductions
def per_pair_mean(x: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """x (P, C, H, W), mask (P, 1, H, W) -> (P,) mean over masked pixels and channels."""
    return np.array([losses.masked_mean(x[i:i + 1].mean(1, keepdim=True), mask[i:i + 1]).item()
                     for i in range(x.shape[0])])


def iou(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """(P, 1, H, W) bool -> (P,) intersection over union (1 when both are empty)."""
    inter = (a & b).flatten(1).sum(1).double()
    union = (a | b).flatten(1).sum(1).double()
    return torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union)).numpy()


def correlation(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """Pearson correlation of x and y (P, C, H, W) over masked (P, 1, H, W) pixels and channels: (P,)."""
    out = []
    for i in range(x.shape[0]):
        m = mask[i].expand_as(x[i]).bool()
        a, b = x[i][m].double(), y[i][m].double()
        a, b = a - a.mean(), b - b.mean()
        out.append(float((a * b).sum() / (a.norm() * b.norm()).clamp_min(1e-12)))
    return np.array(out)


# --------------------------------------------------------------------------- scores
def flow_scores(of: torch.Tensor, gt: dict) -> dict:
    """End-point error (px) of OFNet's flow ``of`` (P, 2, H, W) and of zero flow against the GT flow,
    on GT-visible pixels: ``{"of_epe_px", "zero_flow_epe_px"}``, (P,) each."""
    epe = torch.linalg.norm(of - gt["flow"], dim=1, keepdim=True)
    zero = torch.linalg.norm(gt["flow"], dim=1, keepdim=True)
    return {"of_epe_px": per_pair_mean(epe, gt["visible"]), "zero_flow_epe_px": per_pair_mean(zero, gt["visible"])}


def visibility_scores(V: torch.Tensor, gt: dict) -> dict:
    """IoU of V (P, 1, H, W) {0, 1} with the GT visibility: of the visible pixels, of the hidden
    ones, and of an all-ones V (the baseline's); the hidden fractions of GT and V. (P,) each."""
    vis, est = gt["visible"] > 0.5, V > 0.5
    return {"V_iou_visible": iou(est, vis), "V_iou_hidden": iou(~est, ~vis),
            "all_ones_iou_visible": iou(torch.ones_like(vis), vis),
            "gt_hidden_fraction": (~vis).flatten(1).double().mean(1).numpy(),
            "V_hidden_fraction": (~est).flatten(1).double().mean(1).numpy()}


def appearance_scores(calibrations: dict, gt: dict) -> dict:
    """calibrations: name -> (C (P, 3, H, W), V (P, 1, H, W)) with at least ``afnet`` and
    ``afnet_gt_registration``; C V is what calibration adds to the target. Pearson correlation of
    C V with the perfect C = -brightness and with the noise-free -lighting, and residuals
    |brightness + C V| in grey levels (1/255), on GT-visible pixels."""
    vis, out = gt["visible"], {}
    perfect, lighting = -gt["brightness"], -gt["lighting"]
    out["residual_none_grey"] = 255 * per_pair_mean(gt["brightness"].abs(), vis)
    out["residual_gt_lighting_grey"] = 255 * per_pair_mean((gt["brightness"] - gt["lighting"]).abs(), vis)
    for name in ("afnet", "afnet_gt_registration"):
        C, V = calibrations[name]
        cv = C * V
        out[f"{name}_corr_with_perfect_C"] = correlation(cv, perfect, vis)
        out[f"{name}_corr_with_lighting_C"] = correlation(cv, lighting, vis)
        out[f"residual_{name}_grey"] = 255 * per_pair_mean((gt["brightness"] + cv).abs(), vis)
    return out


@torch.inference_mode()
def calibrations_of(af_net, app, gt: dict) -> dict:
    """The brightness calibrations (C (P, 3, H, W), V (P, 1, H, W)) of a network set on GT pairs:
    ``none``; ``afnet`` (``Predictor.appearance``'s C and V, ``app``); ``afnet_gt_registration``
    (AFNet on the GT-registered source with the GT visibility: what it would output were OFNet
    perfect); ``gt_lighting`` and ``gt_full`` (the GT change, noise-free and whole)."""
    vis = gt["visible"]
    registered = geometry.warp_by_flow(gt["source"], gt["flow"])
    dev = next(af_net.parameters()).device
    af_gt = torch.cat([af_net(registered[i:i + PAIR_BATCH].to(dev), gt["target"][i:i + PAIR_BATCH].to(dev))
                       .flow[0].float().cpu() for i in range(0, registered.shape[0], PAIR_BATCH)])
    return {"none": (torch.zeros_like(gt["target"]), vis), "afnet": (app.af, app.visibility),
            "afnet_gt_registration": (af_gt, vis), "gt_lighting": (-gt["lighting"], vis),
            "gt_full": (-gt["brightness"], vis)}


def network_scores(predictor, gt: dict) -> dict:
    """Per-pair scores of the networks a ``recon.inference.Predictor`` has: OFNet's flow EPE (and
    zero flow's) and V's IoU when it has OFNet, AFNet's C when it has both. name -> (P,)."""
    nets = predictor.networks
    if getattr(nets, "of", None) is None:
        return {}
    if getattr(nets, "af", None) is None:
        of = predictor.flow(gt["source"], gt["target"])
        backward = predictor.flow(gt["target"], gt["source"])
        return {**flow_scores(of, gt), **visibility_scores(losses.visibility_mask(backward), gt)}
    app = predictor.appearance(gt["source"], gt["target"])
    return {**flow_scores(app.of, gt), **visibility_scores(app.visibility, gt),
            **appearance_scores(calibrations_of(nets.af, app, gt), gt)}
