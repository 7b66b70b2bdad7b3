"""Diagnostics of the appearance-flow networks against the GT intermediates (issue 14, item 2).

    .venv/bin/python benchmarks/diagnostics.py [--weights recon/assets/demo.ckpt] [--seed 401]
        [--lightings constant,endoscope,severe] [--frames 11] [--out benchmarks/results/diagnostics.json]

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

Everything runs in fp32 on the CPU (``--threads``, default 1). JSON: settings, the command,
the machine and per-lighting means (per-pair values under ``pairs``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recon import geometry, losses  # noqa: E402
from recon.diagnostics import (appearance_scores, calibrations_of, flow_scores, read_pairs,  # noqa: E402,F401
                               visibility_scores)  # one implementation, shared with pipelines.experiment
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
def diagnose(seq: Path, weights, predictor) -> dict:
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
    sweep_names = ("none", "afnet", "gt_lighting")
    sweep = pose_sweep(gt, refined, sweep_names)
    for n in sweep_names:
        scores[f"sweep_{n}_translation_min_abs_mm"] = np.abs(sweep[n]["translation_mm"]).mean(1)
        scores[f"sweep_{n}_rotation_min_abs_deg"] = np.abs(sweep[n]["rotation_deg"]).mean(1)
        scores[f"sweep_{n}_at_edge_fraction"] = sweep[n]["at_edge"].mean(1)
        scores[f"sweep_{n}_translation_rise"] = sweep[n]["rise"][:, :3].mean(1)
        scores[f"sweep_{n}_rotation_rise"] = sweep[n]["rise"][:, 3:].mean(1)
    means = {k: float(np.mean(v)) for k, v in scores.items()}
    return {"pairs": [list(p) for p in gt["pairs"]], "mean": means,
            "per_pair": {k: [round(float(x), 5) for x in v] for k, v in scores.items()},
            "motion_per_pair_mm": [round(float(torch.linalg.norm(T[:3, 3])), 4) for T in gt["T_src_tgt"]]}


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


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default="recon/assets/demo.ckpt", help="recon checkpoint with all four networks")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the held-out sequences (not tuned on)")
    ap.add_argument("--scene", default="abdomen", help="abdomen | colon")
    ap.add_argument("--lightings", default="constant,endoscope,severe", help="comma-separated lighting presets")
    ap.add_argument("--frames", type=int, default=11, help="frames per sequence (2 (frames - 1) pairs)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--out", default="benchmarks/results/diagnostics.json", help="JSON output path")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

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
            results[lighting] = diagnose(seq, weights, predictor)
            print(f"{lighting}: {len(results[lighting]['pairs'])} pairs ({time.perf_counter() - start:.0f} s)",
                  file=sys.stderr)
    report = {"what": "OFNet / V / AFNet / data term against recon synth --intermediates GT (issue 14, item 2)",
              "command": " ".join(["python benchmarks/diagnostics.py", *map(shlex.quote, argv)]),
              "machine": machine(), "wall_s": round(time.perf_counter() - start, 1),
              "settings": {"weights": str(args.weights), "input_size": [width, height], "scene": args.scene,
                           "seed": args.seed, "frames": args.frames, "precision": "fp32",
                           "translation_offsets_mm": T_OFFSETS_MM.tolist(),
                           "rotation_offsets_deg": R_OFFSETS_DEG.tolist(),
                           "mask": "GT visibility (the data term and every score)",
                           "units": {"epe": "px", "residual": "grey levels (1/255)",
                                     "sweep": "mean |argmin| mm / deg; rise: D at +-1 mm / deg minus min D"}},
              "results": results}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, report)
    print(format_table(results, TABLE))
    print()
    print(format_table(results, TABLE2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    from recon.errors import ReconError

    try:
        sys.exit(main())
    except ReconError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
