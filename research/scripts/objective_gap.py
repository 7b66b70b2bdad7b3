"""Does training's objective prefer the true geometry to the one the networks learned? (issue 14)

    python research/scripts/objective_gap.py --out OUT --lighting severe constant \\
        --variants baseline full oracle_af_no_v --seeds 0 1 2 --json research/results/objective_gap.json

For each trained run of an ablation folder (``research/scripts/ablation.py --out OUT``; read only) and
each GT pair of its training and held-out sequences (``recon synth --intermediates``), the data
term D of training (Phi, alpha 0.85, V = 1, scale 0) at four geometries -- the networks' (DepthNet
+ PoseNet), the truth, and each network swapped for the truth -- and with three targets: the raw
one (the baseline's), the oracle AF's (target - noise-free lighting change) and the target minus
the whole GT change (a check: only the sensor noise is left at the true geometry). Computed by
``research.diagnostics.objective_at_geometries``.

How to read it: D(trained) > D(gt) means training stopped short of the objective's optimum (the
optimiser, the budget or the capacity limits it); D(trained) < D(gt) that the objective rewards a
wrong geometry (the benchmark or the loss limits it). The swapped rows say which network carries
the gap. Evaluation only: GT is read here, never at use time.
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


def score_run(ckpt: Path, pairs: dict[str, list[dict]]) -> dict:
    """split -> calibration -> geometry -> mean D over the split's pairs, plus ``n_pairs`` and
    ``trained_below_gt`` (the share of pairs where the networks' D is below the truth's).
    pairs: split -> the ``research.diagnostics.read_pairs`` of each of its sequences."""
    from recon.checkpoints import load_networks
    from research.diagnostics import objective_at_geometries
    from recon.inference import Predictor

    networks, _ = load_networks(ckpt)
    pred = Predictor(networks, device="cpu", precision="fp32")
    result = {}
    for split, gts in pairs.items():
        parts = [objective_at_geometries(pred, gt) for gt in gts]
        cat = {c: {g: np.concatenate([p[c][g] for p in parts]) for g in parts[0][c]} for c in parts[0]}
        motion = cat.pop("motion")
        result[split] = {c: {g: float(v.mean()) for g, v in geo.items()} for c, geo in cat.items()}
        result[split]["n_pairs"] = int(len(cat["none"]["gt"]))
        result[split]["trained_below_gt"] = {c: float(np.mean(geo["trained"] < geo["gt"])) for c, geo in cat.items()}
        result[split]["motion_median"] = {k: float(np.median(v)) for k, v in motion.items()}
    return result


def table(results: dict, split: str) -> str:
    """Markdown: one row per (lighting, variant), D x 1000 per calibration and geometry (seed means)."""
    from research.diagnostics import CALIBRATIONS, GEOMETRIES

    head = "| lighting | variant | target | " + " | ".join(GEOMETRIES) + " | trained < gt |"
    lines = [head, "|" + "---|" * (len(GEOMETRIES) + 4)]
    for lighting, variants in results.items():
        for variant, seeds in variants.items():
            runs = [r[split] for r in seeds.values()]
            for c in CALIBRATIONS:
                vals = [1000 * np.mean([r[c][g] for r in runs]) for g in GEOMETRIES]
                below = np.mean([r["trained_below_gt"][c] for r in runs])
                lines.append(f"| {lighting} | {variant} | {c} | " + " | ".join(f"{v:.2f}" for v in vals)
                             + f" | {below:.0%} |")
    return "\n".join(lines)


MOTION_COLUMNS = ("rotation_error_deg", "rotation_net_deg", "rotation_gt_deg", "translation_direction_error_deg",
                  "translation_length_ratio")


def motion_table(results: dict, split: str) -> str:
    """Markdown: PoseNet's motion errors (medians over pairs, mean over seeds) per (lighting, variant)."""
    lines = ["| lighting | variant | " + " | ".join(MOTION_COLUMNS) + " |", "|" + "---|" * (len(MOTION_COLUMNS) + 2)]
    for lighting, variants in results.items():
        for variant, seeds in variants.items():
            runs = [r[split]["motion_median"] for r in seeds.values()]
            lines.append(f"| {lighting} | {variant} | " + " | ".join(f"{np.mean([r[k] for r in runs]):.3f}"
                                                                    for k in MOTION_COLUMNS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--out", type=Path, required=True, help="the ablation folder (research/scripts/ablation.py --out)")
    p.add_argument("--lighting", nargs="+", default=["severe", "constant"])
    p.add_argument("--variants", nargs="+", default=["baseline", "full", "oracle_af_no_v"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="training seeds of the runs")
    p.add_argument("--train-sequences", type=int, default=None,
                   help="score only the first N training sequences of each scene (default: all)")
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    args = p.parse_args(argv)
    try:
        return _run(args)
    except ReconError as e:
        print(f"objective_gap: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import dataclasses

    import torch

    from research.experiment import Setting, machine_info, specs_of, trained_checkpoint
    from research.diagnostics import read_pairs

    settings = args.out / "settings.json"
    if not settings.is_file():
        raise ReconError(f"{settings}: not an ablation folder; pass the --out of research/scripts/ablation.py")
    setting = Setting(**json.loads(settings.read_text()))
    torch.set_num_threads(1)
    t0 = time.time()
    results: dict = {}
    for lighting in args.lighting:
        train_seeds = setting.train_seeds[:args.train_sequences]
        specs = specs_of(dataclasses.replace(setting, train_seeds=train_seeds), lighting)
        folders = {"train": specs.train, "held_out": specs.test}
        pairs = None  # read once per lighting set, on the first trained run: every run scores the same pairs
        for variant in args.variants:
            for seed in args.seeds:
                ckpt = trained_checkpoint(args.out, lighting, variant, seed)
                if ckpt is None:
                    print(f"skip {lighting}/{variant}/seed{seed}: not trained yet", file=sys.stderr)
                    continue
                print(f"{lighting}/{variant}/seed{seed}", file=sys.stderr, flush=True)
                if pairs is None:
                    pairs = {k: [read_pairs(args.out / "data" / s) for s in v] for k, v in folders.items()}
                results.setdefault(lighting, {}).setdefault(variant, {})[str(seed)] = score_run(ckpt, pairs)
    if not results:
        raise ReconError(f"{args.out}: no trained run of the selection; train them with research/scripts/ablation.py")
    for split in ("train", "held_out"):
        print(f"\nD x 1000, {split} pairs (mean over seeds):\n" + table(results, split))
        print(f"\nPoseNet's motion, {split} pairs (medians over pairs, mean over seeds):\n" + motion_table(results, split))
    if args.json:
        doc = {"what": "training's data term at the networks' and at the GT geometry (issue 14)",
               "command": "python research/scripts/objective_gap.py --out OUT " + " ".join(_argv_tail(args)),
               "machine": machine_info(), "wall_s": round(time.time() - t0, 1), "results": results}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1))
    return 0


def _argv_tail(args) -> list[str]:
    tail = ["--lighting", *args.lighting, "--variants", *args.variants, "--seeds", *map(str, args.seeds)]
    if args.train_sequences is not None:
        tail += ["--train-sequences", str(args.train_sequences)]
    return tail


if __name__ == "__main__":
    sys.exit(main())
