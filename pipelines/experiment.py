"""The ablation experiment as a library: appearance flow vs the baseline and the affine brightness
transformers on synthetic endoscopy (``benchmarks/ablation.py`` is its settings + CLI).

Per lighting set (``severe``, ``endoscope``: the claim; ``constant``: the control) it

1. generates training and held-out sequences (``recon.synth``; ``Setting.scenes`` x seeds),
2. trains every variant on the same budget through ``pipelines.train.train`` -- the path of
   ``recon train`` -- from its preset ``configs/<variant>.yaml``, put on the budget with
   ``dataclasses.replace`` (``variant_config``: only data, sizes, device and step budget change),
3. evaluates depth (``recon.evaluation.DepthEvaluator``: Table 2 metrics, per-frame median scaling,
   GT capped at 150 mm) and pose (``recon.evaluation.pose_metrics``: the reference's snippet ATE,
   ``ate_snippet``, mm) on the held-out frames with ``recon.inference.Predictor``, and
4. compares every variant with the baseline on the same frames (``recon.stats.paired_tests``).

Cache layout under ``out``: ``settings.json`` (the pinned ``Setting``), ``data/synthetic/<name>``,
``runs/<lighting>/_warmup/train`` (shared warm-up), ``runs/<lighting>/<variant>/`` with ``train/``
(``config.yaml``, ``latest.ckpt``, ``final.ckpt``), ``state.json``, ``eval.json`` and
``sample.png``, and ``reference/<lighting>.json`` (the constant-depth floor). A run with an
``eval.json`` is never retrained or re-evaluated; an interrupted training is resumed; the tables
are always rebuilt from the ``eval.json`` files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

from recon.errors import ReconError
from recon.evaluation import SNIPPET_TRACK_LENGTH

REPO = Path(__file__).resolve().parents[1]

# variant -> (preset in configs/, paper table row, label)
VARIANTS: dict[str, tuple[str, str, str]] = {
    "baseline": ("baseline", "T5 ID 1", "Baseline (DepthNet + PoseNet)"),
    "am_only": ("am_only", "T5 ID 2", "AM only"),
    "am_cm": ("am_cm", "T5 ID 3", "AM + CM"),
    "full": ("full", "T5 ID 6", "AM + CM + L_rs + L_ax (full)"),
    "d3vo_affine": ("d3vo_affine", "T6 ID 2", "D3VO-style affine A(Y)"),
    "endosfm_affine": ("endosfm_affine", "T6 ID 3", "Endo-SfM-style affine A(O)"),
}
LIGHTINGS = ("severe", "endoscope", "constant")
SCENES = ("abdomen", "colon")
MAX_DEPTH_MM = 150.0
SNIPPET = SNIPPET_TRACK_LENGTH  # positions per pose window (the reference's track_length)
CLAIM_REDUCTION = 0.15  # full's Abs Rel at least 15% below the baseline's under ``severe``
ALPHA = 0.05


@dataclass
class Setting:
    """The shared budget of every run (what ``settings.json`` pins)."""

    name: str
    width: int  # network input and generated image width (px, multiple of 32)
    height: int  # (px, multiple of 32)
    net_width: float  # channel multiplier of every network (1.0 = the paper)
    batch_size: int
    steps: int | None  # optimiser steps of the depth/pose stage (None = ``epochs``)
    flow_steps: int | None  # steps of the OFNet stage (stage 1) where a variant has one
    epochs: int  # epochs per stage (caps the steps)
    lr: float
    lr_step_epochs: int  # lr x 0.1 every this many epochs
    train_seeds: list[int]  # synth seeds of the training sequences (each scene)
    test_seeds: list[int]  # held-out seeds (each scene; disjoint from train_seeds)
    train_frames: int  # frames per training sequence
    test_frames: int  # frames per held-out sequence
    seed: int = 0  # training seed (init, data order, augmentation)
    checkpoint_every: int = 50  # latest.ckpt every this many steps (resumable)
    num_workers: int = 0  # DataLoader workers (0 on the 2-core CPU)
    # Steps of a shared warm-up per lighting set: the baseline preset trains DepthNet + PoseNet
    # once, and every variant (the baseline too) starts its DepthNet + PoseNet from it (0 = none).
    # The CPU stand-in for the paper's ImageNet start: from scratch, a few hundred CPU steps leave
    # OFNet without flow, and AFNet then hides the motion instead of calibrating brightness.
    warmup_steps: int = 0
    compile_losses: bool = False  # device.compile_losses (same values, ~1.5x faster CPU steps)
    # PoseNet output scale (nets.pose_scale; the paper's 0.001 = None). From scratch with 0.001 the
    # translation outputs need to be large for the synthetic ~2 mm/frame motion, and training
    # shrinks the depth instead until the disparity sigmoid saturates (measured: a dead DepthNet
    # under constant lighting, disparity 1.0 everywhere); 0.01 (Monodepth2's) keeps both O(1).
    pose_scale: float | None = None
    scenes: list[str] = field(default_factory=lambda: list(SCENES))  # synthetic scenes (train and held-out)

    def budget(self) -> str:
        steps = f"{self.steps} steps" if self.steps else f"{self.epochs} epochs"
        flow = f"{self.flow_steps} steps" if self.flow_steps else f"{self.epochs} epochs"
        warm = (f"; every variant starts from a shared {self.warmup_steps}-step baseline warm-up of DepthNet + PoseNet"
                if self.warmup_steps else "")
        scale = f", PoseNet output scale {self.pose_scale:g}" if self.pose_scale is not None else ""
        return (f"{self.width}x{self.height}, network width {self.net_width}{scale}, batch {self.batch_size}, "
                f"lr {self.lr:g}, depth/pose stage {steps}, OFNet stage (stage 1, where used) {flow}, "
                f"seed {self.seed}{warm}")


# --------------------------------------------------------------------------- settings.json
def load_settings(out: Path, hint: str = "") -> Setting:
    """The ``Setting`` pinned in ``out/settings.json`` (fields added since it was written take
    their defaults); ReconError where the folder holds no ablation (``hint``: the fix, appended)."""
    path = out / "settings.json"
    if not path.is_file():
        raise ReconError(f"{out}: no ablation runs here (settings.json missing){hint}")
    data = json.loads(path.read_text())
    known = {f.name for f in dataclasses.fields(Setting)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ReconError(f"{path}: unknown setting(s) {', '.join(unknown)}; written by a newer version?")
    return Setting(**data)


def pin_settings(out: Path, setting: Setting) -> None:
    """Refuse to mix budgets in one folder (the cache would compare unlike runs)."""
    from recon.io import write_json_atomic

    path = out / "settings.json"
    want = dataclasses.asdict(setting)
    if path.is_file():
        have = dataclasses.asdict(load_settings(out))
        if have != want:
            diff = sorted(k for k in want if have.get(k) != want[k])
            raise ReconError(f"{path}: this folder holds runs with other settings ({', '.join(diff)} differ); "
                             f"use another --out or the same settings")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, want)


# --------------------------------------------------------------------------- data
def sequence_name(lighting: str, scene: str, seed: int) -> str:
    return f"{lighting}-{scene}-s{seed}"


def sequences(setting: Setting, lighting: str) -> tuple[list[str], list[str]]:
    """(train names, held-out names) of one lighting set; the same seeds for every lighting."""
    train = [sequence_name(lighting, sc, s) for sc in setting.scenes for s in setting.train_seeds]
    test = [sequence_name(lighting, sc, s) for sc in setting.scenes for s in setting.test_seeds]
    return train, test


def ensure_data(setting: Setting, lighting: str, data_root: Path) -> tuple[list[str], list[str]]:
    """Generate the lighting set's sequences under ``data_root/synthetic`` (skips finished ones);
    returns their (train, held-out) specs for ``recon.data.open_sequence``."""
    from recon.synth import SynthConfig, generate

    train, test = sequences(setting, lighting)
    for name, frames in [(n, setting.train_frames) for n in train] + [(n, setting.test_frames) for n in test]:
        out = data_root / "synthetic" / name
        if (out / "sequence.json").is_file():
            continue
        _, scene, seed = name.split("-")
        cfg = SynthConfig(scene=scene, lighting=lighting, frames=frames, width=setting.width,
                          height=setting.height, seed=int(seed[1:]))
        generate(cfg, out, progress=False, overwrite=True)  # overwrite: a leftover without sequence.json
    return [f"synthetic/{n}" for n in train], [f"synthetic/{n}" for n in test]


# --------------------------------------------------------------------------- training
def load_preset(variant: str):
    """The variant's preset ``TrainConfig`` (``configs/<preset>.yaml``, unchanged)."""
    from pipelines.train_config import load_train_config

    preset = REPO / "configs" / f"{VARIANTS[variant][0]}.yaml"
    if not preset.is_file():
        raise ReconError(f"{preset}: preset of variant '{variant}' not found; the ablation needs the training "
                         f"presets in configs/")
    return load_train_config(preset)


def variant_config(preset, setting: Setting, train_specs: list[str], data_root: Path, device: str,
                   threads: int | None, warm_start: Path | None = None):
    """The preset ``TrainConfig`` on the shared budget: data, sizes, seed, optimiser, checkpoints,
    device and per-stage step budget replaced, everything the variant is about (method switches,
    losses, stage objectives) kept. ``warm_start``: a checkpoint whose DepthNet + PoseNet every
    run starts from."""
    from pipelines.train_config import resolve

    rep = dataclasses.replace
    c = preset
    data = rep(c.data, train=list(train_specs), data_root=str(data_root), val=[], width=setting.width,
               height=setting.height, batch_size=setting.batch_size, num_workers=setting.num_workers)
    nets = rep(c.nets, width=setting.net_width,
               **({"pose_scale": setting.pose_scale} if setting.pose_scale is not None else {}))
    dev = rep(c.device, device=device, **({"threads": threads} if threads else {}),
              **({"compile_losses": True} if setting.compile_losses else {}))
    init = rep(c.init, weights=str(warm_start), networks=["depth", "pose"]) if warm_start is not None else c.init
    stages = []
    for st in c.stages:
        steps = setting.flow_steps if st.objective == "flow" else setting.steps
        stages.append(rep(st, epochs=setting.epochs, **({"max_steps": steps} if steps is not None else {})))
    cfg = rep(c, data=data, nets=nets, seed=setting.seed, device=dev, init=init, stages=stages,
              optim=rep(c.optim, lr=setting.lr, lr_step_epochs=setting.lr_step_epochs),
              checkpoint=rep(c.checkpoint, every_steps=setting.checkpoint_every, per_epoch=False),
              log=rep(c.log, samples_every_steps=0))
    return resolve(cfg)


def run_training(variant: str, setting: Setting, train_specs: list[str], data_root: Path, run_dir: Path,
                 device: str, threads: int | None, progress: bool, warm_start: Path | None = None,
                 steps: int | None = None) -> dict:
    """Train (or resume) one variant in ``run_dir/train``; returns {"seconds", "steps", "resumed",
    "last_losses"}. ``steps`` replaces the setting's depth/pose budget (the warm-up's)."""
    from pipelines.train import FINAL, LATEST, train

    if steps is not None:
        setting = dataclasses.replace(setting, steps=steps)
    cfg = variant_config(load_preset(variant), setting, train_specs, data_root, device, threads, warm_start)
    tdir = run_dir / "train"
    resume = (tdir / LATEST).is_file()
    t0 = time.time()
    result = train(cfg, tdir, resume=resume, progress=progress)
    if not (tdir / FINAL).is_file():
        raise ReconError(f"{tdir}: training ended without {FINAL}; re-run the command to resume it")
    return {"seconds": time.time() - t0, "steps": result.global_step, "resumed": resume,
            "last_losses": result.last_losses}


# --------------------------------------------------------------------------- evaluation
def _load_frames(seq, size: tuple[int, int]):
    """Frames of a sequence at ``size`` (W, H) and their images (N, 3, H, W) float in [0, 1]."""
    import numpy as np
    import torch

    frames = [seq.frame(i, size=size) for i in range(len(seq))]
    images = torch.from_numpy(np.stack([f.image for f in frames])).permute(0, 3, 1, 2).contiguous().float()
    return frames, images


def _evaluate_sequence(pred, spec: str, seq, size: tuple[int, int]):
    """(per-frame depth rows, excluded frames, per-snippet pose rows, images) of one sequence."""
    from recon import geometry
    from recon.evaluation import DepthEvaluator, DepthProtocol, pose_metrics

    frames, images = _load_frames(seq, size)
    depth = pred.depth(images)[:, 0].numpy()
    ev = DepthEvaluator(DepthProtocol(max_depth=MAX_DEPTH_MM), label=spec)
    rows, excluded = [], []
    for f, d in zip(frames, depth):
        row = ev.add(f.index, d, f.depth)
        if row is None:
            excluded.append({"sequence": spec, "frame": f.index, "why": ev.warnings[-1]["message"]})
            continue
        rows.append({"sequence": spec, "frame": f.index, **row.metrics})
    # PoseNet on (source = i+1, target = i) gives T_{i+1 <- i}; chained to camera-to-world
    T_next_prev = pred.relative_poses(images[1:], images[:-1]).numpy()
    traj = geometry.chain_relative_poses_np(T_next_prev)
    pose = pose_metrics(traj, seq.poses(), track_length=SNIPPET)
    snippets = [{"sequence": spec, **r} for r in pose.per_snippet]
    return rows, excluded, snippets, images


def evaluate_run(weights: Path, test_specs: list[str], data_root: Path, setting: Setting, device: str,
                 sample_png: Path | None = None) -> dict:
    """Depth and pose metrics of one trained run on the held-out sequences: summaries (mean, CI95)
    of the Table 2 metrics over frames and of ``ate_snippet`` (mm) / ``re_snippet`` (radians) over
    the reference's pose windows, plus the per-frame and per-snippet rows."""
    from recon import metrics as M
    from recon.checkpoints import load_networks
    from recon.data import open_sequence
    from recon.inference import Predictor
    from recon.stats import summarize

    from pipelines.experiment_report import write_sample

    networks, _ = load_networks(weights)
    # fp32: the small reduced-width models are cheap; keeps the numbers independent of bf16 support
    pred = Predictor(networks, device=device, precision="fp32")
    per_frame, per_snippet, excluded = [], [], []
    for spec in test_specs:
        rows, excl, snippets, images = _evaluate_sequence(pred, spec, open_sequence(spec, data_root),
                                                          (setting.width, setting.height))
        per_frame += rows
        excluded += excl
        per_snippet += snippets
        if sample_png is not None:
            write_sample(networks, pred, images, len(images) // 2, sample_png)
            sample_png = None  # one sample: the first held-out sequence
    if not per_frame:
        raise ReconError(f"{weights}: no held-out frame could be evaluated ({excluded[:1]})")
    depth_summary = {k: summarize([r[k] for r in per_frame]) for k in M.DEPTH_METRICS}
    pose_summary = {f"{k}_snippet": summarize([r[k] for r in per_snippet]) for k in ("ate", "re")}
    return {"depth": depth_summary, "pose": pose_summary, "n_frames": len(per_frame),
            "n_snippets": len(per_snippet), "excluded": excluded, "per_frame": per_frame,
            "per_snippet": per_snippet}


def constant_depth_reference(out: Path, lighting: str, setting: Setting) -> dict | None:
    """Table 2 metrics of a constant depth map (median-scaled per frame: no network at all) on the
    held-out frames -- the floor a trained DepthNet has to beat. Cached in ``<out>/reference``."""
    import numpy as np

    from recon import metrics as M
    from recon.data import open_sequence
    from recon.evaluation import DepthEvaluator, DepthProtocol
    from recon.io import write_json_atomic
    from recon.stats import summarize

    cache = out / "reference" / f"{lighting}.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    _, test = sequences(setting, lighting)
    if not all((out / "data" / "synthetic" / n / "sequence.json").is_file() for n in test):
        return None
    ev = DepthEvaluator(DepthProtocol(max_depth=MAX_DEPTH_MM), label="constant depth")
    for name in test:
        seq = open_sequence(f"synthetic/{name}", out / "data")
        for i in range(len(seq)):
            gt = seq.frame(i, size=(setting.width, setting.height)).depth
            ev.add(i, np.ones_like(gt), gt)  # frames without valid GT are skipped
    if not ev.rows:
        return None
    ref = {"depth": {k: summarize([r.metrics[k] for r in ev.rows]) for k in M.DEPTH_METRICS}, "n_frames": ev.n_frames}
    write_json_atomic(cache, ref)
    return ref


# --------------------------------------------------------------------------- one run, cached
def run_dir_of(out: Path, lighting: str, variant: str) -> Path:
    return out / "runs" / lighting / variant


def ensure_warmup(out: Path, lighting: str, setting: Setting, train_specs, device: str, threads: int | None,
                  progress: bool) -> Path | None:
    """The shared warm-up checkpoint of a lighting set (trained or resumed first), or None."""
    if not setting.warmup_steps:
        return None
    rd = out / "runs" / lighting / "_warmup"
    final = rd / "train" / "final.ckpt"
    if not final.is_file():
        rd.mkdir(parents=True, exist_ok=True)
        run_training("baseline", setting, train_specs, out / "data", rd, device, threads, progress,
                     steps=setting.warmup_steps)
    return final


def _train_cached(out: Path, rd: Path, lighting: str, variant: str, setting: Setting, train_specs, device: str,
                  threads: int | None, progress: bool) -> dict:
    """``rd/state.json`` after training/resuming the run unless its ``final.ckpt`` exists."""
    from recon.io import write_json_atomic

    state_path = rd / "state.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {"train_invocations": 0}
    if not (rd / "train" / "final.ckpt").is_file():
        state["train_invocations"] += 1
        write_json_atomic(state_path, state)
        warm = ensure_warmup(out, lighting, setting, train_specs, device, threads, progress)
        info = run_training(variant, setting, train_specs, out / "data", rd, device, threads, progress, warm)
        state.setdefault("train_seconds", 0.0)
        state["train_seconds"] += info["seconds"]
        state.update(steps=info["steps"], last_losses=info["last_losses"])
        write_json_atomic(state_path, state)
    return state


def ensure_run(out: Path, lighting: str, variant: str, setting: Setting, train_specs, test_specs, device: str,
               threads: int | None, progress: bool) -> dict:
    """The cached ``eval.json`` of a run, training/resuming and evaluating it first if needed."""
    from recon.io import write_json_atomic

    rd = run_dir_of(out, lighting, variant)
    cache = rd / "eval.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    rd.mkdir(parents=True, exist_ok=True)
    state = _train_cached(out, rd, lighting, variant, setting, train_specs, device, threads, progress)
    t0 = time.time()
    ev = evaluate_run(rd / "train" / "final.ckpt", test_specs, out / "data", setting, device,
                      sample_png=rd / "sample.png")
    record = {"lighting": lighting, "variant": variant, "preset": f"configs/{VARIANTS[variant][0]}.yaml",
              "setting": setting.name, "train_invocations": state["train_invocations"],
              "train_seconds": state.get("train_seconds"), "train_steps": state.get("steps"),
              "last_losses": state.get("last_losses"), "eval_seconds": time.time() - t0,
              "evaluated_at": time.strftime("%Y-%m-%d %H:%M:%S"), "train_sequences": train_specs,
              "test_sequences": test_specs, **ev}
    write_json_atomic(cache, record)
    return record


def run_order(lightings: list[str], variants: list[str]) -> list[tuple[str, str]]:
    """Baseline and full model of every lighting set first (the claim and its control), then the
    other variants: a partial table then already answers the main question."""
    key = [v for v in ("baseline", "full") if v in variants]
    first = [(lt, v) for lt in lightings for v in key]
    return first + [(lt, v) for lt in lightings for v in variants if v not in key]


def run_all(out: Path, setting: Setting, lightings: list[str], variants: list[str], device: str,
            threads: int | None, progress: bool) -> None:
    """Train and evaluate every missing (lighting, variant) run of the table, in ``run_order``."""
    import sys

    from tqdm import tqdm

    bar = tqdm(run_order(lightings, variants), desc="ablation runs", unit="run", disable=not progress,
               file=sys.stderr)
    specs = {}
    for lighting, variant in bar:
        bar.set_postfix_str(f"{lighting}/{variant}")
        if lighting not in specs:
            specs[lighting] = ensure_data(setting, lighting, out / "data")
        train_specs, test_specs = specs[lighting]
        ensure_run(out, lighting, variant, setting, train_specs, test_specs, device, threads, progress=progress)


# --------------------------------------------------------------------------- tables
def compare_to_baseline(runs: dict[str, dict]) -> dict[str, dict]:
    """variant -> paired tests of its per-frame Abs Rel against the baseline's on the same frames."""
    from recon.stats import paired_tests

    base = runs.get("baseline")
    if base is None:
        return {}
    b = {(r["sequence"], r["frame"]): r["abs_rel"] for r in base["per_frame"]}
    out = {}
    for v, rec in runs.items():
        if v == "baseline":
            continue
        pairs = [(r["abs_rel"], b[(r["sequence"], r["frame"])]) for r in rec["per_frame"]
                 if (r["sequence"], r["frame"]) in b]
        if not pairs:
            continue
        a, bb = zip(*pairs)
        t = paired_tests(a, bb)
        mean_b = sum(bb) / len(bb)
        out[v] = {**t, "n_pairs": len(pairs), "rel_change": (sum(a) / len(a) - mean_b) / mean_b}
    return out


def claim_verdict(tables: dict[str, dict]) -> dict:
    """The issue's targets, judged from the measured numbers (None where a run is missing)."""
    verdict: dict = {"severe": None, "endoscope": None, "constant": None}
    for lighting in LIGHTINGS:
        cmp = tables.get(lighting, {}).get("compare", {}).get("full")
        if cmp is None:
            continue
        better = cmp["rel_change"] < 0 and cmp["t_test_p"] < ALPHA
        worse = cmp["rel_change"] > 0 and cmp["t_test_p"] < ALPHA
        if lighting == "severe":
            ok = cmp["rel_change"] <= -CLAIM_REDUCTION and cmp["t_test_p"] < ALPHA
        elif lighting == "endoscope":
            ok = better
        else:
            ok = not worse
        verdict[lighting] = {"holds": bool(ok), "rel_change": cmp["rel_change"], "t_test_p": cmp["t_test_p"],
                             "wilcoxon_p": cmp["wilcoxon_p"], "significantly_better": bool(better),
                             "significantly_worse": bool(worse)}
    return verdict


def load_eval(path: Path) -> dict:
    """A run's cached ``eval.json``; ReconError for one evaluated before the pose metric moved to
    ``recon.evaluation.pose_metrics`` (its ``pose.ate`` is the RMSE variant, not comparable)."""
    rec = json.loads(path.read_text())
    if "ate_snippet" not in rec.get("pose", {}):
        raise ReconError(f"{path}: evaluated with the old pose metric (pose.ate, RMSE per window); delete this "
                         f"eval.json and re-run the command to re-evaluate the run (its training is kept)")
    return rec


def build_tables(out: Path, lightings, variants, setting: Setting) -> dict:
    """Everything the report needs, from the cached eval.json files only."""
    tables, missing = {}, []
    for lighting in lightings:
        runs = {}
        for v in variants:
            cache = run_dir_of(out, lighting, v) / "eval.json"
            if cache.is_file():
                runs[v] = load_eval(cache)
            else:
                missing.append(f"{lighting}/{v}")
        tables[lighting] = {"runs": runs, "compare": compare_to_baseline(runs),
                            "reference": constant_depth_reference(out, lighting, setting)}
    return {"tables": tables, "missing": missing, "verdict": claim_verdict(tables)}


SUMMARY_RUN_KEYS = ("depth", "pose", "n_frames", "n_snippets", "train_seconds", "train_steps", "eval_seconds",
                    "train_invocations")


def summary_json(result: dict, meta: dict) -> dict:
    """The small committed summary: meta, missing runs, verdict and per-run summaries (no per-frame rows)."""
    return {"meta": meta, "missing": result["missing"], "verdict": result["verdict"], "tables": {
        lt: {"compare": t["compare"], "reference": t["reference"],
             "runs": {v: {k: r[k] for k in SUMMARY_RUN_KEYS} for v, r in t["runs"].items()}}
        for lt, t in result["tables"].items()}}


def cached_times(out: Path, result: dict, lightings, variants) -> dict:
    """Seconds of training and evaluation summed over the tabulated runs, and ``span_seconds``:
    from the first ``settings.json`` write to the last ``eval.json`` (the wall time of the
    sittings, data generation included)."""
    runs = [r for t in result["tables"].values() for r in t["runs"].values()]
    evals = [run_dir_of(out, lt, v) / "eval.json" for lt in lightings for v in variants]
    stamps = [p.stat().st_mtime for p in evals if p.is_file()]
    return {"train_seconds": sum(r.get("train_seconds") or 0.0 for r in runs),
            "eval_seconds": sum(r.get("eval_seconds") or 0.0 for r in runs),
            "span_seconds": (max(stamps) - (out / "settings.json").stat().st_mtime) if stamps else 0.0}


def machine_info() -> dict:
    import torch

    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    return {"platform": platform.platform(), "python": platform.python_version(), "torch": torch.__version__,
            "cpu": cpu, "cpu_count": os.cpu_count(), "gpu": gpu, "torch_threads": torch.get_num_threads()}
