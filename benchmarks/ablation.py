"""Reproduce the paper's central claim on synthetic endoscopy: appearance flow vs the baseline
and the affine brightness transformers, under changing and under constant brightness.

    python benchmarks/ablation.py --setting cpu --out /tmp/ablation            # the whole table
    python benchmarks/ablation.py --setting cpu --out /tmp/ablation --cached-only \\
        --report docs/RESULTS.md --json benchmarks/results/ablation_cpu.json   # table from the cache
    python benchmarks/ablation.py --setting paper --out runs/ablation-paper    # GPU, paper sizes
    python benchmarks/ablation.py --out /tmp/a2 --scenes colon --train-seeds 0 1 2 --seed 1 \\
        --lighting severe --steps 800                                           # another configuration

The experiment itself (data, training from the presets, evaluation, caching, tables) is
``pipelines.experiment``; the report is rendered by ``pipelines.experiment_report``. This script
holds the budgets (``SETTINGS``) and the command line. ``<out>/settings.json`` pins the budget:
re-using a folder with other settings is refused; an interrupted run resumes on the next
invocation and a finished one is never retrained (``--cached-only`` builds the table from what is
there, listing what is missing).

CPU threads: on a small shared CPU torch's default (one thread per core) spins against the other
processes and ran a training step ~20x slower than a single thread here (see ``--threads``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a plain script from anywhere
    sys.path.insert(0, str(REPO))

from pipelines import experiment as E  # noqa: E402
from recon.errors import ReconError  # noqa: E402

SETTINGS: dict[str, E.Setting] = {
    # Sized on this 2-core CPU (1 thread; see docs/RESULTS.md for the measured wall time).
    "cpu": E.Setting("cpu", 128, 96, 0.25, 4, steps=400, flow_steps=100, epochs=1000, lr=5e-4, lr_step_epochs=1000,
                     train_seeds=[0, 1], test_seeds=[100], train_frames=60, test_frames=30, warmup_steps=1000,
                     compile_losses=True, pose_scale=0.01),
    # The paper's settings (320x256, width 1.0, batch 12, 20 + 20 epochs, lr 1e-4 x 0.1 after 10).
    "paper": E.Setting("paper", 320, 256, 1.0, 12, steps=None, flow_steps=None, epochs=20, lr=1e-4, lr_step_epochs=10,
                       train_seeds=[0, 1, 2, 3], test_seeds=[100, 101], train_frames=200, test_frames=100,
                       checkpoint_every=500, num_workers=4),
    # Test-suite size: seconds end to end.
    "smoke": E.Setting("smoke", 64, 64, 0.125, 2, steps=2, flow_steps=2, epochs=1000, lr=1e-4, lr_step_epochs=1000,
                       train_seeds=[0], test_seeds=[100], train_frames=6, test_frames=6, checkpoint_every=1,
                       warmup_steps=1),
}
# Setting fields the command line changes -> their flag (also how commands in the report are written)
FLAGS = {"scenes": "--scenes", "train_seeds": "--train-seeds", "test_seeds": "--test-seeds", "seed": "--seed",
         "steps": "--steps", "flow_steps": "--flow-steps", "warmup_steps": "--warmup-steps"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="benchmarks/ablation.py",
        description="Train and evaluate the Table 5/6 ablation variants on synthetic sequences under "
                    "severe / endoscope / constant lighting, cache every run, and write the results table.")
    a = p.add_argument
    a("--setting", choices=("cpu", "paper"), default="cpu",
      help="budget: 'cpu' (reduced, the whole table in <= ~90 min on a 2-core CPU) or 'paper' "
           "(320x256, width 1.0, batch 12, 20+20 epochs; for a GPU). Default: cpu")
    a("--smoke", action="store_true", help="tiny budget for tests (64x64, width 0.125, 2 steps, 6 frames per sequence)")
    a("--out", type=Path, default=None,
      help="working folder: generated data, one folder per run, caches (default runs/ablation-SETTING)")
    a("--variants", nargs="+", choices=tuple(E.VARIANTS), default=list(E.VARIANTS),
      help="variants to run (default all six; the baseline is needed for the p-values)")
    a("--lighting", nargs="+", choices=E.LIGHTINGS, default=list(E.LIGHTINGS),
      help="lighting sets (default: severe endoscope constant)")
    a("--scenes", nargs="+", choices=E.SCENES, default=None, help="synthetic scenes (default: abdomen colon)")
    a("--train-seeds", nargs="+", type=int, default=None, metavar="N", help="synth seeds of the training sequences")
    a("--test-seeds", nargs="+", type=int, default=None, metavar="N", help="synth seeds of the held-out sequences")
    a("--seed", type=int, default=None, help="training seed (initialisation, data order, augmentation)")
    a("--steps", type=int, default=None, help="override the depth/pose stage's optimiser steps")
    a("--flow-steps", type=int, default=None, help="override the OFNet stage's steps")
    a("--warmup-steps", type=int, default=None, help="override the shared warm-up's steps (0 = no warm-up)")
    a("--cached-only", action="store_true",
      help="train and evaluate nothing: build the table from the cached runs (lists the missing ones)")
    a("--report", nargs="?", const=str(REPO / "docs" / "RESULTS.md"), default=None, metavar="PATH",
      help="write the Markdown report (default PATH: docs/RESULTS.md); sample images go to --img-dir")
    a("--img-dir", type=Path, default=None, help="folder for the report's sample PNGs (default: img/ next to the report)")
    a("--json", type=Path, default=None, help="write the summary JSON here (default OUT/ablation_SETTING.json)")
    a("--extra-out", nargs="+", type=Path, default=[], metavar="DIR",
      help="with --report: also tabulate the cached runs of these other --out folders (e.g. a longer --steps "
           "budget for some variants) in sections of their own")
    a("--device", default="auto", help="training and inference device: auto, cpu or cuda (default auto)")
    a("--threads", type=int, default=None,
      help="torch CPU threads (default: 1 for cpu/smoke, torch's default for paper); on a small shared CPU one "
           "thread avoids spinning against other processes")
    a("--no-progress", action="store_true", help="no tqdm bars")
    return p


def resolve_setting(args) -> E.Setting:
    """The named budget with the command line's changes; ReconError for unusable values."""
    s = SETTINGS["smoke" if args.smoke else args.setting]
    kw = {k: getattr(args, k) for k in FLAGS if getattr(args, k) is not None}
    for k in ("steps", "flow_steps"):
        if k in kw and kw[k] < 1:
            raise ReconError(f"{FLAGS[k]} {kw[k]}: must be at least 1")
    for k in ("seed", "warmup_steps"):
        if k in kw and kw[k] < 0:
            raise ReconError(f"{FLAGS[k]} {kw[k]}: must be at least 0")
    for k in ("scenes", "train_seeds", "test_seeds"):
        if k in kw:
            kw[k] = list(dict.fromkeys(kw[k]))
            if k != "scenes" and min(kw[k]) < 0:
                raise ReconError(f"{FLAGS[k]} {min(kw[k])}: synth seeds must be at least 0")
    s = dataclasses.replace(s, **kw)
    shared = sorted(set(s.train_seeds) & set(s.test_seeds))
    if shared:
        raise ReconError(f"seed(s) {shared} are both training and held-out seeds; give disjoint --train-seeds "
                         f"and --test-seeds")
    return s


def setting_flags(setting: E.Setting) -> str:
    """The flags that turn the named budget into ``setting`` (empty for the named one itself)."""
    base = SETTINGS.get(setting.name)
    if base is None:  # a folder pinned by another version's budget: no name to start from
        return ""
    out = ""
    for k, flag in FLAGS.items():
        val = getattr(setting, k)
        if val != getattr(base, k):
            out += f" {flag} " + (" ".join(map(str, val)) if isinstance(val, list) else str(val))
    return out


def extra_result(out: Path) -> tuple[dict, dict]:
    """(tables, meta) of another ablation folder, from its settings.json and cached runs only."""
    setting = E.load_settings(out, hint=f" (--extra-out {out})")
    lightings = [lt for lt in E.LIGHTINGS if (out / "runs" / lt).is_dir()]
    variants = [v for v in E.VARIANTS if any((out / "runs" / lt / v).is_dir() for lt in lightings)]
    cmd = (f"python benchmarks/ablation.py --setting {setting.name} --out OUT2{setting_flags(setting)} "
           f"--variants {' '.join(variants)} --lighting {' '.join(lightings)}")
    meta = {"budget": setting.budget(), "variants": variants, "out_name": out.name, "run_command": cmd}
    return E.build_tables(out, lightings, variants, setting), meta


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args, argv if argv is not None else sys.argv[1:])
    except ReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _meta(argv, out: Path, setting: E.Setting, result: dict, variants, lightings, threads, t_start) -> dict:
    """What the report and the summary JSON say about this invocation (commands, machine, times)."""
    cmd_base = "python benchmarks/ablation.py " + ("--smoke" if setting.name == "smoke" else f"--setting {setting.name}")
    sel = setting_flags(setting)
    if variants != list(E.VARIANTS):
        sel += " --variants " + " ".join(variants)
    if sorted(lightings) != sorted(E.LIGHTINGS):
        sel += " --lighting " + " ".join(lightings)
    return {
        "setting": dataclasses.asdict(setting), "budget": setting.budget(), "out_name": out.name,
        "variants": variants, "lightings": lightings, "threads": threads,
        "generated_at": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": E.machine_info(),
        "command": "python benchmarks/ablation.py " + " ".join(shlex.quote(a) for a in argv),
        "run_command": f"{cmd_base} --out OUT{sel}",
        "report_command": f"{cmd_base} --out OUT{sel} --cached-only --report docs/RESULTS.md "
                          f"--json benchmarks/results/ablation_{setting.name}.json",
        **E.cached_times(out, result, lightings, variants), "wall_seconds": time.time() - t_start,
    }


def _main(args, argv: list[str]) -> int:
    from pipelines.experiment_report import closing_notes, write_report
    from recon.io import write_json_atomic

    t_start = time.time()
    setting = resolve_setting(args)
    threads = args.threads if args.threads is not None else (None if setting.name == "paper" else 1)
    import torch

    if threads:
        torch.set_num_threads(threads)
    out = (args.out or (REPO / "runs" / f"ablation-{setting.name}")).resolve()
    if args.cached_only:
        setting = E.load_settings(out, hint="; run without --cached-only first")
    else:
        E.pin_settings(out, setting)
    variants = [v for v in E.VARIANTS if v in args.variants]  # table order; baseline first
    lightings = list(dict.fromkeys(args.lighting))  # the given order: run the claim first
    if not args.cached_only:
        E.run_all(out, setting, lightings, variants, args.device, threads, progress=not args.no_progress)
    result = E.build_tables(out, lightings, variants, setting)
    meta = _meta(argv, out, setting, result, variants, lightings, threads, t_start)
    meta["notes"] = closing_notes(result, setting)
    json_path = args.json or (out / f"ablation_{setting.name}.json")
    write_json_atomic(json_path, E.summary_json(result, meta))
    if args.report:
        report = Path(args.report).resolve()
        extras = [extra_result(Path(e).resolve()) for e in args.extra_out]
        write_report(report, (args.img_dir or report.parent / "img").resolve(), out, result, meta, extras)
        print(f"report: {report}", file=sys.stderr)
    print(json.dumps({"json": str(json_path), "missing": result["missing"], "verdict": result["verdict"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
