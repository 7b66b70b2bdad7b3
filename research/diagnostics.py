"""Scores of the estimated intermediates (OFNet's flow, the visibility V, AFNet's C) against the GT
ones ``recon synth --intermediates`` writes (``recon.synth.intermediates``), per held-out pair.

One implementation for ``research/scripts/diagnostics.py`` (the demo model's diagnostics) and the
ablation experiment (``research.experiment``: the shared OFNet's stopping rule and the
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
    its noise-free part), ``specular`` (P, 3, H, W) (the specular share of ``lighting``), ``T_src_tgt`` (P, 4, 4) mm and ``K`` (P, 3, 3). ReconError (from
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
            "specular": f32([g.specular for g in gts]),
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


def rotation_along_gt(T_net: torch.Tensor, T_gt: torch.Tensor) -> np.ndarray:
    """How much of the true rotation PoseNet turns, per pair: the projection of its axis-angle on
    the GT one over the GT one's squared length, (P,) float64. 1: the true rotation; 0: none, or
    one about a perpendicular axis; negative: the opposite way. T_net, T_gt (P, 4, 4)."""
    a_net = geometry.matrix_to_axis_angle(T_net[:, :3, :3].double())
    a_gt = geometry.matrix_to_axis_angle(T_gt[:, :3, :3].double())
    return ((a_net * a_gt).sum(-1) / (a_gt * a_gt).sum(-1).clamp_min(1e-18)).numpy()


@torch.inference_mode()
def motion_scores(predictor, gt: dict) -> dict:
    """PoseNet's motion on GT pairs against the GT one, per pair (``motion_errors``, its translation
    brought to mm by the pair's median depth ratio GT / DepthNet): ``pose_rotation_deg``,
    ``gt_rotation_deg``, ``pose_rotation_error_deg``, ``pose_rotation_along_gt``
    (``rotation_along_gt``), ``pose_translation_direction_error_deg`` and
    ``pose_translation_length_ratio``. name -> (P,) float64."""
    T_net = predictor.relative_poses(gt["source"], gt["target"]).double().cpu()
    depth = predictor.depth(gt["target"]).double().cpu()
    T_gt = gt["T_src_tgt"].double()
    e = motion_errors(T_net, T_gt, 1.0 / geometry.median_depth_ratio(depth, gt["depth"].double()).double())
    return {"pose_rotation_deg": e["rotation_net_deg"], "gt_rotation_deg": e["rotation_gt_deg"],
            "pose_rotation_error_deg": e["rotation_error_deg"], "pose_rotation_along_gt": rotation_along_gt(T_net, T_gt),
            "pose_translation_direction_error_deg": e["translation_direction_error_deg"],
            "pose_translation_length_ratio": e["translation_length_ratio"]}


def network_scores(predictor, gt: dict, motion: bool = True) -> dict:
    """Per-pair scores of the networks a ``recon.inference.Predictor`` has: PoseNet's motion
    (``motion_scores``; unless ``motion`` is False, e.g. for a run that trained with the GT motion),
    OFNet's flow EPE (and zero flow's) and V's IoU when it has OFNet, AFNet's C when it has both.
    name -> (P,)."""
    nets = predictor.networks
    out = motion_scores(predictor, gt) if motion and getattr(nets, "pose", None) is not None else {}
    if getattr(nets, "of", None) is None:
        return out
    if getattr(nets, "af", None) is None:
        of = predictor.flow(gt["source"], gt["target"])
        backward = predictor.flow(gt["target"], gt["source"])
        return {**out, **flow_scores(of, gt), **visibility_scores(losses.visibility_mask(backward), gt)}
    app = predictor.appearance(gt["source"], gt["target"])
    return {**out, **flow_scores(app.of, gt), **visibility_scores(app.visibility, gt),
            **appearance_scores(calibrations_of(nets.af, app, gt), gt)}


# --------------------------------------------------------------------------- depth sweep
DEPTH_OFFSETS = np.round(np.arange(-20, 21) * 0.01, 3)  # relative depth errors e: depth x (1 + e)
WITHIN = 0.02  # |argmin e| <= this counts as "at the truth"


def depth_sweep(source: torch.Tensor, refined: dict, depth: torch.Tensor, T_src_tgt: torch.Tensor, K: torch.Tensor,
                offsets=DEPTH_OFFSETS, alpha: float = 0.85) -> dict:
    """Per-pixel photometric error Phi of the source warped at depth x (1 + e), for every e.

    source (1, 3, H, W); refined: name -> (1, 3, H, W), the target as each calibration makes it
    (``losses.calibrate_brightness``); depth (1, 1, H, W) the target's GT depth; T_src_tgt (1, 4, 4)
    the GT motion; K (1, 3, 3). The whole map is scaled (so Phi's 3x3 SSIM window sees neighbours
    with the same relative error: a locally uniform depth error), the warp is training's
    (``geometry.rigid_flow_pixels`` in float64, ``geometry.sample`` with border padding) and Phi is
    ``losses.photometric_error`` (the per-pixel map ``data_term`` averages). Returns name -> (E, H, W)
    float64 curves, E = len(offsets).
    """
    e = torch.as_tensor(np.asarray(offsets, np.float64)).view(-1, 1, 1, 1)
    E = e.shape[0]
    d = depth.double() * (1 + e)
    pix, _ = geometry.rigid_flow_pixels(d, T_src_tgt.double().expand(E, -1, -1), K.double().expand(E, -1, -1))
    warped = geometry.sample(source.float().expand(E, -1, -1, -1), pix.float(), padding_mode="border")
    return {n: losses.photometric_error(warped, r.float().expand(E, -1, -1, -1), alpha)[:, 0].double()
            for n, r in refined.items()}


def per_pixel_minimum(offsets, curves: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The minimum of each pixel's sampled curve ``curves`` (E, H, W) over ``offsets`` (E,), equally
    spaced: (argmin (H, W) refined by the parabola through the lowest sample and its neighbours,
    curvature (H, W) = the second difference there / step^2 (the sharpness of the minimum, Phi per
    unit e^2; 0 at the grid's edge), at_edge (H, W) bool: the lowest sample is the first or last)."""
    off = torch.as_tensor(np.asarray(offsets, np.float64))
    step = float(off[1] - off[0])
    E = curves.shape[0]
    k = curves.argmin(0)
    at_edge = (k == 0) | (k == E - 1)
    kc = k.clamp(1, E - 2)
    y0, y1, y2 = (curves.gather(0, (kc + j)[None])[0] for j in (-1, 0, 1))
    den = y0 - 2 * y1 + y2
    shift = torch.where(den > 0, 0.5 * step * (y0 - y2) / den.clamp_min(1e-300), torch.zeros_like(den))
    argmin = torch.where(at_edge, off[k], off[kc] + shift)
    curvature = torch.where(at_edge, torch.zeros_like(den), den / step**2)
    return argmin, curvature, at_edge


def fill_outside(C: torch.Tensor, visible: torch.Tensor, rings: int = 2) -> torch.Tensor:
    """C (B, 3, H, W) extended ``rings`` pixels beyond the visible area (B, 1, H, W) {0, 1} by the
    mean of its visible 3x3 neighbours, ring by ring (a feathered C: no step from C to 0 inside
    the SSIM window of a visible pixel); 0 farther out, C unchanged where visible."""
    known = (visible > 0.5).to(C.dtype)
    out = C * known
    for _ in range(rings):
        num = torch.nn.functional.avg_pool2d(out * known, 3, 1, 1, count_include_pad=False)
        cnt = torch.nn.functional.avg_pool2d(known, 3, 1, 1, count_include_pad=False)
        new = (cnt > 0) & (known < 0.5)
        out = torch.where(new, num / cnt.clamp_min(1e-12), out)
        known = torch.maximum(known, new.to(C.dtype))
    return out


def near(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """(H, W) bool: within ``radius`` px (Chebyshev) of a True pixel of ``mask`` (H, W) bool."""
    m = mask.double()[None, None]
    return torch.nn.functional.max_pool2d(m, 2 * radius + 1, 1, radius)[0, 0] > 0


def depth_regions(visible: torch.Tensor, V: torch.Tensor, specular: torch.Tensor, depth: torch.Tensor,
                  band: int = 2, specular_threshold: float = 2 / 255) -> dict:
    """Pixel classes of one pair for the depth sweep, (H, W) bool each, all within ``valid`` (GT
    visible and GT depth > 0: the truth is defined and a correspondence exists):

    ``border`` within ``band`` px of the image edge; ``vis_edge`` not border, within ``band`` px of
    a pixel hidden by the GT visibility or by V (the estimated one): where C = 0 outside the
    visible area enters the SSIM window; ``interior`` the rest; ``specular`` mean_c |specular part
    of the GT brightness change| > ``specular_threshold``, ``non_specular`` the other valid pixels.
    visible, V, depth (H, W); specular (3, H, W).
    """
    H, W = visible.shape
    valid = (visible > 0.5) & (depth > 0)
    edge = torch.zeros(H, W, dtype=torch.bool)
    edge[:band], edge[-band:], edge[:, :band], edge[:, -band:] = True, True, True, True
    hidden = near((visible < 0.5) | (V < 0.5) | (depth <= 0), band)
    spec = specular.abs().mean(0) > specular_threshold
    return {"all": valid, "border": valid & edge, "vis_edge": valid & ~edge & hidden,
            "interior": valid & ~edge & ~hidden, "specular": valid & spec, "non_specular": valid & ~spec}


def restoring_slope(offsets, curves: torch.Tensor, probe: float) -> tuple[torch.Tensor, torch.Tensor]:
    """How the per-pixel curves (E, H, W) pull a depth that is ``probe`` (relative) off back to the
    truth: the slopes dPhi/de (central differences) at e = -probe and +probe, oriented so that
    positive means gradient descent moves e towards 0. Returns (their mean (H, W), the fraction
    (H, W) of the two that are positive: 1 = both sides restore, 0.5 = one, 0 = none)."""
    off = np.asarray(offsets, np.float64)
    step = float(off[1] - off[0])
    out = []
    for sign in (-1, 1):
        k = int(np.argmin(np.abs(off - sign * probe)))
        if k == 0 or k == len(off) - 1:
            raise ValueError(f"probe {probe} needs offsets beyond it on both sides (offsets end at {off[0]}, {off[-1]})")
        out.append(sign * (curves[k + 1] - curves[k - 1]) / (2 * step))
    slope = torch.stack(out)
    return slope.mean(0), (slope > 0).double().mean(0)


def summarise_minimum(argmin: np.ndarray, curvature: np.ndarray, at_edge: np.ndarray, loss0: np.ndarray,
                      within: float = WITHIN, **extra: np.ndarray) -> dict:
    """Pooled pixels (N,) of one region -> {n, within (fraction |argmin| <= within), median_abs,
    median (signed: a bias), p90_abs, at_edge (fraction at the sweep's end), curvature_mean /
    curvature_median (sharpness; pixels at the edge excluded), loss_at_truth (mean Phi at e = 0),
    and the mean of every ``extra`` array (N,) under its name}; None values where the region is empty."""
    n = int(argmin.size)
    if n == 0:
        return {"n": 0, "within": None, "median_abs": None, "median": None, "p90_abs": None, "at_edge": None,
                "curvature_mean": None, "curvature_median": None, "loss_at_truth": None, **{k: None for k in extra}}
    a = np.abs(argmin)
    inner = curvature[~at_edge]
    return {"n": n, "within": float(np.mean(a <= within)), "median_abs": float(np.median(a)),
            "median": float(np.median(argmin)), "p90_abs": float(np.percentile(a, 90)),
            "at_edge": float(np.mean(at_edge)),
            "curvature_mean": float(inner.mean()) if inner.size else None,
            "curvature_median": float(np.median(inner)) if inner.size else None,
            "loss_at_truth": float(loss0.mean()), **{k: float(np.mean(v)) for k, v in extra.items()}}


def block_minimum(offsets, curves: torch.Tensor, mask: torch.Tensor, block: int = 16,
                  min_fill: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """The minimum of the masked per-pixel curves summed over ``block`` x ``block`` tiles: what a
    depth that is smooth over a tile (a network with a smoothness prior) can be pulled to.

    curves (E, H, W); mask (H, W) bool. Tiles with under ``min_fill`` of their pixels in the mask
    are dropped. Returns (argmin (N,) parabola-refined, at_edge (N,) bool) of the N kept tiles.
    """
    E, H, W = curves.shape
    m = mask.double()
    hb, wb = H // block, W // block
    c = (curves[:, : hb * block, : wb * block] * m[: hb * block, : wb * block])
    summed = c.reshape(E, hb, block, wb, block).sum((2, 4))
    fill = m[: hb * block, : wb * block].reshape(hb, block, wb, block).mean((1, 3))
    argmin, _, edge = per_pixel_minimum(offsets, summed)
    keep = fill >= min_fill
    return argmin[keep].numpy(), edge[keep].numpy()


def image_minimum(offsets, curves: torch.Tensor, mask: torch.Tensor) -> tuple[float, bool]:
    """The minimum over e of the masked mean of the per-pixel curves (E, H, W), mask (H, W) bool:
    the depth scale the data term picks for the whole image. Returns (argmin, at_edge)."""
    m = mask.double()
    mean = (curves * m).sum((1, 2)) / m.sum().clamp_min(1)
    argmin, _, edge = per_pixel_minimum(offsets, mean.view(-1, 1, 1))
    return float(argmin.item()), bool(edge.item())


# --------------------------------------------------------------------------- the objective at each geometry
GEOMETRIES = ("trained", "gt", "gt_depth_net_pose", "net_depth_gt_pose")
CALIBRATIONS = ("none", "oracle", "gt_full")


def pair_data_term(source: torch.Tensor, target: torch.Tensor, depth: torch.Tensor, T_src_tgt: torch.Tensor,
              K: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Training's data term D of each pair with V = 1 (the baseline's: every pixel, border padding),
    differentiable in every input: (P,) float32.

    source / target (P, 3, H, W) in [0, 1] (target already calibrated); depth (P, 1, H, W) and
    T_src_tgt (P, 4, 4) in one length unit (mm or network units: only their ratio moves the warp);
    K (P, 3, 3). The warp is ``geometry.rigid_flow_pixels`` in float64 then ``geometry.sample``, Phi
    is ``losses.photometric_error``, averaged over pixels and channels.
    """
    pix, _ = geometry.rigid_flow_pixels(depth.double(), T_src_tgt.double(), K.double())
    warped = geometry.sample(source.float(), pix.float(), padding_mode="border")
    return losses.photometric_error(warped, target.float(), alpha).mean((1, 2, 3))


def warped_data_term(source: torch.Tensor, target: torch.Tensor, depth: torch.Tensor, T_src_tgt: torch.Tensor,
                     K: torch.Tensor, alpha: float = 0.85) -> np.ndarray:
    """``pair_data_term`` as (P,) float64 numpy, for the tables."""
    return pair_data_term(source, target, depth, T_src_tgt, K, alpha).detach().double().numpy()


# The fit starts a hair away from zero rotation: Rodrigues' formula as training evaluates it
# (``geometry.axis_angle_to_matrix``) has a zero gradient at exactly zero, where a network never sits.
FIT_START_ROTATION = 1e-4  # rad per axis


def fit_motion(source: torch.Tensor, target: torch.Tensor, depth: torch.Tensor, K: torch.Tensor,
               T_init: torch.Tensor, rotation: bool = True, steps: int = 400, lr: float = 0.02,
               alpha: float = 0.85) -> torch.Tensor:
    """The motion T_src_tgt (P, 4, 4) float64 that minimises each pair's ``pair_data_term`` at the given
    depth: Adam on the axis-angle (rad) and translation (depth's unit) from ``T_init`` (P, 4, 4), as
    training's gradient would move a PoseNet output; ``rotation`` False keeps T_init's rotation (the
    best a PoseNet that cannot rotate can do). Shapes as ``pair_data_term``. Local: it finds the minimum
    the objective's slope leads to from T_init, which is the question (can the objective tell a
    rotation from a sideways translation?)."""
    T0 = T_init.double()
    aa = geometry.matrix_to_axis_angle(T0[:, :3, :3]).float()
    aa = torch.where(aa.abs() < FIT_START_ROTATION, torch.full_like(aa, FIT_START_ROTATION), aa)
    t = T0[:, :3, 3].float().clone()
    aa.requires_grad_(rotation)
    t.requires_grad_(True)
    opt = torch.optim.Adam([t] + ([aa] if rotation else []), lr=lr)
    for _ in range(steps):
        opt.zero_grad()
        pair_data_term(source, target, depth, geometry.pose_vec_to_matrix(aa, t), K, alpha).sum().backward()
        opt.step()
    with torch.no_grad():
        return geometry.pose_vec_to_matrix(aa.double(), t.double())


def with_translation_scale(T: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """T (P, 4, 4) with its translation multiplied by ``scale`` (P,): the same motion in other units."""
    out = T.clone()
    out[:, :3, 3] = out[:, :3, 3] * scale.to(T.dtype)[:, None]
    return out


def motion_errors(T_net: torch.Tensor, T_gt: torch.Tensor, unit_mm: torch.Tensor) -> dict:
    """PoseNet's motion T_src_tgt (P, 4, 4, network units) against the GT one (P, 4, 4, mm), per pair.

    unit_mm (P,): mm per network unit (e.g. the pair's median depth ratio GT / DepthNet). Returns
    (P,) float64 arrays: ``rotation_error_deg`` (angle of R_net^T R_gt), ``rotation_net_deg`` and
    ``rotation_gt_deg`` (the angles themselves: an error as large as the GT angle with a small net
    angle means PoseNet barely rotates), ``translation_direction_error_deg`` and
    ``translation_length_ratio`` (|t_net| unit_mm / |t_gt|).
    """
    R_net, R_gt = T_net[:, :3, :3].double(), T_gt[:, :3, :3].double()
    deg = lambda R: torch.rad2deg(geometry.rotation_angle(R)).numpy()  # noqa: E731
    t_net, t_gt = T_net[:, :3, 3].double() * unit_mm.double()[:, None], T_gt[:, :3, 3].double()
    cos = (t_net * t_gt).sum(-1) / (t_net.norm(dim=-1) * t_gt.norm(dim=-1)).clamp_min(1e-12)
    return {"rotation_error_deg": deg(R_net.transpose(1, 2) @ R_gt), "rotation_net_deg": deg(R_net),
            "rotation_gt_deg": deg(R_gt),
            "translation_direction_error_deg": torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).numpy(),
            "translation_length_ratio": (t_net.norm(dim=-1) / t_gt.norm(dim=-1).clamp_min(1e-12)).numpy()}


@torch.inference_mode()
def objective_at_geometries(predictor, gt: dict, alpha: float = 0.85) -> dict:
    """Does training's objective prefer the true geometry to the one the networks found?

    For every GT pair (``read_pairs``) the data term D (``warped_data_term``) at four geometries:
    ``trained`` (DepthNet's depth and PoseNet's motion, in network units), ``gt`` (GT depth and
    motion, mm), ``gt_depth_net_pose`` and ``net_depth_gt_pose`` (one network swapped for the
    truth; the network's quantity converted to mm by the pair's median depth ratio GT / DepthNet,
    which leaves the warp of the other unchanged), each with three targets: ``none`` (raw),
    ``oracle`` (the oracle AF's, target - lighting, V = 1) and ``gt_full`` (target - brightness: at
    the GT geometry only the sensor noise is left out, a check). D at ``trained`` below D at ``gt``
    means the objective rewards a wrong geometry; above, that training has not reached the
    objective's optimum. Returns calibration -> geometry -> (P,) float64, and ``motion``:
    PoseNet's errors (``motion_errors``, network units converted by the same depth ratio).
    """
    src, tgt, K = gt["source"], gt["target"], gt["K"]
    depth_net = predictor.depth(tgt).double().cpu()
    T_net = predictor.relative_poses(src, tgt).double().cpu()
    gt_depth, T_gt = gt["depth"].double(), gt["T_src_tgt"].double()
    ratio = 1.0 / geometry.median_depth_ratio(depth_net, gt_depth).double()  # mm per network unit
    geometries = {"trained": (depth_net, T_net), "gt": (gt_depth, T_gt),
                  "gt_depth_net_pose": (gt_depth, with_translation_scale(T_net, ratio)),
                  "net_depth_gt_pose": (depth_net * ratio.view(-1, 1, 1, 1), T_gt)}
    targets = {"none": tgt, "oracle": (tgt - gt["lighting"]).clamp(0, 1),
               "gt_full": (tgt - gt["brightness"]).clamp(0, 1)}
    out = {c: {g: warped_data_term(src, t, d, T, K, alpha) for g, (d, T) in geometries.items()}
           for c, t in targets.items()}
    out["motion"] = motion_errors(T_net, T_gt, ratio)
    return out
