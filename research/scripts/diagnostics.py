"""Diagnostics of the appearance-flow networks against the GT intermediates (issue 14, item 2).

    .venv/bin/python research/scripts/diagnostics.py [--weights recon/assets/demo.ckpt] [--seed 401]
        [--lightings constant,endoscope,severe] [--frames 11] [--sweeps pose|depth|pose,depth|none]
        [--out research/results/diagnostics.json]

Generates one held-out abdomen sequence per lighting at the weights' size (160x128 for the demo
model) with ``recon synth --intermediates`` (seed 401: fixed before any run and never tuned; the
demo model trained on seeds 11-16), takes every adjacent pair in both directions (20 pairs for
11 frames) and measures, on the GT-visible pixels of each pair:

* **OFNet**: end-point error (px) of its flow against the GT flow, and of zero flow.
* **V** (``recon.losses.visibility_mask`` of OFNet's backward flow): IoU with the GT visibility,
  of the visible and of the hidden (occluded / out of view) pixels; V = 1 everywhere as baseline.
* **AFNet's C** (``Predictor.appearance``: on the OFNet-registered source, as in training; and
  on the GT-registered source, to separate AFNet from OFNet): Pearson correlation with the
  perfect C = -brightness and with the noise-free -lighting, and the residual |I_t + C V - I_s->t|
  in grey levels (none: |brightness|; GT lighting: the sensor noise left).
* **Data term** D = ``recon.losses.data_term`` at GT depth and pose with the GT visibility as
  mask, for the target uncalibrated, calibrated by AFNet, by the GT lighting change, and by the
  whole GT brightness change (0 up to float16: a check).
* **Pose sweep**: D over a perturbation of the GT pose along each translation axis (+-1 mm,
  0.1 mm steps) and rotation axis (+-1 deg, 0.1 deg steps), per calibration; the mean |offset|
  of its minimum (parabolic refinement) says how far each calibration moves the data term's
  optimum from the true motion (per-frame motion here is 1.5-2.5 mm, ~1 deg).
* **Depth sweep** (``--sweeps depth``; ``research/results/diagnostics_depth_sweep.json``): at the
  GT pose the target's GT depth is scaled by (1 + e), e = -20 % ... +20 % in 1 % steps, and each
  pixel's Phi (training's per-pixel data term: SSIM/L1, alpha 0.85; training has no minimum over
  sources and no auto-masking, it averages the sources' V-masked terms) is minimised over e.
  Variants (``DEPTH_VARIANTS``): no calibration, AFNet's, the oracle as ``research/configs/oracle_af.yaml``
  (GT C, 0 where GT-hidden, times OFNet's V) and ``oracle_no_v``, the GT C on the GT-visible
  pixels, a feathered GT C, and the whole GT change (a check). Per region (``depth_regions``:
  interior, visibility boundary, image border, specular or not): the fraction of pixels with
  |argmin| <= 2 %, median |argmin| and signed median, the minimum's sharpness, Phi at the truth,
  and the restoring slope at 5/10/15 % off (how hard the data term pulls a wrong depth back).
  Also per pair (``per_pair``) and per target with both sources averaged as training does
  (``two_sources``), at 16 px tiles (``tiles_16px``: a depth smooth over a tile; ``shape_*``
  is the tile argmin minus its image's median, what median scaling leaves) and for the whole
  image (``whole_image``: the depth scale the data term picks).

Everything runs in fp32 on the CPU (``--threads``, default 1). JSON: settings, the command,
the machine and per-lighting means (per-pair values under ``pairs``).
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from recon import geometry, losses  # noqa: E402
from research.diagnostics import (appearance_scores, calibrations_of, flow_scores, read_pairs,  # noqa: E402,F401
                               visibility_scores)  # one implementation, shared with research.experiment
from research.diagnostics import (DEPTH_OFFSETS, WITHIN, block_minimum, depth_regions, depth_sweep,  # noqa: E402
                               fill_outside, image_minimum, near, per_pixel_minimum, restoring_slope,
                               summarise_minimum)
from recon.io import write_json_atomic  # noqa: E402

DEFAULT_SEED = 401  # held out: fixed before the first run, not tuned on
T_OFFSETS_MM = np.round(np.arange(-10, 11) * 0.1, 3)
R_OFFSETS_DEG = np.round(np.arange(-10, 11) * 0.1, 3)
CALIBRATIONS = ("none", "afnet", "afnet_gt_registration", "gt_lighting", "gt_full")


def machine() -> dict:
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "") \
        if Path("/proc/cpuinfo").exists() else platform.processor()
    return {"platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
            "load_average_at_start": [round(x, 2) for x in os.getloadavg()]}


# --------------------------------------------------------------------------- per-pair scores
def refined_targets(calibrations: dict, gt: dict) -> dict:
    """The target as the data term sees it under each calibration (``calibrate_brightness``)."""
    return {name: losses.calibrate_brightness(gt["target"], C, V) for name, (C, V) in calibrations.items()}


def _perturbation(axis: int, offset: float) -> torch.Tensor:
    """(4, 4) float64: a translation (axis 0-2, mm) or rotation (axis 3-5, degrees) about the source camera."""
    vec = torch.zeros(6, dtype=torch.float64)
    vec[axis] = offset if axis < 3 else np.radians(offset)
    return geometry.pose_vec_to_matrix(vec[None, 3:], vec[None, :3])[0]


def _data_terms(warped: torch.Tensor, refined: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """Per sample D = data_term: warped (B, 3, H, W), refined (1, 3, H, W), mask (1, 1, H, W) -> (B,)."""
    return np.array([losses.data_term(warped[b:b + 1], refined, mask).item() for b in range(warped.shape[0])])


def _argmin_refined(offsets: np.ndarray, values: np.ndarray) -> tuple[float, bool]:
    """Minimum of a sampled curve with a parabola through the lowest sample and its neighbours;
    also whether the lowest sample is at the grid's edge."""
    k = int(np.argmin(values))
    if k == 0 or k == len(values) - 1:
        return float(offsets[k]), True
    y0, y1, y2 = values[k - 1], values[k], values[k + 1]
    den = y0 - 2 * y1 + y2
    step = offsets[1] - offsets[0]
    return float(offsets[k] + (0.5 * step * (y0 - y2) / den if den > 0 else 0.0)), False


def pose_sweep(gt: dict, refined: dict, names: tuple[str, ...]) -> dict:
    """Per pair and calibration: the minimum of D over each axis' offsets. Returns name ->
    {"translation_mm": (P, 3), "rotation_deg": (P, 3), "at_edge": (P, 6), "rise": (P, 6)}; rise is
    the mean of D at the two outermost offsets minus D's minimum (how sharply D picks the pose)."""
    P = gt["target"].shape[0]
    out = {n: {"translation_mm": np.zeros((P, 3)), "rotation_deg": np.zeros((P, 3)), "at_edge": np.zeros((P, 6)),
               "rise": np.zeros((P, 6))} for n in names}
    for p in range(P):
        src, depth, K = gt["source"][p:p + 1], gt["depth"][p:p + 1].double(), gt["K"][p:p + 1]
        mask = gt["visible"][p:p + 1]
        grid = geometry.pixel_grid(*depth.shape[-2:], dtype=torch.float64)
        for axis in range(6):
            offsets = T_OFFSETS_MM if axis < 3 else R_OFFSETS_DEG
            Ts = torch.stack([_perturbation(axis, o) @ gt["T_src_tgt"][p] for o in offsets])
            pix, _ = geometry.rigid_flow_pixels(depth.expand(len(Ts), -1, -1, -1), Ts, K.expand(len(Ts), -1, -1), grid)
            warped = geometry.sample(src.expand(len(Ts), -1, -1, -1), pix.float(), padding_mode="border")
            for n in names:
                values = _data_terms(warped, refined[n][p:p + 1], mask)
                best, edge = _argmin_refined(offsets, values)
                key = "translation_mm" if axis < 3 else "rotation_deg"
                out[n][key][p, axis % 3] = best
                out[n]["at_edge"][p, axis] = edge
                out[n]["rise"][p, axis] = (values[0] + values[-1]) / 2 - values.min()
    return out


# --------------------------------------------------------------------------- one lighting
@torch.inference_mode()
def diagnose(seq: Path, weights, predictor, sweeps: tuple[str, ...] = ("pose",)) -> dict:
    gt = read_pairs(seq)
    app = predictor.appearance(gt["source"], gt["target"])
    vis = gt["visible"]
    calibrations = calibrations_of(weights.networks.af, app, gt)
    refined = refined_targets(calibrations, gt)
    warped = geometry.warp_by_flow(gt["source"], gt["flow"])  # the source at GT depth and pose
    data = {f"data_term_{n}": np.array([losses.data_term(warped[i:i + 1], refined[n][i:i + 1], vis[i:i + 1]).item()
                                        for i in range(warped.shape[0])]) for n in CALIBRATIONS}
    scores = {**flow_scores(app.of, gt), **visibility_scores(app.visibility, gt), **appearance_scores(calibrations, gt),
              **data}
    sweep_names = ("none", "afnet", "gt_lighting") if "pose" in sweeps else ()
    sweep = pose_sweep(gt, refined, sweep_names) if sweep_names else {}
    for n in sweep_names:
        scores[f"sweep_{n}_translation_min_abs_mm"] = np.abs(sweep[n]["translation_mm"]).mean(1)
        scores[f"sweep_{n}_rotation_min_abs_deg"] = np.abs(sweep[n]["rotation_deg"]).mean(1)
        scores[f"sweep_{n}_at_edge_fraction"] = sweep[n]["at_edge"].mean(1)
        scores[f"sweep_{n}_translation_rise"] = sweep[n]["rise"][:, :3].mean(1)
        scores[f"sweep_{n}_rotation_rise"] = sweep[n]["rise"][:, 3:].mean(1)
    means = {k: float(np.mean(v)) for k, v in scores.items()}
    out = {"pairs": [list(p) for p in gt["pairs"]], "mean": means,
           "per_pair": {k: [round(float(x), 5) for x in v] for k, v in scores.items()},
           "motion_per_pair_mm": [round(float(torch.linalg.norm(T[:3, 3])), 4) for T in gt["T_src_tgt"]]}
    if "depth" in sweeps:
        out["depth_sweep"] = depth_sweep_scores(gt, app, calibrations)
    return out


# --------------------------------------------------------------------------- depth sweep
# variant -> (what it is, its loss mask). The refined target of each is built in depth_sweep_scores.
DEPTH_VARIANTS = {
    "none": ("no calibration (the baseline; no V: every pixel in the loss)", "ones"),
    "afnet": ("AFNet's C times OFNet's V (the full model); loss masked by V", "V"),
    "oracle": ("GT C = -lighting (0 where GT-hidden) times OFNet's V (research/configs/oracle_af.yaml); loss masked by V",
               "V"),
    "oracle_no_v": ("GT C times V = 1 (research/configs/oracle_af_no_v.yaml); refined target = gt's; every pixel in the loss",
                    "ones"),
    "gt": ("GT C on the GT-visible pixels, loss masked by the GT visibility (the ideal calibration)", "gt"),
    "gt_feathered": ("GT C extended 2 px beyond the GT-visible area (research.diagnostics.fill_outside), "
                     "GT-visibility mask: a candidate fix of the C = 0 step", "gt"),
    "gt_full": ("-brightness (with the sensor noise) on the GT-visible pixels: a check, its minimum is at e = 0",
                "gt"),
}
SWEPT = ("none", "afnet", "oracle", "gt", "gt_feathered", "gt_full")  # distinct refined targets
REGIONS = ("all", "interior", "vis_edge", "border", "specular", "non_specular")
PROBES = (0.05, 0.10, 0.15)  # relative depth errors at which the pull back to the truth is measured


def _pixel_stats(curve: torch.Tensor) -> dict:
    """(E, H, W) curves -> per-pixel maps (H, W): argmin, curvature, at_edge, loss0 and, per probe,
    the restoring slope and the fraction of sides that restore."""
    argmin, curv, edge = per_pixel_minimum(DEPTH_OFFSETS, curve)
    out = {"argmin": argmin, "curvature": curv, "at_edge": edge, "loss0": curve[int(np.argmin(np.abs(DEPTH_OFFSETS)))]}
    for q in PROBES:
        out[f"restoring_slope_{q:.2f}"], out[f"restoring_sides_{q:.2f}"] = restoring_slope(DEPTH_OFFSETS, curve, q)
    return out


def _summarise(chunks: list[dict]) -> dict:
    """Pooled per-pixel arrays (one dict of (N,) arrays per pair) -> summarise_minimum."""
    if not chunks:
        return summarise_minimum(np.zeros(0), np.zeros(0), np.zeros(0, bool), np.zeros(0))
    cat = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    extra = {k: v for k, v in cat.items() if k.startswith("restoring")}
    return summarise_minimum(cat["argmin"], cat["curvature"], cat["at_edge"], cat["loss0"], **extra)


def _refined_for_sweep(gt: dict, app, calibrations: dict, p: int) -> dict:
    """The refined target (1, 3, H, W) of every swept variant for pair p."""
    sl = slice(p, p + 1)
    tgt, vis, V = gt["target"][sl], gt["visible"][sl], app.visibility[sl]
    C_gt = -gt["lighting"][sl]
    return {"none": tgt, "afnet": losses.calibrate_brightness(tgt, app.af[sl], V),
            "oracle": losses.calibrate_brightness(tgt, C_gt, V),
            "gt": losses.calibrate_brightness(tgt, C_gt, vis),
            "gt_feathered": losses.calibrate_brightness(tgt, fill_outside(C_gt, vis, 2), torch.ones_like(vis)),
            "gt_full": losses.calibrate_brightness(tgt, -gt["brightness"][sl], vis)}


def _masks(gt: dict, app, p: int) -> dict:
    """Loss mask (H, W) bool of each mask kind for pair p."""
    vis, V = gt["visible"][p, 0] > 0.5, app.visibility[p, 0] > 0.5
    return {"ones": torch.ones_like(vis), "V": V, "gt": vis}


def depth_sweep_scores(gt: dict, app, calibrations: dict) -> dict:
    """The depth sweep of every pair (and of every target with both neighbours, the two sources'
    data terms summed as training averages them), pooled over the pixels of each region.

    Per pair and variant: the per-pixel argmin over e of Phi at depth x (1 + e) and GT pose, its
    sharpness and Phi at e = 0 (``research.diagnostics``), on each region of ``depth_regions``
    intersected with the variant's loss mask. Also the size of the step the GT C makes where it
    drops to 0 (visible pixels next to GT-hidden ones; GT-visible pixels OFNet's V hides next to
    V = 1 ones) and the share of V's loss mask that the GT says is hidden.
    """
    P = gt["target"].shape[0]
    pooled = {n: {r: [] for r in REGIONS} for n in DEPTH_VARIANTS}
    pooled2 = {n: {r: [] for r in REGIONS} for n in DEPTH_VARIANTS if n != "gt_full"}
    per_pair_within = {n: [] for n in DEPTH_VARIANTS}
    tiles = {k: {n: [] for n in DEPTH_VARIANTS} for k in ("per_pair", "two_sources")}
    whole = {k: {n: [] for n in DEPTH_VARIANTS} for k in ("per_pair", "two_sources")}
    steps = {"gt_vis_edge": [], "v_edge": []}
    hidden_in_V, hidden_in_V_border = [], []
    by_target: dict[int, list[tuple[int, dict, dict]]] = {}
    for p in range(P):
        t = gt["pairs"][p][0]
        refined = _refined_for_sweep(gt, app, calibrations, p)
        sl = slice(p, p + 1)
        curves = depth_sweep(gt["source"][sl], refined, gt["depth"][sl], gt["T_src_tgt"][sl], gt["K"][sl])
        curves["oracle_no_v"] = curves["gt"]  # the same refined target (C = 0 wherever GT-hidden)
        regions = depth_regions(gt["visible"][p, 0], app.visibility[p, 0], gt["specular"][p], gt["depth"][p, 0])
        masks = _masks(gt, app, p)
        for n, (_, mk) in DEPTH_VARIANTS.items():
            stats = _pixel_stats(curves[n])
            for r in REGIONS:
                m = regions[r] & masks[mk]
                pooled[n][r].append({k: v[m].numpy() for k, v in stats.items()})
            m = regions["all"] & masks[mk]
            per_pair_within[n].append(float((stats["argmin"][m].abs() <= WITHIN).double().mean()))
            tiles["per_pair"][n].append(block_minimum(DEPTH_OFFSETS, curves[n], m))
            whole["per_pair"][n].append(image_minimum(DEPTH_OFFSETS, curves[n], m))
        by_target.setdefault(t, []).append((p, curves, regions))
        # the step C makes into 0: |C| on visible pixels next to hidden ones
        vis, V = gt["visible"][p, 0] > 0.5, app.visibility[p, 0] > 0.5
        C = gt["lighting"][p].abs().mean(0)
        ring = vis & near(~vis, 1)
        steps["gt_vis_edge"].append(C[ring].numpy())
        vring = vis & ~V & near(V, 1)  # GT-visible, not calibrated by the oracle, beside calibrated pixels
        steps["v_edge"].append(C[vring].numpy())
        hidden_in_V.append(float((V & ~vis).double().sum() / V.double().sum().clamp_min(1)))
        H, W = V.shape
        edge_px = torch.zeros(H, W, dtype=torch.bool)
        edge_px[:2], edge_px[-2:], edge_px[:, :2], edge_px[:, -2:] = True, True, True, True
        hidden_in_V_border.append(float((V & ~vis & near(edge_px, 3)).double().sum() / (V & ~vis).double().sum().clamp_min(1)))
    # two sources per target, as training sums them: sum_s m_s Phi_s / sum(m_s)
    for t, items in by_target.items():
        if len(items) != 2:
            continue
        (pa, ca, ra), (pb, cb, rb) = items
        ma, mb = _masks(gt, app, pa), _masks(gt, app, pb)
        both = {"all": ra["all"] & rb["all"], "border": ra["border"] & rb["border"],
                "vis_edge": (ra["vis_edge"] | rb["vis_edge"]) & ra["all"] & rb["all"],
                "interior": ra["interior"] & rb["interior"],
                "specular": (ra["specular"] | rb["specular"]) & ra["all"] & rb["all"],
                "non_specular": ra["non_specular"] & rb["non_specular"]}
        for n in pooled2:
            mk = DEPTH_VARIANTS[n][1]
            wa, wb = ma[mk].double(), mb[mk].double()
            # training's per-pixel share of (D_a + D_b) / 2, D_s = sum(m_s Phi_s) / sum(m_s), divided by the
            # (e-independent) total weight so it reads in Phi units: the argmin is training's
            ua, ub = wa / wa.sum().clamp_min(1), wb / wb.sum().clamp_min(1)
            curve = (ca[n] * ua + cb[n] * ub) / (ua + ub).clamp_min(1e-300)
            stats = _pixel_stats(curve)
            for r in REGIONS:
                m = both[r] & ((wa + wb) > 0)
                pooled2[n][r].append({k: v[m].numpy() for k, v in stats.items()})
            m = both["all"] & ((wa + wb) > 0)
            tiles["two_sources"][n].append(block_minimum(DEPTH_OFFSETS, curve, m))
            whole["two_sources"][n].append(image_minimum(DEPTH_OFFSETS, curve, m))

    def summary(groups):
        return {n: {r: _summarise(chunks) for r, chunks in by_region.items()} for n, by_region in groups.items()}

    def tile_summary(per_item):  # [(argmin (N,), at_edge (N,))] per pair / target
        if not per_item:
            return None
        a = np.concatenate([x for x, _ in per_item])
        shape = np.concatenate([x - np.median(x) for x, _ in per_item if x.size])  # what median scaling leaves
        return {"n": int(a.size), "within": float(np.mean(np.abs(a) <= WITHIN)), "median_abs": float(np.median(np.abs(a))),
                "median": float(np.median(a)), "at_edge": float(np.mean(np.concatenate([e for _, e in per_item]))),
                "shape_median_abs": float(np.median(np.abs(shape))),
                "shape_within": float(np.mean(np.abs(shape) <= WITHIN))}

    def whole_summary(per_item):
        if not per_item:
            return None
        a = np.array([x for x, _ in per_item])
        return {"mean": float(a.mean()), "mean_abs": float(np.abs(a).mean()),
                "at_edge": int(sum(e for _, e in per_item)), "values": [round(float(x), 4) for x in a]}

    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    return {"per_pair": summary(pooled), "two_sources": summary(pooled2),
            "tiles_16px": {k: {n: tile_summary(v) for n, v in d.items()} for k, d in tiles.items()},
            "whole_image": {k: {n: whole_summary(v) for n, v in d.items()} for k, d in whole.items()},
            "per_pair_within_all": {n: [round(x, 4) for x in v] for n, v in per_pair_within.items()},
            "step_grey": {"gt_vis_edge_mean": float(255 * cat(steps["gt_vis_edge"]).mean()),
                          "gt_vis_edge_n": int(cat(steps["gt_vis_edge"]).size),
                          "v_edge_mean": float(255 * cat(steps["v_edge"]).mean()) if cat(steps["v_edge"]).size else None,
                          "v_edge_n": int(cat(steps["v_edge"]).size)},
            "gt_hidden_share_of_V_mask": float(np.mean(hidden_in_V)),
            "of_which_near_border": float(np.mean(hidden_in_V_border))}


# --------------------------------------------------------------------------- report
TABLE = [  # (header, key, format)
    ("OF EPE", "of_epe_px", "{:.2f}"), ("zero EPE", "zero_flow_epe_px", "{:.2f}"),
    ("V IoU vis", "V_iou_visible", "{:.3f}"), ("V IoU hid", "V_iou_hidden", "{:.3f}"),
    ("ones IoU", "all_ones_iou_visible", "{:.3f}"),
    ("C corr", "afnet_corr_with_perfect_C", "{:.2f}"),
    ("C corr GTreg", "afnet_gt_registration_corr_with_perfect_C", "{:.2f}"),
    ("res none", "residual_none_grey", "{:.2f}"), ("res AF", "residual_afnet_grey", "{:.2f}"),
    ("res AF GTreg", "residual_afnet_gt_registration_grey", "{:.2f}"),
    ("res GT", "residual_gt_lighting_grey", "{:.2f}"),
]
TABLE2 = [
    ("D none", "data_term_none", "{:.4f}"), ("D AF", "data_term_afnet", "{:.4f}"),
    ("D AF GTreg", "data_term_afnet_gt_registration", "{:.4f}"), ("D GT", "data_term_gt_lighting", "{:.4f}"),
    ("D GT+noise", "data_term_gt_full", "{:.4f}"),
    ("t* none", "sweep_none_translation_min_abs_mm", "{:.3f}"),
    ("t* AF", "sweep_afnet_translation_min_abs_mm", "{:.3f}"),
    ("t* GT", "sweep_gt_lighting_translation_min_abs_mm", "{:.3f}"),
    ("r* none", "sweep_none_rotation_min_abs_deg", "{:.3f}"), ("r* AF", "sweep_afnet_rotation_min_abs_deg", "{:.3f}"),
    ("r* GT", "sweep_gt_lighting_rotation_min_abs_deg", "{:.3f}"),
]


def format_table(results: dict, columns) -> str:
    heads = ["lighting"] + [h for h, _, _ in columns]
    rows = [[name] + [fmt.format(r["mean"][key]) for _, key, fmt in columns] for name, r in results.items()]
    widths = [max(len(x) for x in col) for col in zip(heads, *rows)]
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([line(heads), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, rows)])


def format_depth_table(results: dict, block: str = "per_pair") -> str:
    """One row per lighting, variant and region of the depth sweep: within +-2 %, median |e*|,
    median e*, median / mean sharpness, Phi at the truth, n."""
    heads = ["lighting", "variant", "region", "within", "med|e*|", "med e*", "sharp med", "sharp mean", "Phi(0)", "n"]
    rows = []
    for lighting, r in results.items():
        for n, by_region in r["depth_sweep"][block].items():
            for reg, v in by_region.items():
                f = lambda x, fmt: "-" if x is None else fmt.format(x)  # noqa: E731
                rows.append([lighting, n, reg, f(v["within"], "{:.3f}"), f(v["median_abs"], "{:.4f}"),
                             f(v["median"], "{:+.4f}"), f(v["curvature_median"], "{:.2f}"),
                             f(v["curvature_mean"], "{:.2f}"), f(v["loss_at_truth"], "{:.4f}"), str(v["n"])])
    widths = [max(len(x) for x in col) for col in zip(heads, *rows)]
    line = lambda cells: "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([line(heads), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(line, rows)])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="recon/assets/demo.ckpt", help="recon checkpoint with all four networks")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the held-out sequences (not tuned on)")
    ap.add_argument("--scene", default="abdomen", help="abdomen | colon")
    ap.add_argument("--lightings", default="constant,endoscope,severe", help="comma-separated lighting presets")
    ap.add_argument("--frames", type=int, default=11, help="frames per sequence (2 (frames - 1) pairs)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--sweeps", default="pose", help="comma-separated: pose (the pose sweep), depth (the per-pixel "
                    "depth sweep), or none")
    ap.add_argument("--out", default="research/results/diagnostics.json", help="JSON output path")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    sweeps = tuple(x for x in args.sweeps.split(",") if x and x != "none")
    if set(sweeps) - {"pose", "depth"}:
        from recon.errors import ReconError

        raise ReconError(f"--sweeps {args.sweeps!r}: expected a comma-separated subset of pose, depth (or none)")

    from recon.checkpoints import load_weights
    from recon.errors import ReconError
    from recon.inference import Predictor
    from recon.synth import SynthConfig, generate

    weights = load_weights(args.weights)
    if not weights.has_flow_nets:
        raise ReconError(f"{args.weights}: has no AFNet/OFNet; pass weights with all four networks")
    width, height = weights.input_size
    predictor = Predictor(weights.networks, device="cpu", precision="fp32", batch_size=8)
    start, results = time.perf_counter(), {}
    with tempfile.TemporaryDirectory(prefix="recon-diagnostics-") as tmp:
        for lighting in args.lightings.split(","):
            cfg = SynthConfig(scene=args.scene, lighting=lighting, frames=args.frames, width=width, height=height,
                              seed=args.seed)
            seq = generate(cfg, Path(tmp) / lighting, progress=False, intermediates=True)
            results[lighting] = diagnose(seq, weights, predictor, sweeps)
            print(f"{lighting}: {len(results[lighting]['pairs'])} pairs ({time.perf_counter() - start:.0f} s)",
                  file=sys.stderr)
    report = {"what": "OFNet / V / AFNet / data term against recon synth --intermediates GT (issue 14, item 2)",
              "command": " ".join(["python research/scripts/diagnostics.py", *map(shlex.quote, argv)]),
              "machine": machine(), "wall_s": round(time.perf_counter() - start, 1),
              "settings": {"weights": str(args.weights), "input_size": [width, height], "scene": args.scene,
                           "seed": args.seed, "frames": args.frames, "precision": "fp32",
                           "translation_offsets_mm": T_OFFSETS_MM.tolist(),
                           "rotation_offsets_deg": R_OFFSETS_DEG.tolist(), "sweeps": list(sweeps),
                           **({"depth_offsets": DEPTH_OFFSETS.tolist(), "depth_within": WITHIN,
                               "depth_variants": {k: v[0] for k, v in DEPTH_VARIANTS.items()},
                               "depth_regions": "research.diagnostics.depth_regions (band 2 px, specular > 2/255)"}
                              if "depth" in sweeps else {}),
                           "mask": "GT visibility (the data term and every score)",
                           "units": {"epe": "px", "residual": "grey levels (1/255)",
                                     "sweep": "mean |argmin| mm / deg; rise: D at +-1 mm / deg minus min D"}},
              "results": results}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, report)
    print(format_table(results, TABLE))
    print()
    print(format_table(results, [c for c in TABLE2 if "pose" in sweeps or not c[1].startswith("sweep_")]))
    if "depth" in sweeps:
        print()
        print(format_depth_table(results))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    from recon.errors import ReconError

    try:
        sys.exit(main())
    except ReconError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
