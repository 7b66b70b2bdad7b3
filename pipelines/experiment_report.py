"""Rendering of the ablation experiment (``pipelines.experiment``): the sample sheet of one
held-out frame (PNG) and the Markdown report (``docs/RESULTS.md``) with its tables, verdict and
notes. Every number comes from the result of ``pipelines.experiment.build_tables``; nothing here
trains, evaluates or reads a run folder."""

from __future__ import annotations

import os
from pathlib import Path

from pipelines.experiment import ALPHA, CLAIM_REDUCTION, MAX_DEPTH_MM, SNIPPET, VARIANTS, Setting, run_dir_of


# --------------------------------------------------------------------------- sample sheet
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


def _fmt(summary: dict, digits: int = 3) -> str:
    lo, hi = summary["ci95"]
    return f"{summary['mean']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _p(p: float) -> str:
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def table_lines(result: dict, variants: list[str]) -> list[str]:
    """The paper-format table of every lighting set (missing runs marked)."""
    lines: list[str] = []
    for lighting, tab in result["tables"].items():
        runs, cmp = tab["runs"], tab["compare"]
        role = "control: brightness constancy holds" if lighting == "constant" else "brightness changes"
        lines += [f"## Lighting `{lighting}` ({role})", "",
                  "| ID | Variant | Abs Rel | Sq Rel | RMSE | RMSE log | δ<1.25 | ATE (mm) | Δ Abs Rel | p (t) | "
                  "p (Wilcoxon) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for var, (_, row_id, label) in VARIANTS.items():
            if var not in runs:
                if var in variants:
                    lines.append(f"| {row_id} | {label} | *missing* | | | | | | | | |")
                continue
            d, p = runs[var]["depth"], runs[var]["pose"]
            c = cmp.get(var)
            delta = f"{c['rel_change']:+.1%}" if c else "--"
            pt = _p(c["t_test_p"]) if c else "--"
            pw = _p(c["wilcoxon_p"]) if c else "--"
            lines.append(f"| {row_id} | {label} | {_fmt(d['abs_rel'])} | {_fmt(d['sq_rel'])} | {_fmt(d['rmse'], 2)} | "
                         f"{_fmt(d['rmse_log'])} | {_fmt(d['a1'])} | {_fmt(p['ate_snippet'], 2)} | {delta} | {pt} | {pw} |")
        ref = tab.get("reference")
        if ref:
            d = ref["depth"]
            lines.append(f"| -- | *constant depth, median-scaled (no network)* | {_fmt(d['abs_rel'])} | "
                         f"{_fmt(d['sq_rel'])} | {_fmt(d['rmse'], 2)} | {_fmt(d['rmse_log'])} | {_fmt(d['a1'])} | "
                         f"-- | | | |")
        if runs:
            any_run = next(iter(runs.values()))
            lines += ["", f"{any_run['n_frames']} held-out frames, {any_run['n_snippets']} snippets per variant."]
        lines.append("")
    return lines


def verdict_lines(result: dict) -> list[str]:
    """One bullet per lighting set: the target, held or not, and the measured numbers."""
    targets = [  # (lighting, label when measured, label when missing)
        ("severe", f"**severe** (target: full model's Abs Rel >= {CLAIM_REDUCTION:.0%} below the baseline's, "
                   f"paired t-test p < {ALPHA})",
         "**severe** (the claim): not measured yet (the baseline or the full run is missing)."),
        ("endoscope", "**endoscope** (target: full model significantly better than the baseline)",
         "**endoscope**: not measured yet."),
        ("constant", "**constant** (control; target: full model not significantly worse than the baseline)",
         "**constant** (the control): not measured yet."),
    ]
    lines: list[str] = []
    for lighting, label, missing in targets:
        r = result["verdict"].get(lighting)
        if r is None:
            lines.append(f"- {missing}")
            continue
        change = "measured change" if lighting == "severe" else "change"
        lines.append(f"- {label}: **{'holds' if r['holds'] else 'does not hold'}** -- "
                     f"{change} {r['rel_change']:+.1%}, t-test p = {_p(r['t_test_p'])}, "
                     f"Wilcoxon p = {_p(r['wilcoxon_p'])}.")
    return lines


def render_report(result: dict, meta: dict, img_links: dict[str, str], extras: list[tuple[dict, dict]] = ()) -> str:
    """docs/RESULTS.md from the tables (every number from ``result``; nothing hard-coded)."""
    s = meta["setting"]
    scenes = s["scenes"]
    lines = ["# Results: appearance flow vs baseline and affine brightness on synthetic endoscopy", "",
             f"Generated by `benchmarks/ablation.py` on {meta['generated_at']} from the cached runs in "
             f"`{meta['out_name']}` (setting `{s['name']}`). Every number below is read from the runs' "
             f"`eval.json` files; re-run the commands to regenerate them.", ""]
    lines += ["## Verdict", ""] + verdict_lines(result)
    if result["missing"]:
        lines += ["", f"**Incomplete table**: {len(result['missing'])} run(s) missing: "
                      f"{', '.join(result['missing'])}. Finish them with the run command below (it resumes)."]
    lines += ["", "## Setup", "",
              f"- Budget (identical for every variant): {meta['budget']}.",
              f"- Training data per lighting set: {len(s['train_seeds']) * len(scenes)} sequences "
              f"(scenes {', '.join(scenes)} x seeds {s['train_seeds']}, {s['train_frames']} frames each); held-out: "
              f"scenes {', '.join(scenes)} x seeds {s['test_seeds']} ({s['test_frames']} frames each; other meshes, "
              f"textures and trajectories). Same seeds for every lighting set.",
              f"- Variants are the presets `configs/<variant>.yaml`, trained by `pipelines.train.train` (the path of "
              f"`recon train`), only data, sizes and the step budget overridden. Variants with an OFNet stage "
              f"(AM + CM, full) also get the stage-1 OFNet steps.",
              f"- Depth: Table 2 metrics per frame, per-frame median scaling, GT valid in (0.001, {MAX_DEPTH_MM:g}) mm, "
              f"mean with 95% t-interval over frames. Pose: the reference's snippet ATE (`ate_snippet` of "
              f"`recon.evaluation.pose_metrics`, mm: windows of up to {SNIPPET} positions, least-squares scale, "
              f"sqrt(sum of squared errors) / positions) of the chained PoseNet motions, mean with 95% CI over snippets. "
              f"p-values: paired two-sided t-test / Wilcoxon signed-rank of the per-frame Abs Rel against the "
              f"baseline on the same frames.",
              f"- Machine: {meta['machine']['cpu']} ({meta['machine']['cpu_count']} cores, shared), "
              f"GPU: {meta['machine']['gpu'] or 'none'}; torch {meta['machine']['torch']}, "
              f"{meta['threads'] or 'default'} torch thread(s).",
              f"- Wall time: {meta['train_seconds'] / 60:.1f} min training + {meta['eval_seconds'] / 60:.1f} min "
              f"evaluation summed over the cached runs; {meta['span_seconds'] / 60:.1f} min from the first run's start to "
              f"the last evaluation (data generation included; longer if spread over sittings).", "",
              "Commands:", "", "```", meta["run_command"], meta["report_command"], "```", ""]
    lines += table_lines(result, meta["variants"])
    for extra_result, extra_meta in extras:
        lines += [f"## Additional run: {extra_meta['budget']}", "",
                  f"Same data, variants {', '.join(extra_meta['variants'])}, from the cache in "
                  f"`{extra_meta['out_name']}`; command: `{extra_meta['run_command']}`.", ""]
        lines += verdict_lines(extra_result)
        if extra_result["missing"]:
            lines += ["", f"Missing: {', '.join(extra_result['missing'])} (re-run the command to finish them)."]
        lines += [""] + [ln.replace("## Lighting", "### Lighting") for ln in table_lines(extra_result, extra_meta["variants"])]
    if img_links:
        lines += ["## Sample outputs (one held-out frame)", "",
                  "Target, disparity (magma, 1-99 percentile), appearance flow magnitude |C| (mean over channels, "
                  "scaled to its max) and visibility V (white = visible).", ""]
        for key, link in img_links.items():
            lines += [f"**{key}**", "", f"![{key}]({link})", ""]
    lines += ["## Notes", "", meta["notes"], ""]
    return "\n".join(lines)


def closing_notes(result: dict, setting: Setting) -> str:
    v = result["verdict"]
    parts = []
    if setting.name != "paper":
        parts.append(f"This is the reduced `{setting.name}` setting ({setting.budget()}), far below the paper's "
                     f"budget (320x256, width 1.0, batch 12, 20 + 20 epochs, ImageNet encoders): the networks are "
                     f"small and trained from scratch for about a thousand steps, so absolute errors are high and "
                     f"differences between variants are partly training noise (one seed per variant). The `paper` setting runs the same "
                     f"code at the paper's sizes on a GPU; its numbers are not part of this report.")
    for lighting, tab in result["tables"].items():
        ref, runs = tab.get("reference"), tab["runs"]
        if not ref or not runs:
            continue
        floor = ref["depth"]["abs_rel"]["mean"]
        # "beats" = the variant's whole CI95 lies below the floor's mean (not just a lower mean)
        below = [v for v, r in runs.items() if r["depth"]["abs_rel"]["ci95"][1] < floor]
        if not below:
            why = (" Under constant lighting an image is the albedo alone, with no shading cue to depth, which a "
                   "small from-scratch DepthNet does not get past at this budget." if lighting == "constant" else "")
            parts.append(f"Under `{lighting}` no variant clearly beats (CI95 below) a median-scaled constant depth map (Abs Rel "
                         f"{floor:.3f}): at this budget the DepthNets have not learned usable structure yet, so the "
                         f"comparison says little about the method.{why}")
        else:
            parts.append(f"Under `{lighting}` {len(below)} of {len(runs)} variants clearly beat (CI95 below) a median-scaled constant depth "
                         f"map (Abs Rel {floor:.3f}): {', '.join(below)}.")
    sv = v.get("severe")
    if sv is not None and not sv["holds"]:
        parts.append(f"The severe-lighting target is missed with the measured change of {sv['rel_change']:+.1%} "
                     f"(t-test p = {_p(sv['t_test_p'])}). Likely limits: the tiny budget (AFNet and OFNet have to "
                     f"learn from scratch in the same steps the baseline spends on depth alone; OFNet learns almost "
                     f"no flow in its stage-one steps, so registration and V are poor), the reduced width "
                     f"and resolution, and the held-out set size (frames of a sequence are correlated, so the "
                     f"p-values are optimistic).")
    elif sv is not None:
        parts.append("Frames of one sequence are correlated, so the per-frame p-values are optimistic.")
    return " ".join(parts) or "-"




def write_report(report: Path, img_dir: Path, out: Path, result: dict, meta: dict,
                 extras: list[tuple[dict, dict]] = ()) -> None:
    """Write the Markdown report to ``report`` with the sample PNGs of one lighting set (``severe``
    where measured) copied from the runs in ``out`` to ``img_dir`` and linked relatively."""
    from recon.io import write_text_atomic

    variants, lightings = meta["variants"], meta["lightings"]
    links = {}
    pick = "severe" if "severe" in lightings else lightings[0]
    for v in variants:
        src = run_dir_of(out, pick, v) / "sample.png"
        if src.is_file():
            img_dir.mkdir(parents=True, exist_ok=True)
            dst = img_dir / f"ablation_{pick}_{v}.png"
            copy_png(src, dst)
            links[f"{pick} / {VARIANTS[v][2]}"] = os.path.relpath(dst, report.parent)
    write_text_atomic(report, render_report(result, meta, links, extras))
