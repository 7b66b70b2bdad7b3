"""Rendering of the ablation experiment (``research.experiment``): the sample sheet of one
held-out frame (PNG) and the Markdown report (``research/results/RESULTS.md``) with its tables, verdict and
notes. Every number comes from the result of ``research.experiment.build_tables``; nothing here
trains or evaluates (``write_report`` only copies the runs' sample PNGs)."""

from __future__ import annotations

import os
from pathlib import Path

from research.experiment import (
    ALPHA,
    CLAIM_REDUCTION,
    MAX_DEPTH_MM,
    SNIPPET,
    VARIANTS,
    Setting,
    flow_variants,
    ofnet_good_enough,
    run_dir_of,
)
from research.samples import copy_png, write_sample  # noqa: F401  (re-exported for the scripts)


# --------------------------------------------------------------------------- sample sheet
def _fmt(summary: dict, digits: int = 3) -> str:
    lo, hi = summary["ci95"]
    return f"{summary['mean']:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _p(p: float) -> str:
    return f"{p:.2g}" if p >= 1e-4 else f"{p:.1e}"


def _num(x, fmt: str = "{:.3f}") -> str:
    return "--" if x is None else fmt.format(x)


def table_lines(result: dict, variants: list[str]) -> list[str]:
    """The paper-format table of every lighting set (mean over seeds [95% CI over seeds]; missing
    runs marked), then its diagnostics."""
    lines: list[str] = []
    seeds = result["seeds"]
    for lighting, tab in result["tables"].items():
        summary, cmp = tab["summary"], tab["compare"]
        role = "control: brightness constancy holds" if lighting == "constant" else "brightness changes"
        lines += [f"## Lighting `{lighting}` ({role})", "",
                  "| ID | Variant | seeds | Abs Rel | Abs Rel per seed | Sq Rel | RMSE | RMSE log | δ<1.25 | ATE (mm) | "
                  "Δ Abs Rel | p (t) | p (Wilcoxon) | p (t, seed means) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for var, (_, row_id, label) in VARIANTS.items():
            if var not in summary:
                if var in variants:
                    lines.append(f"| {row_id} | {label} | 0 | *missing* |" + " |" * 10)
                continue
            m, c = summary[var], cmp.get(var)
            per_seed = " / ".join(f"{v:.3f}" for v in m["abs_rel"]["per_seed"].values())
            delta = f"{c['rel_change']:+.1%}" if c else "--"
            if c and c.get("against", "baseline") != "baseline":
                delta += f" vs {c['against']}"
            ps = (_p(c["t_test_p"]), _p(c["wilcoxon_p"]), _p(c["seed_t_test_p"])) if c else ("--",) * 3
            lines.append(f"| {row_id} | {label} | {len(m['abs_rel']['per_seed'])} | {_fmt(m['abs_rel'])} | {per_seed} | "
                         f"{_fmt(m['sq_rel'])} | {_fmt(m['rmse'], 2)} | {_fmt(m['rmse_log'])} | {_fmt(m['a1'])} | "
                         f"{_fmt(m['ate_snippet'], 2)} | {delta} | {' | '.join(ps)} |")
        ref = tab.get("reference")
        if ref:
            d = ref["depth"]
            lines.append(f"| -- | *constant depth, median-scaled (no network)* | -- | {_fmt(d['abs_rel'])} | | "
                         f"{_fmt(d['sq_rel'])} | {_fmt(d['rmse'], 2)} | {_fmt(d['rmse_log'])} | {_fmt(d['a1'])} | "
                         f"-- | | | | |")
        lines += scene_lines(tab.get("scenes") or {})
        if tab["runs"]:
            any_run = next(iter(next(iter(tab["runs"].values())).values()))
            lines += ["", f"Training seeds {seeds}; {any_run['n_frames']} held-out frames and "
                          f"{any_run['n_snippets']} pose snippets per run. The constant-depth row's CI is over frames."]
        lines += [""] + diagnostics_lines(lighting, tab) + [""]
    return lines


def scene_lines(scenes: dict) -> list[str]:
    """Abs Rel per scene (``experiment.scene_breakdown``): mean over seeds, change against the
    baseline and its paired p (seed x frame) within the scene, and the constant depth map there."""
    if not scenes:
        return []
    names = list(scenes)
    variants = list(dict.fromkeys(v for sc in scenes.values() for v in sc["variants"]))
    lines = ["", "Per scene (Abs Rel, mean over seeds; change against the baseline (GT-motion rows: against "
                 "the GT-motion baseline), p over seed x frame pairs within the scene):", "",
             "| Variant | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for v in variants:
        label = VARIANTS[v][2] if v in VARIANTS else v
        cells = []
        for sc in names:
            row = scenes[sc]["variants"].get(v)
            if row is None:
                cells.append("")
                continue
            text = f"{row['mean']:.3f}"
            if "rel_change" in row:
                text += f": {row['rel_change']:+.1%} (p {_p(row['t_test_p'])})"
            cells.append(text)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    consts = [scenes[sc].get("constant") for sc in names]
    if any(c is not None for c in consts):
        lines.append("| *constant depth, median-scaled* | " +
                     " | ".join("" if c is None else f"{c:.3f}" for c in consts) + " |")
    return lines


DIAG_COLUMNS = (  # (header, key in eval.json's diagnostics, format)
    ("OFNet EPE (px)", "of_epe_px", "{:.2f}"), ("zero-flow EPE (px)", "zero_flow_epe_px", "{:.2f}"),
    ("V IoU visible", "V_iou_visible", "{:.3f}"), ("V IoU hidden", "V_iou_hidden", "{:.3f}"),
    ("C corr (perfect C)", "afnet_corr_with_perfect_C", "{:.2f}"),
    ("C corr, GT registration", "afnet_gt_registration_corr_with_perfect_C", "{:.2f}"),
    ("residual none (grey)", "residual_none_grey", "{:.2f}"), ("residual AFNet (grey)", "residual_afnet_grey", "{:.2f}"),
)


POSE_COLUMNS = (
    ("PoseNet rotation (deg)", "pose_rotation_deg", "{:.3f}"), ("GT rotation (deg)", "gt_rotation_deg", "{:.3f}"),
    ("rotation along GT", "pose_rotation_along_gt", "{:.2f}"), ("rotation error (deg)", "pose_rotation_error_deg", "{:.3f}"),
    ("translation direction error (deg)", "pose_translation_direction_error_deg", "{:.1f}"),
    ("translation length ratio", "pose_translation_length_ratio", "{:.2f}"),
)


def diag_table(diag: dict, columns) -> list[str]:
    """A Markdown table of ``columns`` (header, key, format) over variant -> seed -> diagnostics,
    per seed and the mean over seeds; only variants with any of the keys ([] when none has)."""
    import numpy as np

    keys = [k for _, k, _ in columns]
    rows_of = {v: [(str(s), d) for s, d in sorted(by_seed.items()) if d and any(k in d for k in keys)]
               for v, by_seed in diag.items()}
    rows_of = {v: r for v, r in rows_of.items() if r}
    if not rows_of:
        return []
    lines = ["| variant | seed | " + " | ".join(h for h, _, _ in columns) + " |", "|---|---|" + "---|" * len(columns)]
    for v, rows in rows_of.items():
        mean = {k: float(np.mean([d[k] for _, d in rows])) for k in keys if all(k in d for _, d in rows)}
        for name, d in rows + [("mean", mean)]:
            lines.append(f"| {v} | {name} | " + " | ".join(_num(d.get(k), f) for _, k, f in columns) + " |")
    return lines


def diagnostics_lines(lighting: str, tab: dict) -> list[str]:
    """The shared OFNet's EPE against zero flow's, and per variant with OFNet (per seed, mean) the
    intermediates against their GT on the held-out pairs."""
    lines = [f"### Diagnostics `{lighting}` (held-out pairs, GT-visible pixels)", ""]
    of = tab.get("ofnet")
    if of is None or "held_out" not in of:
        lines.append("Shared OFNet: not trained yet.")
    else:
        h, last = of["held_out"], of["curve"][-1]
        target = of.get("target_ratio")
        status = ("no target (trained to the cap)" if target is None else
                  f"target EPE <= {target:g} x zero flow's **{'reached' if of['reached_target'] else 'NOT reached'}** "
                  f"on the flow-check pairs (ratio {last['ratio']:.2f} at step {last['step']})")
        curve = ", ".join(f"{p['step']}: {p['ratio']:.2f}" for p in of["curve"])
        lines += [f"Shared stage-one OFNet ({of['steps']} steps, {of['train_seconds'] / 60:.1f} min, seed {of['seed']}): "
                  f"{status}. Held-out EPE {h['epe_px']:.2f} px vs zero flow's {h['zero_flow_epe_px']:.2f} px "
                  f"(ratio {h['ratio']:.2f}, {h['n_pairs']} pairs: the held-out bar of <= {target or 0:g} x zero flow's "
                  f"**{'met' if ofnet_good_enough(of) else 'NOT met'}**). Flow-check ratio by step: {curve}.", ""]
    diag = tab.get("diagnostics", {})
    table = diag_table(diag, DIAG_COLUMNS)
    if table:
        lines += table + ["", "C corr: Pearson correlation of C V with the perfect C = -(GT brightness change); with the GT "
                              "registration AFNet sees the GT-warped source (what it would give were OFNet perfect). "
                              "Residual: |brightness + C V| in grey levels (none: the change left uncalibrated)."]
    table = diag_table(diag, POSE_COLUMNS)
    if table:
        lines += ([""] if lines[-1] else []) + table + ["", "PoseNet on the held-out pairs against the GT motion (rows that train with the GT motion "
                              "have none): its rotation and the true one per frame; along GT: the share of the true "
                              "rotation it turns (projection of its axis-angle on the true one; 1 = all, 0 = none); "
                              "translation in mm by each pair's median depth ratio GT / DepthNet."]
    return lines
    lines += ["| variant | seed | " + " | ".join(h for h, _, _ in DIAG_COLUMNS) + " |",
              "|---|---|" + "---|" * len(DIAG_COLUMNS)]
    for v, by_seed in diag.items():
        rows = [(str(s), d) for s, d in sorted(by_seed.items()) if d]
        mean = {k: float(np.mean([d[k] for _, d in rows])) for _, k, _ in DIAG_COLUMNS if all(k in d for _, d in rows)}
        for name, d in rows + [("mean", mean)]:
            lines.append(f"| {v} | {name} | " + " | ".join(_num(d.get(k), f) for _, k, f in DIAG_COLUMNS) + " |")
    lines += ["", "C corr: Pearson correlation of C V with the perfect C = -(GT brightness change); with the GT "
                  "registration AFNet sees the GT-warped source (what it would give were OFNet perfect). Residual: "
                  "|brightness + C V| in grey levels (none: the change left uncalibrated)."]
    return lines


LIMITS = {
    "none": "the target holds",
    "ofnet": "the shared OFNet (its held-out EPE is above the target: registration and V feed noise into every AF variant)",
    "posenet": "PoseNet (the GT motion in place of its own lowers the baseline's Abs Rel by more than the claimed "
               "gain; its rotation against the true one is in the diagnostics)",
    "afnet": "AFNet (the oracle calibration beats the baseline, the full model does not)",
    "benchmark": "the benchmark itself (even the GT brightness change in place of AFNet does not beat the baseline)",
}


def verdict_lines(result: dict) -> list[str]:
    """One bullet per lighting set (target held or not, with the numbers), the oracle's bound and
    what limits the gap, all computed from ``result["verdict"]``."""
    targets = [  # (lighting, label when measured, label when missing)
        ("severe", f"**severe** (target: full model's Abs Rel >= {CLAIM_REDUCTION:.0%} below the baseline's, "
                   f"paired t-test p < {ALPHA})",
         "**severe** (the claim): not measured yet (the baseline or the full run is missing)."),
        ("endoscope", "**endoscope** (target: full model significantly better than the baseline)",
         "**endoscope**: not measured yet."),
        ("constant", "**constant** (control; target: full model not significantly worse than the baseline)",
         "**constant** (the control): not measured yet."),
        ("wet", f"**wet** (severe with a flowing water film's glints; severe's target: Abs Rel >= "
                f"{CLAIM_REDUCTION:.0%} below the baseline's, p < {ALPHA})",
         "**wet**: not measured yet."),
    ]
    v = result["verdict"]
    lines: list[str] = []
    for lighting, label, missing in targets:
        r = v.get(lighting)
        if r is None:
            if lighting in result["tables"]:
                lines.append(f"- {missing}")
            continue
        lines.append(f"- {label}: **{'holds' if r['holds'] else 'does not hold'}** -- change {r['rel_change']:+.1%}, "
                     f"t-test p = {_p(r['t_test_p'])}, Wilcoxon p = {_p(r['wilcoxon_p'])} (pairs of seed x frame); "
                     f"t-test over seed means p = {_p(r['seed_t_test_p'])}.")
    for lighting, o in v.get("oracle", {}).items():
        if o["beats_baseline"]:
            how = f"beats the baseline by {-o['rel_change']:.1%}"
        elif o["rel_change"] > 0 and o["t_test_p"] < ALPHA:
            how = f"is {o['rel_change']:.1%} worse than the baseline"
        else:
            how = f"does not beat the baseline significantly (change {o['rel_change']:+.1%})"
        lines.append(f"- Under `{lighting}` the oracle {how} (p = {_p(o['t_test_p'])}).")
    for lighting, o in v.get("oracle_gt_motion", {}).items():
        lines.append(f"- Under `{lighting}` with the GT motion in place of PoseNet's, the oracle calibration (V = 1) "
                     f"changes Abs Rel by {o['rel_change']:+.1%} against the GT-motion baseline (p = {_p(o['t_test_p'])}): "
                     f"what calibration can buy once the motion is right.")
    for lighting, limit in v.get("limits", {}).items():
        if limit is not None:
            lines.append(f"- What limits the full model under `{lighting}`: {LIMITS[limit]}.")
    return lines


def render_report(result: dict, meta: dict, img_links: dict[str, str]) -> str:
    """research/results/RESULTS.md from the tables (every number from ``result``; nothing hard-coded)."""
    s = meta["setting"]
    scenes = s["scenes"]
    lines = ["# Results: appearance flow vs baseline, affine brightness and the oracle bound on synthetic endoscopy", "",
             f"Generated by `research/scripts/ablation.py` on {meta['generated_at']} from the cached runs in "
             f"`{meta['out_name']}` (setting `{s['name']}`, training seeds {meta['seeds']}). Every number below is "
             f"read from the runs' `eval.json` / `state.json` files; re-run the commands to regenerate them.", ""]
    lines += ["## Verdict", ""] + verdict_lines(result)
    if result["missing"]:
        lines += ["", f"**Incomplete table**: {len(result['missing'])} run(s) missing: "
                      f"{', '.join(result['missing'])}. Finish them with the run command below (it resumes)."]
    shared = flow_variants(meta["variants"])
    lines += ["", "## Setup", "",
              f"- Budget (identical for every variant): {meta['budget']}.",
              f"- Training data per lighting set: {len(s['train_seeds']) * len(scenes)} sequences "
              f"(scenes {', '.join(scenes)} x synth seeds {s['train_seeds']}, {s['train_frames']} frames each); held-out: "
              f"scenes {', '.join(scenes)} x synth seeds {s['test_seeds']} ({s['test_frames']} frames each; other meshes, "
              f"textures and trajectories); the shared OFNet is checked on synth seeds {s['flow_check_seeds']} "
              f"({s['flow_check_frames']} frames). Every sequence carries the GT intermediates "
              f"(`recon synth --intermediates`). Same seeds for every lighting set.",
              f"- Variants are the presets `configs/<variant>.yaml`, trained by `pipelines.train.train` (the path of "
              f"`recon train`) once per training seed (initialisation, data order, augmentation), only data, sizes and "
              f"the step budget overridden. Variants with an OFNet stage ({', '.join(shared) or 'none here'}) skip it "
              f"and start from the lighting set's shared OFNet (`configs/stage1.yaml`, trained once, seed "
              f"{s['flow_seed']}); DepthNet + PoseNet start from the seed's warm-up."
              + (" GT-motion rows (`*_gt_motion`, `method.motion: oracle`) warp with the GT camera motion in "
                 "place of PoseNet's and train no PoseNet; they are compared with the GT-motion baseline, and "
                 "their ATE is the warm-up's PoseNet." if any(v.endswith("_gt_motion") for v in meta["variants"])
                 else ""),
              f"- Depth: Table 2 metrics per frame, per-frame median scaling, GT valid in (0.001, {MAX_DEPTH_MM:g}) mm; "
              f"a run's value is its mean over held-out frames, a table entry the mean over seeds with the 95% "
              f"t-interval over seed means. Pose: the reference's snippet ATE (`ate_snippet` of "
              f"`recon.evaluation.pose_metrics`, mm: windows of up to {SNIPPET} positions, least-squares scale, "
              f"sqrt(sum of squared errors) / positions) of the chained PoseNet motions, likewise over seeds. "
              f"p-values: paired two-sided t-test / Wilcoxon signed-rank of the per-frame Abs Rel against the "
              f"baseline, pairs = same training seed and same held-out frame (`recon.stats.paired_by_key`), and a "
              f"paired t-test of the seed means.",
              f"- Machine: runs trained on {'; '.join(meta.get('trained_on') or []) or 'a machine they did not record'}; "
              f"this report built on {meta['machine']['cpu']} ({meta['machine']['cpu_count']} cores, shared), "
              f"GPU: {meta['machine']['gpu'] or 'none'}; torch {meta['machine']['torch']}, "
              f"{meta['threads'] or 'default'} torch thread(s) per process. Compare runs trained on one machine: "
              f"floating-point results differ between CPUs and thread counts.",
              f"- Compute: {meta['train_seconds'] / 60:.1f} min training + {meta['eval_seconds'] / 60:.1f} min "
              f"evaluation summed over the tabulated runs; shared stages, reported separately: "
              f"{meta['ofnet_seconds'] / 60:.1f} min of OFNet training (one per lighting set) and "
              f"{meta['warmup_seconds'] / 60:.1f} min of warm-ups (one per lighting set and seed); "
              f"{meta['span_seconds'] / 60:.1f} min of wall time from each sitting's start to its last evaluation, "
              f"summed over sittings.", "",
              "Commands:", "", "```", meta["run_command"], meta["report_command"], "```", ""]
    lines += table_lines(result, meta["variants"])
    if img_links:
        lines += ["## Sample outputs (one held-out frame, seed of the first tabulated run)", "",
                  "Target, disparity (magma, 1-99 percentile), appearance flow magnitude |C| (mean over channels, "
                  "scaled to its max) and visibility V (white = visible).", ""]
        for key, link in img_links.items():
            lines += [f"**{key}**", "", f"![{key}]({link})", ""]
    lines += ["## Notes", "", meta["notes"], ""]
    return "\n".join(lines)


def closing_notes(result: dict, setting: Setting) -> str:
    v = result["verdict"]
    n_seeds = len(result["seeds"])
    parts = []
    if setting.name != "paper":
        parts.append(f"This is the reduced `{setting.name}` setting ({setting.budget()}), far below the paper's "
                     f"budget (320x256, width 1.0, batch 12, 20 + 20 epochs, ImageNet encoders): the networks are "
                     f"small and trained from scratch for about a thousand steps, so absolute errors are high. "
                     f"{n_seeds} training seed(s) per variant: the CI over seeds says how much of a difference is "
                     f"run-to-run noise. The `paper` setting runs the same code at the paper's sizes on a GPU; its "
                     f"numbers are not part of this report.")
    for lighting, tab in result["tables"].items():
        ref, summary = tab.get("reference"), tab["summary"]
        if not ref or not summary:
            continue
        floor = ref["depth"]["abs_rel"]["mean"]
        # "beats" = the variant's CI95 over seeds lies below the floor's mean (not just a lower mean)
        below = [var for var, m in summary.items() if m["abs_rel"]["ci95"][1] < floor]
        if not below:
            parts.append(f"Under `{lighting}` no variant clearly beats (CI95 below) a median-scaled constant depth map "
                         f"(Abs Rel {floor:.3f}): at this budget the DepthNets have not learned usable structure, so "
                         f"the comparison says little about the method.")
        else:
            parts.append(f"Under `{lighting}` {len(below)} of {len(summary)} variants clearly beat (CI95 below) a "
                         f"median-scaled constant depth map (Abs Rel {floor:.3f}): {', '.join(below)}.")
    sv = v.get("severe")
    if sv is not None and not sv["holds"]:
        limit = v.get("limits", {}).get("severe")
        why = {"ofnet": "give OFNet more stage-one steps (--flow-max-steps) until it reaches its EPE target",
               "posenet": "PoseNet's motion error outweighs what calibration can buy; the GT-motion rows bound the "
                          "calibration's gain without it, and a PoseNet that follows the camera's rotation is the "
                          "next budget",
               "afnet": "AFNet's calibration is the gap: a longer stage two or a wider AFNet would be the next budget",
               "benchmark": "the generator's brightness changes are not what limits depth here (SSIM may absorb "
                            "them): the benchmark cannot show the claim until its brightness model or lighting "
                            "presets change (for physical reasons, not tuned towards AF)"}.get(limit, "")
        parts.append(f"The severe-lighting target is missed with the measured change of {sv['rel_change']:+.1%} "
                     f"(t-test p = {_p(sv['t_test_p'])})" + (f"; from the diagnostics: {why}." if why else "."))
    parts.append("Frames of one sequence are correlated, so the per-frame p-values are optimistic; the t-test over "
                 "seed means is the conservative one.")
    return " ".join(parts) or "-"


def write_report(report: Path, img_dir: Path | None, out: Path, result: dict, meta: dict) -> None:
    """Write the Markdown report to ``report`` with the sample PNGs of one lighting set (``severe``
    where measured) and the first tabulated seed copied from the runs in ``out`` to ``img_dir``
    and linked relatively. ``img_dir`` None: ``img/<report's stem>/`` next to the report, so
    reports of different settings in one folder keep their own images (same file names)."""
    from recon.io import write_text_atomic

    img_dir = Path(img_dir) if img_dir is not None else report.parent / "img" / report.stem

    variants, lightings, seed = meta["variants"], meta["lightings"], meta["seeds"][0]
    links = {}
    pick = "severe" if "severe" in lightings else lightings[0]
    for v in variants:
        src = run_dir_of(out, pick, v, seed) / "sample.png"
        dst = img_dir / f"ablation_{pick}_{v}.png"
        if src.is_file():
            img_dir.mkdir(parents=True, exist_ok=True)
            copy_png(src, dst)
        if src.is_file() or dst.is_file():  # an export holds no PNGs: keep the ones already rendered
            links[f"{pick} / {VARIANTS[v][2]} (seed {seed})"] = os.path.relpath(dst, report.parent)
    write_text_atomic(report, render_report(result, meta, links))
