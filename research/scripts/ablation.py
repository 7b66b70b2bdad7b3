"""Reproduce the paper's central claim on synthetic endoscopy: appearance flow vs the baseline,
the affine brightness transformers and the oracle bound, under changing and constant brightness.

    python research/scripts/ablation.py --setting cpu --out OUT --jobs 2             # the whole table
    python research/scripts/ablation.py --setting cpu --out OUT --lighting severe constant \\
        --variants baseline full oracle_af --seeds 0 1 2 --jobs 2             # a subset
    python research/scripts/ablation.py --setting cpu --out OUT --cached-only --report research/results/RESULTS.md \\
        --json research/results/ablation_cpu.json --export research/results/ablation_cpu
    python research/scripts/ablation.py --setting paper --out runs/ablation-paper    # GPU, paper sizes

The experiment is ``research.experiment`` (layout, caching, time estimate in its docstring); the
report is ``research.report``; the budgets are ``research.settings.SETTINGS``; this script holds the
command line. ``<out>/settings.json`` pins the budget (other settings in one folder are refused;
``--seeds`` may grow over sittings); interrupted runs resume, finished ones are never retrained.
``--export DIR`` copies the small per-run results into DIR (commit it; ``--out DIR --cached-only``
tabulates it again). Threads: 1 per process on a small shared CPU (torch's default spun ~20x
slower here); for parallel runs use ``--jobs``, never two invocations on one folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # run as a plain script from anywhere
    sys.path.insert(0, str(REPO))

from research import experiment as E  # noqa: E402
from recon.errors import ReconError  # noqa: E402

from research.settings import SETTINGS  # noqa: E402  (the experiment's presets)

# Setting fields the command line changes -> their flag (also how commands in the report are written)
FLAGS = {"scenes": "--scenes", "train_seeds": "--train-seeds", "test_seeds": "--test-seeds",
         "train_frames": "--train-frames", "steps": "--steps",
         "warmup_steps": "--warmup-steps", "flow_max_steps": "--flow-max-steps",
         "flow_target_ratio": "--flow-target", "pose_rotation_scale": "--pose-rotation-scale"}


PATH_FLAGS = ("--report", "--json", "--export", "--img-dir")  # paths shown as _repo_path shows them


def _out_as_placeholder(argv: list[str]) -> list[str]:
    """The invocation with the working folder's path as OUT and the other paths as ``_repo_path``
    shows them (no machine paths in the results)."""
    out = list(argv)
    for i, a in enumerate(out):
        if a == "--out" and i + 1 < len(out):
            out[i + 1] = "OUT"
        elif a.startswith("--out="):
            out[i] = "--out=OUT"
        elif a in PATH_FLAGS and i + 1 < len(out) and not out[i + 1].startswith("--"):
            out[i + 1] = _repo_path(out[i + 1], out[i + 1])
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="research/scripts/ablation.py",
        description="Train (per seed) and evaluate the Table 5/6 ablation variants and the oracle-AF bound on "
                    "synthetic sequences under severe / endoscope / constant lighting, cache every run, and write "
                    "the results table.")
    a = p.add_argument
    a("--setting", choices=("cpu", "paper"), default="cpu",
      help="budget: 'cpu' (reduced; the whole table ~1.8 h with --jobs 2 on a 2-core CPU) or 'paper' "
           "(320x256, width 1.0, batch 12, 20+20 epochs; for a GPU). Default: cpu")
    a("--smoke", action="store_true", help="tiny budget for tests (64x64, width 0.125, 2 steps, 6 frames a sequence)")
    a("--out", type=Path, default=None,
      help="working folder: generated data, one folder per run, caches (default runs/ablation-SETTING)")
    a("--variants", nargs="+", choices=tuple(E.VARIANTS), default=list(E.VARIANTS),
      help="variants to run (default all; the baseline is needed for the p-values)")
    a("--lighting", nargs="+", choices=E.LIGHTINGS + E.EXTRA_LIGHTINGS, default=list(E.LIGHTINGS),
      help="lighting sets (default: severe endoscope constant; wet on request)")
    a("--seeds", nargs="+", type=int, default=None, metavar="K",
      help="training seeds to run / tabulate (default: the setting's, cpu: 0 1 2)")
    a("--scenes", nargs="+", choices=E.SCENES, default=None, help="synthetic scenes (default: abdomen colon)")
    a("--train-seeds", nargs="+", type=int, default=None, metavar="N", help="synth seeds of the training sequences")
    a("--test-seeds", nargs="+", type=int, default=None, metavar="N", help="synth seeds of the held-out sequences")
    a("--train-frames", type=int, default=None, metavar="N",
      help="frames per training sequence (cpu default 60; research/scripts/convergence.py: the baseline keeps "
           "improving with 4 train seeds x 100 frames)")
    a("--steps", type=int, default=None, help="override a variant's depth/pose stage steps")
    a("--warmup-steps", type=int, default=None, help="override the warm-up's steps (0 = no warm-up)")
    a("--flow-max-steps", type=int, default=None, help="override the shared OFNet's step cap")
    a("--flow-target", dest="flow_target_ratio", type=float, default=None, metavar="R",
      help="stop the shared OFNet at EPE <= R x zero flow's (0 = train to the cap; default 0.5)")
    a("--pose-rotation-scale", type=float, default=None, metavar="S",
      help="PoseNet's axis-angle output multiplier alone (default: the setting's PoseNet scale, cpu 0.01, as the "
           "references); a departure, for whether PoseNet's missing rotation is its output scale")
    a("--jobs", type=int, default=1, help="worker processes (each --threads torch threads); default 1")
    a("--cached-only", action="store_true",
      help="train and evaluate nothing: build the table from the cached runs (lists the missing ones)")
    a("--report", nargs="?", const=str(REPO / "research" / "results" / "RESULTS.md"), default=None, metavar="PATH",
      help="write the Markdown report (default PATH: research/results/RESULTS.md); sample images go to --img-dir")
    a("--img-dir", type=Path, default=None, help="folder for the report's sample PNGs (default: img/<report name>/ next to the report, e.g. research/results/img/RESULTS/)")
    a("--json", type=Path, default=None, help="write the summary JSON here (default OUT/ablation_SETTING.json)")
    a("--export", type=Path, default=None, metavar="DIR",
      help="copy the per-run results (eval.json, state.json, settings.json; ~40 kB a run) into DIR for committing")
    a("--device", default="auto", help="training and inference device: auto, cpu or cuda (default auto)")
    a("--threads", type=int, default=None,
      help="torch CPU threads per process (default: 1 for cpu/smoke, torch's default for paper)")
    a("--no-progress", action="store_true", help="no tqdm bars")
    return p


def resolve_setting(args) -> E.Setting:
    """The named budget with the command line's changes; ReconError for unusable values."""
    s = SETTINGS["smoke" if args.smoke else args.setting]
    kw = {k: getattr(args, k) for k in FLAGS if getattr(args, k) is not None}
    for k, least in (("pose_rotation_scale", 1e-9), ("steps", 1), ("flow_max_steps", 1), ("warmup_steps", 0), ("flow_target_ratio", 0),
                     ("train_frames", 3)):
        if k in kw and kw[k] < least:
            raise ReconError(f"{FLAGS[k]} {kw[k]}: must be at least {least}")
    if kw.get("flow_target_ratio") == 0:
        kw["flow_target_ratio"] = None
    for k in ("scenes", "train_seeds", "test_seeds"):
        if k in kw:
            kw[k] = list(dict.fromkeys(kw[k]))
            if k != "scenes" and min(kw[k]) < 0:
                raise ReconError(f"{FLAGS[k]} {min(kw[k])}: synth seeds must be at least 0")
    s = dataclasses.replace(s, **kw)
    for x, y in (("train_seeds", "test_seeds"), ("train_seeds", "flow_check_seeds"), ("test_seeds", "flow_check_seeds")):
        shared = sorted(set(getattr(s, x)) & set(getattr(s, y)))
        if shared:
            raise ReconError(f"synth seed(s) {shared} are in both {x} and {y}; give disjoint --train-seeds and "
                             f"--test-seeds (the flow-check sequences use {s.flow_check_seeds})")
    return s


def setting_flags(setting: E.Setting, seeds: list[int] | None = None) -> str:
    """The flags that turn the named budget into ``setting`` and select ``seeds`` (empty for the named one)."""
    base = SETTINGS.get(setting.name)
    if base is None:  # a folder pinned by another version's budget: no name to start from
        return ""
    out = ""
    for k, flag in FLAGS.items():
        val = getattr(setting, k)
        if val != getattr(base, k):
            out += f" {flag} " + (" ".join(map(str, val)) if isinstance(val, list) else str(val or 0))
    if seeds is not None and seeds != setting.seeds:
        out += " --seeds " + " ".join(map(str, seeds))
    return out


def _repo_path(path, default: str) -> str:
    """A path for a printed command: relative to the repository (or to the working directory) when
    inside it, else its name alone -- never a machine path. (Run from a git worktree the repository
    is the worktree, so the main checkout's paths are outside it.)"""
    if not path:
        return default
    p = Path(path).resolve()
    for root in (REPO, Path.cwd().resolve()):
        if p.is_relative_to(root):
            return str(p.relative_to(root))
    return p.name


def _meta(argv, out: Path, setting: E.Setting, result: dict, variants, lightings, seeds, threads, t_start,
          args=None) -> dict:
    """What the report and the summary JSON say about this invocation (commands, machine, times);
    the report command names this invocation's --report / --json / --export paths where given."""
    cmd_base = "python research/scripts/ablation.py " + ("--smoke" if setting.name == "smoke" else f"--setting {setting.name}")
    sel = setting_flags(setting, seeds)
    if variants != list(E.VARIANTS):
        sel += " --variants " + " ".join(variants)
    if sorted(lightings) != sorted(E.LIGHTINGS):
        sel += " --lighting " + " ".join(lightings)
    return {
        "setting": dataclasses.asdict(setting), "budget": setting.budget(), "out_name": out.name,
        "variants": variants, "lightings": lightings, "seeds": seeds, "threads": threads,
        "generated_at": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": E.machine_info(),
        "trained_on": E.trained_on(result),
        "command": "python research/scripts/ablation.py " + " ".join(shlex.quote(a) for a in _out_as_placeholder(argv)),
        "run_command": f"{cmd_base} --out OUT{sel} --jobs 2",
        "report_command": f"{cmd_base} --out OUT{sel} --cached-only "
                          f"--report {_repo_path(getattr(args, 'report', None), 'research/results/RESULTS.md')} "
                          f"--json {_repo_path(getattr(args, 'json', None), f'benchmarks/results/ablation_{setting.name}.json')} "
                          f"--export {_repo_path(getattr(args, 'export', None), f'benchmarks/results/ablation_{setting.name}')}",
        **E.cached_times(out, result), "wall_seconds": time.time() - t_start,
    }


def _main(args, argv: list[str]) -> int:
    from research.report import closing_notes, write_report
    from recon.io import write_json_atomic

    t_start = time.time()
    setting = resolve_setting(args)
    threads = args.threads if args.threads is not None else (None if setting.name == "paper" else 1)
    if args.jobs < 1:
        raise ReconError(f"--jobs {args.jobs}: must be at least 1")
    import torch

    if threads:
        torch.set_num_threads(threads)
    out = (args.out or (REPO / "runs" / f"ablation-{setting.name}")).resolve()
    if args.cached_only:
        setting = E.load_settings(out, hint="; run without --cached-only first")
    else:
        E.pin_settings(out, setting)
    seeds = list(dict.fromkeys(args.seeds if args.seeds is not None else setting.seeds))
    if min(seeds) < 0:
        raise ReconError(f"--seeds {min(seeds)}: training seeds must be at least 0")
    variants = [v for v in E.VARIANTS if v in args.variants]  # table order; baseline first
    lightings = list(dict.fromkeys(args.lighting))  # the given order: run the claim first
    if not args.cached_only:
        E.run_all(out, setting, lightings, variants, seeds, args.device, threads, progress=not args.no_progress,
                  jobs=args.jobs)
    result = E.build_tables(out, lightings, variants, seeds, setting)
    meta = _meta(argv, out, setting, result, variants, lightings, seeds, threads, t_start, args)
    meta["notes"] = closing_notes(result, setting)
    json_path = args.json or (out / f"ablation_{setting.name}.json")
    write_json_atomic(json_path, E.summary_json(result, meta))
    if args.export:
        print(f"exported {len(E.export_results(out, args.export.resolve()))} files to {args.export}", file=sys.stderr)
    if args.report:
        report = Path(args.report).resolve()
        write_report(report, args.img_dir.resolve() if args.img_dir else None, out, result, meta)
        print(f"report: {report}", file=sys.stderr)
    print(json.dumps({"json": str(json_path), "missing": result["missing"], "verdict": result["verdict"]}, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args, argv if argv is not None else sys.argv[1:])
    except ReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
