"""Does the ablation's baseline keep improving with steps? A learning curve of one (lighting, seed).

    python research/scripts/convergence.py --lighting severe --seed 0 --steps 3000 --every 250 \\
        --out runs/conv-cpu --json research/results/convergence_cpu.json
    python research/scripts/convergence.py ... --train-seeds 0 1 2 3 --out runs/conv-4seq   # more data
    python research/scripts/convergence.py ... --lr-step-steps 1100 --out runs/conv-cpu    # lr x0.1 in the run

The run is the experiment's (``research.experiment``; the ``cpu`` setting of
``research/scripts/ablation.py`` with this command line's changes): the (lighting, seed) DepthNet +
PoseNet warm-up, then the baseline variant started from it, both trained by
``pipelines.train.train`` in chunks of ``--every`` total steps (``stop_after``: resumed exactly).
After each chunk the checkpoint is scored with the experiment's evaluation
(``research.experiment.evaluate_run``: per-frame median scaling, GT capped at 150 mm) on the
held-out sequences and on the first training sequence of every scene (to see overfitting), and
the mean training loss over the chunk is read from the run's ``metrics.jsonl``. ``--steps`` counts
the warm-up's steps too (total = warm-up + baseline run).

Cached and resumable: ``OUT/settings.json`` pins the setting (the experiment's layout, so the
warm-up under ``OUT/runs/<lighting>/_warmup`` is the one the ablation would train), the curve
lives in ``OUT/convergence/<lighting>/seed<k>[-lrstep<N>]/curve.json`` and the run in ``.../train``
(curves of one setting share its data and warm-up: give them one ``--out``); an
interrupted invocation continues where it stopped, finished points are never recomputed.
Threads: 1 (``--threads``) on the small shared CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # run as a plain script from anywhere
    sys.path.insert(0, str(REPO))

from research.settings import SETTINGS  # noqa: E402
from research import experiment as E  # noqa: E402
from recon.errors import ReconError  # noqa: E402

VARIANT = "baseline"
# Setting fields the command line changes -> their flag
FLAGS = {"lr": "--lr", "train_seeds": "--train-seeds", "test_seeds": "--test-seeds", "train_frames": "--train-frames",
         "test_frames": "--test-frames", "scenes": "--scenes", "warmup_steps": "--warmup-steps",
         "batch_size": "--batch"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="research/scripts/convergence.py",
                                description="Learning curve of the ablation's baseline (warm-up + baseline run) for "
                                            "one lighting and training seed: held-out and training-frame Abs Rel and "
                                            "the training loss after every chunk of steps.")
    a = p.add_argument
    a("--setting", choices=("cpu",), default="cpu", help="the ablation budget to start from (default cpu)")
    a("--smoke", action="store_true", help="the ablation's tiny test budget (64x64, seconds)")
    a("--lighting", choices=E.LIGHTINGS + E.EXTRA_LIGHTINGS, default="severe", help="lighting set (default severe)")
    a("--seed", type=int, default=0, help="training seed: initialisation, data order, augmentation (default 0)")
    a("--steps", type=int, required=True, help="total steps, the warm-up's included")
    a("--every", type=int, default=250, help="evaluate every this many total steps (default 250)")
    a("--lr", type=float, default=None, help="learning rate of the warm-up and the run (cpu: 5e-4)")
    a("--lr-step-steps", type=int, default=None, metavar="N",
      help="the baseline run's lr x0.1 every ~N of its steps (rounded to whole epochs; the warm-up keeps the "
           "setting's schedule). Default: the setting's (constant in cpu)")
    a("--train-seeds", nargs="+", type=int, default=None, metavar="N", help="synth seeds of the training sequences")
    a("--test-seeds", nargs="+", type=int, default=None, metavar="N", help="synth seeds of the held-out sequences")
    a("--train-frames", type=int, default=None, help="frames per training sequence (cpu: 60)")
    a("--test-frames", type=int, default=None, help="frames per held-out sequence (cpu: 30)")
    a("--scenes", nargs="+", choices=E.SCENES, default=None, help="synthetic scenes (default abdomen colon)")
    a("--warmup-steps", type=int, default=None, help="the warm-up's steps (cpu: 1000; 0 = none)")
    a("--batch", dest="batch_size", type=int, default=None, help="batch size (cpu: 4)")
    a("--out", type=Path, required=True, help="working folder (data, runs, the cached curve); one per setting")
    a("--json", type=Path, default=None, help="write the curve JSON here (default OUT/convergence.json)")
    a("--device", default="cpu", help="device (default cpu)")
    a("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    a("--progress", action="store_true", help="tqdm bars while training")
    return p


def resolve_setting(args) -> E.Setting:
    """The named budget with the command line's changes; ReconError for unusable values."""
    base = SETTINGS["smoke" if args.smoke else args.setting]
    kw = {k: getattr(args, k) for k in FLAGS if getattr(args, k) is not None}
    for k in ("train_seeds", "test_seeds", "scenes"):
        if k in kw:
            kw[k] = list(dict.fromkeys(kw[k]))
    for k, least in (("train_frames", 3), ("test_frames", 3), ("batch_size", 1), ("warmup_steps", 0)):
        if k in kw and kw[k] < least:
            raise ReconError(f"{FLAGS[k]} {kw[k]}: must be at least {least}")
    if "lr" in kw and not kw["lr"] > 0:
        raise ReconError(f"--lr {kw['lr']}: must be positive")
    s = dataclasses.replace(base, **kw)
    if args.every < 1:
        raise ReconError(f"--every {args.every}: must be at least 1")
    if args.steps <= s.warmup_steps:
        raise ReconError(f"--steps {args.steps}: must exceed the warm-up's {s.warmup_steps} steps (it counts them)")
    if args.lr_step_steps is not None and args.lr_step_steps < 1:
        raise ReconError(f"--lr-step-steps {args.lr_step_steps}: must be at least 1")
    shared = sorted(set(s.train_seeds) & set(s.test_seeds))
    if shared:
        raise ReconError(f"synth seed(s) {shared} are in both --train-seeds and --test-seeds; give disjoint ones")
    return dataclasses.replace(s, steps=args.steps - s.warmup_steps, seeds=[args.seed])


def grid(total: int, warmup: int, every: int) -> list[int]:
    """Total steps at which the curve is evaluated: every ``every``, the warm-up's end and the end."""
    return sorted({*range(every, total + 1, every), *([warmup] if warmup else []), total})


def _checkpoint_at(tdir: Path) -> tuple[int, Path | None]:
    """(global step, checkpoint) of a train folder: final.ckpt if written, else latest.ckpt (0, None: nothing)."""
    from recon.checkpoints import safe_load

    for name in ("final.ckpt", "latest.ckpt"):
        if (tdir / name).is_file():
            return int(safe_load(tdir / name)["train_state"]["global_step"]), tdir / name
    return 0, None


def chunk_loss(tdir: Path, after: int, upto: int) -> dict:
    """Mean of the logged losses (``metrics.jsonl``, every 10 steps) with step in (after, upto], and the last lr."""
    rows = [json.loads(line) for line in (tdir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "loss" in r and after < r["step"] <= upto]
    if not rows:
        return {"loss": None, "terms": {}, "lr": None, "n_records": 0}
    terms = {k: sum(r["terms"][k] for r in rows) / len(rows) for k in rows[0]["terms"]}
    return {"loss": sum(r["loss"] for r in rows) / len(rows), "terms": terms, "lr": rows[-1]["lr"], "n_records": len(rows)}


def score(ev: dict) -> dict:
    """The curve's numbers of an ``evaluate_run`` result."""
    d = ev["depth"]
    seqs = sorted({r["sequence"] for r in ev["per_frame"]})
    per_seq = {s: float(np.mean([r["abs_rel"] for r in ev["per_frame"] if r["sequence"] == s])) for s in seqs}
    return {"abs_rel": d["abs_rel"]["mean"], "abs_rel_ci95": d["abs_rel"]["ci95"], "rmse": d["rmse"]["mean"],
            "a1": d["a1"]["mean"], "ate_snippet": ev["pose"]["ate_snippet"]["mean"], "n_frames": ev["n_frames"],
            "abs_rel_per_sequence": per_seq}


def constant_depth_per_sequence(specs: list[str], data: Path, setting: E.Setting) -> dict[str, float]:
    """Mean Abs Rel of a constant depth map (median-scaled per frame, the experiment's protocol) per sequence."""
    from recon.data import open_sequence
    from recon.evaluation import DepthEvaluator, DepthProtocol

    out = {}
    for spec in specs:
        ev, seq = DepthEvaluator(DepthProtocol(max_depth=E.MAX_DEPTH_MM), label=spec), open_sequence(spec, data)
        for i in range(len(seq)):
            gt = seq.frame(i, size=(setting.width, setting.height)).depth
            ev.add(i, np.ones_like(gt), gt)
        out[spec] = float(np.mean([r.metrics["abs_rel"] for r in ev.rows]))
    return out


def train_eval_specs(specs: E.Specs, setting: E.Setting) -> list[str]:
    """The first training sequence of every scene (its frames were trained on)."""
    first = setting.train_seeds[0]
    return [s for s in specs.train if s.endswith(f"-s{first}")]


def run_cfg(out: Path, lighting: str, seed: int, setting: E.Setting, specs: E.Specs, device: str, threads: int,
            lr_step_steps: int | None, warm: Path | None):
    """The baseline run's config (``run_config``), its StepLR period replaced where asked -> (cfg, epochs or None)."""
    from pipelines.train import build_train_dataset
    from pipelines.train_config import resolve

    init = E.Init(warm, ("depth", "pose")) if warm is not None else None
    cfg = E.run_config(out, VARIANT, seed, setting, specs, device, threads, init)
    if lr_step_steps is None:
        return cfg, None
    per_epoch = max(1, len(build_train_dataset(cfg)) // setting.batch_size)
    epochs = max(1, round(lr_step_steps / per_epoch))
    return resolve(dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr_step_epochs=epochs))), epochs


def _warmup_point(folder: Path, seed: int, step: int) -> dict | None:
    """The warm-up point at ``step`` from another curve of this (lighting, seed): the warm-up is shared."""
    for path in sorted([*folder.glob(f"seed{seed}/curve.json"), *folder.glob(f"seed{seed}-*/curve.json")]):
        for p in json.loads(path.read_text())["points"]:
            if p["step"] == step and p["phase"] == "warmup":
                return {**p, "copied_from": path.parent.name}
    return None


def learning_curve(out: Path, lighting: str, seed: int, setting: E.Setting, total: int, every: int,
                   lr_step_steps: int | None, device: str, threads: int, progress: bool, log=print) -> dict:
    """Train (resuming) and evaluate the curve's missing points; returns the cached curve record."""
    from recon.io import write_json_atomic

    E.pin_settings(out, setting)
    specs = E.ensure_data(setting, lighting, out / "data")
    data, warmup = out / "data", setting.warmup_steps
    # one curve per (lighting, seed, run schedule); curves of one setting share its data and warm-up
    rd = out / "convergence" / lighting / (f"seed{seed}" + (f"-lrstep{lr_step_steps}" if lr_step_steps else ""))
    rd.mkdir(parents=True, exist_ok=True)
    path = rd / "curve.json"
    options = {"lighting": lighting, "seed": seed, "lr_step_steps": lr_step_steps}
    curve = E._read_json(path, {**options, "points": []})
    diff = [k for k in options if curve.get(k) != options[k]]
    if diff:
        raise ReconError(f"{path}: this folder's curve has other {', '.join(diff)}; use another --out")
    done = {p["step"] for p in curve["points"]}
    wdir, tdir = E.warmup_dir(out, lighting, seed) / "train", rd / "train"
    for t in grid(total, warmup, every):
        if t in done:
            continue
        t0 = time.time()
        if t < warmup and (wdir / "final.ckpt").is_file():  # a finished warm-up: its earlier checkpoints are gone
            shared = _warmup_point(rd.parent, seed, t)
            if shared is None:
                log(f"step {t:5d} (warmup): skipped, the warm-up finished before this curve and no curve here has it")
            else:
                curve["points"].append(shared)
                curve["points"].sort(key=lambda p: p["step"])
                done.add(t)
                write_json_atomic(path, curve)
            continue
        if t <= warmup:
            at, weights = _checkpoint_at(wdir)
            if at != t:
                weights = E.ensure_warmup(out, lighting, seed, setting, specs, device, threads, progress, stop_after=t)
            phase, loss = "warmup", chunk_loss(wdir, max(s for s in [0, *done] if s < t), t)
            lr_epochs = None
        else:
            warm = E.ensure_warmup(out, lighting, seed, setting, specs, device, threads, progress)
            cfg, lr_epochs = run_cfg(out, lighting, seed, setting, specs, device, threads, lr_step_steps, warm)
            at, weights = _checkpoint_at(tdir)
            if at != t - warmup or (t == total and weights.name != "final.ckpt"):
                info = E.train_run(cfg, rd, progress, stop_after=None if t == total else t - warmup)
                weights = tdir / ("latest.ckpt" if info["stopped_early"] else "final.ckpt")
            prev = max(s for s in [warmup, *done] if s < t)
            phase, loss = "run", chunk_loss(tdir, prev - warmup, t - warmup)
        train_seconds = time.time() - t0
        t1 = time.time()
        held = score(E.evaluate_run(weights, specs.test, data, setting, device))
        seen = score(E.evaluate_run(weights, train_eval_specs(specs, setting), data, setting, device))
        point = {"step": t, "phase": phase, "checkpoint": str(weights.relative_to(out)), "held_out": held,
                 "train_frames": seen, **loss, "chunk_train_seconds": train_seconds,
                 "eval_seconds": time.time() - t1}
        curve["points"].append(point)
        curve["points"].sort(key=lambda p: p["step"])
        curve["run_lr_step_epochs"] = lr_epochs if lr_epochs is not None else curve.get("run_lr_step_epochs")
        done.add(t)
        write_json_atomic(path, curve)
        log(f"step {t:5d} ({phase}): held-out Abs Rel {held['abs_rel']:.4f}, training frames {seen['abs_rel']:.4f}, "
            f"loss {loss['loss'] if loss['loss'] is not None else float('nan'):.4f}, lr {loss['lr']}, "
            f"{train_seconds:.0f} s train + {point['eval_seconds']:.0f} s eval")
    curve["points"] = [p for p in curve["points"] if p["step"] <= total]
    curve["reference"] = E.constant_depth_reference(out, lighting, setting)
    curve["train_eval_sequences"], curve["test_sequences"] = train_eval_specs(specs, setting), specs.test
    curve["constant_depth_per_sequence"] = constant_depth_per_sequence(
        specs.test + train_eval_specs(specs, setting), data, setting)
    return curve


def _main(args, argv: list[str]) -> int:
    import torch

    from recon.io import write_json_atomic

    t_start = time.time()
    setting = resolve_setting(args)
    torch.set_num_threads(args.threads)
    out = args.out.resolve()
    curve = learning_curve(out, args.lighting, args.seed, setting, args.steps, args.every, args.lr_step_steps,
                           args.device, args.threads, args.progress, log=lambda m: print(m, file=sys.stderr, flush=True))
    ref = (curve.get("reference") or {}).get("depth", {}).get("abs_rel", {}).get("mean")
    record = {"command": "python research/scripts/convergence.py " + " ".join(shlex.quote(a) for a in argv),
              "machine": E.machine_info(), "setting": dataclasses.asdict(setting), "budget": setting.budget(),
              "total_steps": args.steps, "every": args.every, "lr_step_steps": args.lr_step_steps,
              "run_lr_step_epochs": curve.get("run_lr_step_epochs"), "variant": VARIANT,
              "lighting": args.lighting, "seed": args.seed, "constant_depth_abs_rel": ref,
              "constant_depth_per_sequence": curve["constant_depth_per_sequence"],
              "train_eval_sequences": curve["train_eval_sequences"], "test_sequences": curve["test_sequences"],
              "points": curve["points"], "generated_at": time.strftime("%Y-%m-%d %H:%M:%S"),
              "wall_seconds": time.time() - t_start}
    json_path = args.json or out / "convergence.json"
    write_json_atomic(json_path, record)
    print(json.dumps({"json": str(json_path), "constant_depth_abs_rel": ref,
                      "held_out_abs_rel": {p["step"]: round(p["held_out"]["abs_rel"], 4) for p in curve["points"]}},
                     indent=1))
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
