"""Can training's objective tell the camera's rotation from a sideways translation? (issue 14)

    python research/scripts/motion_fit.py --out OUT --lighting severe constant \\
        --variants baseline --seeds 0 1 2 --json research/results/motion_fit.json

PoseNet trained in the ablation turns a tenth of the true rotation and makes up for it with
translation. This asks whether the objective itself leads there. For each held-out GT pair of an
ablation folder (``research/scripts/ablation.py --out OUT``; read only) the motion is fitted to
minimise the baseline's data term D (``research.diagnostics.fit_motion``: Adam on axis-angle and
translation, as training's gradient moves a PoseNet output) at a given depth:

- ``from_zero``: from no motion at all, the start of a PoseNet trained from scratch;
- ``no_rotation``: from no motion with the rotation held at zero (the best a PoseNet that cannot
  turn does);
- ``from_truth``: from the GT motion (where the objective's own minimum near the truth lies).

The depth is the GT one and, per trained run, its DepthNet's (in mm by the pair's median depth
ratio). Reported per lighting set, scene and depth: the fitted rotation against the true one
(angle, error, the share turned along the true axis), the translation's direction error, and D x
1000 at each fit and at the truth. Evaluation only: GT is read here, never at use time.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # run as a plain script from anywhere
    sys.path.insert(0, str(REPO))

from recon.errors import ReconError  # noqa: E402

STARTS = ("from_zero", "no_rotation", "from_truth")


def fit_pairs(gt: dict, depth, steps: int, lr: float) -> dict:
    """Per pair of ``gt`` (``research.diagnostics.read_pairs``) at ``depth`` (P, 1, H, W, mm): for each
    start, the fitted motion's errors against the GT one and its D; plus D at the GT motion.
    name -> (P,) float64."""
    import torch

    from research.diagnostics import fit_motion, motion_errors, rotation_along_gt, warped_data_term

    src, tgt, K, T_gt = gt["source"], gt["target"], gt["K"], gt["T_src_tgt"].double()
    zero = torch.eye(4, dtype=torch.float64).repeat(len(T_gt), 1, 1)
    out = {"gt_rotation_deg": motion_errors(T_gt, T_gt, torch.ones(len(T_gt)))["rotation_gt_deg"],
           "D_truth": warped_data_term(src, tgt, depth, T_gt, K)}
    for start in STARTS:
        T = fit_motion(src, tgt, depth, K, T_gt if start == "from_truth" else zero,
                       rotation=start != "no_rotation", steps=steps, lr=lr)
        e = motion_errors(T, T_gt, torch.ones(len(T_gt)))
        out.update({f"{start}_rotation_deg": e["rotation_net_deg"], f"{start}_rotation_error_deg": e["rotation_error_deg"],
                    f"{start}_rotation_along_gt": rotation_along_gt(T, T_gt),
                    f"{start}_translation_direction_error_deg": e["translation_direction_error_deg"],
                    f"{start}_D": warped_data_term(src, tgt, depth, T, K)})
    return out


def network_depth_mm(ckpt: Path, gt: dict):
    """The run's DepthNet depth of the pairs' targets, scaled to mm by each pair's median ratio."""
    from recon import geometry
    from recon.checkpoints import load_networks
    from recon.inference import Predictor

    networks, _ = load_networks(ckpt)
    depth = Predictor(networks, device="cpu", precision="fp32").depth(gt["target"]).float().cpu()
    return depth / geometry.median_depth_ratio(depth, gt["depth"]).view(-1, 1, 1, 1)


def summarise(per_pair: dict) -> dict:
    """Means over pairs (D x 1000) and the share of pairs whose fit from zero ends within 0.1 deg
    of the true rotation."""
    out = {k: float(np.mean(v) * (1000 if k.endswith("D") or k == "D_truth" else 1)) for k, v in per_pair.items()}
    out["from_zero_reaches_truth"] = float(np.mean(per_pair["from_zero_rotation_error_deg"] < 0.1))
    out["n_pairs"] = int(len(per_pair["D_truth"]))
    return out


COLUMNS = (("GT rot (deg)", "gt_rotation_deg", "{:.2f}"), ("fit rot", "from_zero_rotation_deg", "{:.2f}"),
           ("rot err", "from_zero_rotation_error_deg", "{:.2f}"), ("along GT", "from_zero_rotation_along_gt", "{:.2f}"),
           ("t dir err (deg)", "from_zero_translation_direction_error_deg", "{:.1f}"),
           ("reaches truth", "from_zero_reaches_truth", "{:.0%}"),
           ("D truth", "D_truth", "{:.2f}"), ("D fit", "from_zero_D", "{:.2f}"),
           ("D no rotation", "no_rotation_D", "{:.2f}"), ("D near truth", "from_truth_D", "{:.2f}"))


def table(results: dict) -> str:
    lines = ["| lighting | scene | depth | " + " | ".join(h for h, _, _ in COLUMNS) + " |",
             "|" + "---|" * (len(COLUMNS) + 3)]
    for lighting, scenes in results.items():
        for scene, depths in scenes.items():
            for depth, r in depths.items():
                lines.append(f"| {lighting} | {scene} | {depth} | " + " | ".join(f.format(r[k]) for _, k, f in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--out", type=Path, required=True, help="the ablation folder (research/scripts/ablation.py --out)")
    p.add_argument("--lighting", nargs="+", default=["severe", "constant"])
    p.add_argument("--variants", nargs="*", default=["baseline"],
                   help="trained runs whose DepthNet depth is also fitted at (none: GT depth only)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="training seeds of those runs")
    p.add_argument("--steps", type=int, default=200, help="Adam steps per fit (default 200)")
    p.add_argument("--lr", type=float, default=0.02, help="Adam step (rad, mm; default 0.02)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    args = p.parse_args(argv)
    try:
        return _run(args)
    except ReconError as e:
        print(f"motion_fit: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import torch

    from research.experiment import load_settings, machine_info, scene_of, specs_of, trained_checkpoint
    from research.diagnostics import read_pairs

    if args.steps < 1 or not args.lr > 0:
        raise ReconError(f"--steps {args.steps} / --lr {args.lr}: need at least 1 step and a positive step size")
    setting = load_settings(args.out, hint="; pass the --out of research/scripts/ablation.py")
    torch.set_num_threads(1)
    t0 = time.time()
    results: dict = {}
    for lighting in args.lighting:
        for spec in specs_of(setting, lighting).test:
            folder = args.out / "data" / spec
            if not (folder / "sequence.json").is_file():
                raise ReconError(f"{folder}: held-out sequence missing; run research/scripts/ablation.py --lighting {lighting} "
                                 f"on this folder first")
            gt = read_pairs(folder)
            depths = {"GT": gt["depth"]}
            for v in args.variants:
                for s in args.seeds:
                    ckpt = trained_checkpoint(args.out, lighting, v, s)
                    if ckpt is not None:
                        depths[f"{v} seed {s}"] = network_depth_mm(ckpt, gt)
            for name, depth in depths.items():
                print(f"{lighting} {spec} depth {name}", file=sys.stderr, flush=True)
                r = summarise(fit_pairs(gt, depth, args.steps, args.lr))
                results.setdefault(lighting, {}).setdefault(scene_of(spec), {})[name] = r
    print(table(results))
    if args.json:
        tail = ["--lighting", *args.lighting, "--variants", *args.variants, "--seeds", *map(str, args.seeds),
                "--steps", str(args.steps), "--lr", f"{args.lr:g}"]
        doc = {"what": "the motion minimising the baseline's data term, from no motion and from the truth (issue 14)",
               "command": "python research/scripts/motion_fit.py --out OUT " + " ".join(tail),
               "machine": machine_info(), "wall_s": round(time.time() - t0, 1), "results": results}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
