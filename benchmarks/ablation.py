"""Reproduce the paper's central claim on synthetic endoscopy: appearance flow vs the baseline
and the affine brightness transformers, under changing and under constant brightness.

    python benchmarks/ablation.py --setting cpu --out /tmp/ablation            # the whole table
    python benchmarks/ablation.py --setting cpu --out /tmp/ablation --cached-only \\
        --report docs/RESULTS.md --json benchmarks/results/ablation_cpu.json   # table from the cache
    python benchmarks/ablation.py --setting paper --out runs/ablation-paper    # GPU, paper sizes

Per lighting set (``severe``, ``endoscope``: the claim; ``constant``: the control) it

1. generates training sequences (``recon.synth``; seeds ``train_seeds``, both scenes) and
   held-out sequences (other seeds, hence other meshes and trajectories; both scenes),
2. trains every variant with the same budget (resolution, width, batch, steps, seed) through
   ``pipelines.train.train`` -- the code path of ``recon train`` -- from the presets
   ``configs/<variant>.yaml`` plus overrides (the only changes: data, sizes, step budget),
3. evaluates depth (Table 2 metrics, per-frame median scaling, GT capped at 150 mm, CI95) and pose
   (5-frame snippet ATE, mm) on the held-out frames with ``recon.inference.Predictor``, and
4. compares every variant with the baseline on the same frames: paired t-test and Wilcoxon
   signed-rank test on the per-frame Abs Rel (``recon.stats.paired_tests``).

Caching / resuming: every (lighting, variant) run has its folder ``<out>/runs/<lighting>/<variant>``
with the training run (``train/``: ``config.yaml``, ``latest.ckpt``, ``final.ckpt``) and
``eval.json``. An interrupted training is resumed (``pipelines.train.train(..., resume=True)``) on
the next invocation; a finished run with an ``eval.json`` is never retrained or re-evaluated.
The table and the report are always rebuilt from the ``eval.json`` files, so a table can be
completed over several sittings (``--cached-only`` builds it from what is there, listing what
is missing). ``<out>/settings.json`` pins the budget: re-using a folder with other settings is
refused.

CPU threads: on a small shared CPU torch's default (one thread per core) spins against the other
processes and ran a training step ~20x slower than a single thread here (see ``--threads``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a plain script from anywhere
    sys.path.insert(0, str(REPO))

from recon.errors import ReconError  # noqa: E402  (stdlib-only module)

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
SNIPPET = 5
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

    def budget(self) -> str:
        steps = f"{self.steps} steps" if self.steps else f"{self.epochs} epochs"
        flow = f"{self.flow_steps} steps" if self.flow_steps else f"{self.epochs} epochs"
        warm = (f"; every variant starts from a shared {self.warmup_steps}-step baseline warm-up of DepthNet + PoseNet"
                if self.warmup_steps else "")
        scale = f", PoseNet output scale {self.pose_scale:g}" if self.pose_scale is not None else ""
        return (f"{self.width}x{self.height}, network width {self.net_width}{scale}, batch {self.batch_size}, "
                f"lr {self.lr:g}, depth/pose stage {steps}, OFNet stage (stage 1, where used) {flow}, "
                f"seed {self.seed}{warm}")


SETTINGS: dict[str, Setting] = {
    # Sized on this 2-core CPU (1 thread; see docs/RESULTS.md for the measured wall time).
    "cpu": Setting("cpu", 128, 96, 0.25, 4, steps=400, flow_steps=100, epochs=1000, lr=5e-4, lr_step_epochs=1000,
                   train_seeds=[0, 1], test_seeds=[100], train_frames=60, test_frames=30, warmup_steps=1000,
                   compile_losses=True, pose_scale=0.01),
    # The paper's settings (320x256, width 1.0, batch 12, 20 + 20 epochs, lr 1e-4 x 0.1 after 10).
    "paper": Setting("paper", 320, 256, 1.0, 12, steps=None, flow_steps=None, epochs=20, lr=1e-4, lr_step_epochs=10,
                     train_seeds=[0, 1, 2, 3], test_seeds=[100, 101], train_frames=200, test_frames=100,
                     checkpoint_every=500, num_workers=4),
    # Test-suite size: seconds end to end.
    "smoke": Setting("smoke", 64, 64, 0.125, 2, steps=2, flow_steps=2, epochs=1000, lr=1e-4, lr_step_epochs=1000,
                     train_seeds=[0], test_seeds=[100], train_frames=6, test_frames=6, checkpoint_every=1,
                     warmup_steps=1),
}


# --------------------------------------------------------------------------- data
def sequence_name(lighting: str, scene: str, seed: int) -> str:
    return f"{lighting}-{scene}-s{seed}"


def sequences(setting: Setting, lighting: str) -> tuple[list[str], list[str]]:
    """(train names, held-out names) of one lighting set; the same seeds for every lighting."""
    train = [sequence_name(lighting, sc, s) for sc in SCENES for s in setting.train_seeds]
    test = [sequence_name(lighting, sc, s) for sc in SCENES for s in setting.test_seeds]
    return train, test


def ensure_data(setting: Setting, lighting: str, data_root: Path) -> tuple[list[str], list[str]]:
    """Generate the lighting set's sequences under ``data_root/synthetic`` (skips finished ones)."""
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
def train_overrides(setting: Setting, preset_cfg, train_specs: list[str], data_root: Path,
                    device: str, threads: int | None, warm_start: Path | None = None) -> list[str]:
    """Config overrides that put a preset on the shared budget (``preset_cfg``: the loaded preset);
    ``warm_start``: a checkpoint whose DepthNet + PoseNet every run starts from."""
    ov = [f"data.train=[{','.join(train_specs)}]", f"data.data_root={data_root}", "data.val=[]",
          f"data.width={setting.width}", f"data.height={setting.height}", f"data.batch_size={setting.batch_size}",
          f"data.num_workers={setting.num_workers}", f"nets.width={setting.net_width}", f"seed={setting.seed}",
          f"optim.lr={setting.lr}", f"optim.lr_step_epochs={setting.lr_step_epochs}",
          f"checkpoint.every_steps={setting.checkpoint_every}", "checkpoint.per_epoch=false",
          "log.samples_every_steps=0", f"device.device={device}"]
    if threads:
        ov.append(f"device.threads={threads}")
    if warm_start is not None:
        ov += [f"init.weights={warm_start}", "init.networks=[depth,pose]"]
    if setting.compile_losses:
        ov.append("device.compile_losses=true")
    if setting.pose_scale is not None:
        ov.append(f"nets.pose_scale={setting.pose_scale}")
    for i, st in enumerate(preset_cfg.stages):
        steps = setting.flow_steps if st.objective == "flow" else setting.steps
        ov.append(f"stages.{i}.epochs={setting.epochs}")
        if steps is not None:
            ov.append(f"stages.{i}.max_steps={steps}")
    return ov


def run_training(variant: str, setting: Setting, train_specs: list[str], data_root: Path, run_dir: Path,
                 device: str, threads: int | None, progress: bool, warm_start: Path | None = None,
                 steps: int | None = None) -> dict:
    """Train (or resume) one variant in ``run_dir/train``; returns {"seconds", "steps", "resumed"}.
    ``steps`` replaces the setting's depth/pose budget (the warm-up's)."""
    from pipelines.train import FINAL, LATEST, train
    from pipelines.train_config import load_train_config

    preset = REPO / "configs" / f"{VARIANTS[variant][0]}.yaml"
    if not preset.is_file():
        raise ReconError(f"{preset}: preset of variant '{variant}' not found; the ablation needs the training "
                         f"presets in configs/")
    if steps is not None:
        setting = dataclasses.replace(setting, steps=steps)
    cfg = load_train_config(preset, train_overrides(setting, load_train_config(preset), train_specs, data_root,
                                                    device, threads, warm_start))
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
    import numpy as np
    import torch

    frames = [seq.frame(i, size=size) for i in range(len(seq))]
    images = torch.from_numpy(np.stack([f.image for f in frames])).permute(0, 3, 1, 2).contiguous().float()
    return frames, images


def evaluate_run(weights: Path, test_specs: list[str], data_root: Path, setting: Setting, device: str,
                 sample_png: Path | None = None) -> dict:
    """Depth and pose metrics of one trained run on the held-out sequences (per frame / snippet)."""
    import numpy as np

    from recon import geometry
    from recon import metrics as M
    from recon.checkpoints import load_networks
    from recon.data import open_sequence
    from recon.evaluation import DepthEvaluator, DepthProtocol
    from recon.inference import Predictor
    from recon.stats import summarize

    networks, _ = load_networks(weights)
    # fp32: the small reduced-width models are cheap; keeps the numbers independent of bf16 support
    pred = Predictor(networks, device=device, precision="fp32")
    size = (setting.width, setting.height)
    per_frame, per_snippet, excluded = [], [], []
    sample_done = sample_png is None
    for spec in test_specs:
        seq = open_sequence(spec, data_root)
        frames, images = _load_frames(seq, size)
        depth = pred.depth(images)[:, 0].numpy()
        ev = DepthEvaluator(DepthProtocol(max_depth=MAX_DEPTH_MM), label=spec)
        for f, d in zip(frames, depth):
            row = ev.add(f.index, d, f.depth)
            if row is None:
                excluded.append({"sequence": spec, "frame": f.index, "why": ev.warnings[-1]["message"]})
                continue
            per_frame.append({"sequence": spec, "frame": f.index, **row.metrics})
        # PoseNet on (source = i+1, target = i) gives T_{i+1 <- i}; chained to camera-to-world
        T_next_prev = pred.relative_poses(images[1:], images[:-1]).numpy()
        traj = geometry.chain_relative_poses_np(T_next_prev)
        errs = M.ate_snippets(traj, seq.poses(), snippet=SNIPPET)
        per_snippet += [{"sequence": spec, "start": int(s), "ate": float(a), "re": float(r)}
                        for s, a, r in zip(errs.start, errs.ate, errs.re)]
        if not sample_done:
            write_sample(networks, pred, images, len(images) // 2, sample_png)
            sample_done = True
    if not per_frame:
        raise ReconError(f"{weights}: no held-out frame could be evaluated ({excluded[:1]})")
    depth_summary = {k: summarize([r[k] for r in per_frame]) for k in M.DEPTH_METRICS}
    pose_summary = {k: summarize([r[k] for r in per_snippet]) for k in ("ate", "re")}
    return {"depth": depth_summary, "pose": pose_summary, "n_frames": len(per_frame),
            "n_snippets": len(per_snippet), "excluded": excluded, "per_frame": per_frame,
            "per_snippet": per_snippet}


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


def ensure_run(out: Path, lighting: str, variant: str, setting: Setting, train_specs, test_specs, device: str,
               threads: int | None, progress: bool) -> dict:
    """The cached ``eval.json`` of a run, training/resuming and evaluating it first if needed."""
    from recon.io import write_json_atomic

    rd = run_dir_of(out, lighting, variant)
    cache = rd / "eval.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    rd.mkdir(parents=True, exist_ok=True)
    state_path = rd / "state.json"
    state = json.loads(state_path.read_text()) if state_path.is_file() else {"train_invocations": 0}
    final = rd / "train" / "final.ckpt"
    if not final.is_file():
        state["train_invocations"] += 1
        write_json_atomic(state_path, state)
        warm = ensure_warmup(out, lighting, setting, train_specs, device, threads, progress)
        info = run_training(variant, setting, train_specs, out / "data", rd, device, threads, progress, warm)
        state.setdefault("train_seconds", 0.0)
        state["train_seconds"] += info["seconds"]
        state.update(steps=info["steps"], last_losses=info["last_losses"])
        write_json_atomic(state_path, state)
    t0 = time.time()
    ev = evaluate_run(final, test_specs, out / "data", setting, device, sample_png=rd / "sample.png")
    record = {"lighting": lighting, "variant": variant, "preset": f"configs/{VARIANTS[variant][0]}.yaml",
              "setting": setting.name, "train_invocations": state["train_invocations"],
              "train_seconds": state.get("train_seconds"), "train_steps": state.get("steps"),
              "last_losses": state.get("last_losses"), "eval_seconds": time.time() - t0,
              "evaluated_at": time.strftime("%Y-%m-%d %H:%M:%S"), "train_sequences": train_specs,
              "test_sequences": test_specs, **ev}
    write_json_atomic(cache, record)
    return record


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


def build_tables(out: Path, lightings, variants, setting: Setting) -> dict:
    """Everything the report needs, from the cached eval.json files only."""
    tables, missing = {}, []
    for lighting in lightings:
        runs = {}
        for v in variants:
            cache = run_dir_of(out, lighting, v) / "eval.json"
            if cache.is_file():
                runs[v] = json.loads(cache.read_text())
            else:
                missing.append(f"{lighting}/{v}")
        tables[lighting] = {"runs": runs, "compare": compare_to_baseline(runs),
                            "reference": constant_depth_reference(out, lighting, setting)}
    return {"tables": tables, "missing": missing, "verdict": claim_verdict(tables)}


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
                         f"{_fmt(d['rmse_log'])} | {_fmt(d['a1'])} | {_fmt(p['ate'], 2)} | {delta} | {pt} | {pw} |")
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
              f"- Training data per lighting set: {len(s['train_seeds']) * len(SCENES)} sequences "
              f"(scenes {', '.join(SCENES)} x seeds {s['train_seeds']}, {s['train_frames']} frames each); held-out: "
              f"scenes {', '.join(SCENES)} x seeds {s['test_seeds']} ({s['test_frames']} frames each; other meshes, "
              f"textures and trajectories). Same seeds for every lighting set.",
              f"- Variants are the presets `configs/<variant>.yaml`, trained by `pipelines.train.train` (the path of "
              f"`recon train`), only data, sizes and the step budget overridden. Variants with an OFNet stage "
              f"(AM + CM, full) also get the stage-1 OFNet steps.",
              f"- Depth: Table 2 metrics per frame, per-frame median scaling, GT valid in (0.001, {MAX_DEPTH_MM:g}) mm, "
              f"mean with 95% t-interval over frames. Pose: {SNIPPET}-frame snippet ATE (mm, SfMLearner alignment, "
              f"RMSE over the snippet) of the chained PoseNet motions, mean with 95% CI over snippets. "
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


# --------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="benchmarks/ablation.py",
        description="Train and evaluate the Table 5/6 ablation variants on synthetic sequences under "
                    "severe / endoscope / constant lighting, cache every run, and write the results table.")
    p.add_argument("--setting", choices=("cpu", "paper"), default="cpu",
                   help="budget: 'cpu' (reduced, the whole table in <= ~90 min on a 2-core CPU) or 'paper' "
                        "(320x256, width 1.0, batch 12, 20+20 epochs; for a GPU). Default: cpu")
    p.add_argument("--smoke", action="store_true",
                   help="tiny budget for tests (64x64, width 0.125, 2 steps, 6 frames per sequence)")
    p.add_argument("--out", type=Path, default=None,
                   help="working folder: generated data, one folder per run, caches (default runs/ablation-SETTING)")
    p.add_argument("--variants", nargs="+", choices=tuple(VARIANTS), default=list(VARIANTS),
                   help="variants to run (default all six; the baseline is needed for the p-values)")
    p.add_argument("--lighting", nargs="+", choices=LIGHTINGS, default=list(LIGHTINGS),
                   help="lighting sets (default: severe endoscope constant)")
    p.add_argument("--steps", type=int, default=None, help="override the depth/pose stage's optimiser steps")
    p.add_argument("--flow-steps", type=int, default=None, help="override the OFNet stage's steps")
    p.add_argument("--cached-only", action="store_true",
                   help="train and evaluate nothing: build the table from the cached runs (lists the missing ones)")
    p.add_argument("--report", nargs="?", const=str(REPO / "docs" / "RESULTS.md"), default=None, metavar="PATH",
                   help="write the Markdown report (default PATH: docs/RESULTS.md); sample images go to "
                        "--img-dir")
    p.add_argument("--img-dir", type=Path, default=None,
                   help="folder for the report's sample PNGs (default: img/ next to the report)")
    p.add_argument("--json", type=Path, default=None,
                   help="write the summary JSON here (default OUT/ablation_SETTING.json)")
    p.add_argument("--extra-out", nargs="+", type=Path, default=[], metavar="DIR",
                   help="with --report: also tabulate the cached runs of these other --out folders (e.g. a "
                        "longer --steps budget for some variants) in sections of their own")
    p.add_argument("--device", default="auto", help="training and inference device: auto, cpu or cuda (default auto)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads (default: 1 for cpu/smoke, torch's default for paper); on a small "
                        "shared CPU one thread avoids spinning against other processes")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bars")
    return p


def run_order(lightings: list[str], variants: list[str]) -> list[tuple[str, str]]:
    """Baseline and full model of every lighting set first (the claim and its control), then the
    other variants: a partial table then already answers the main question."""
    key = [v for v in ("baseline", "full") if v in variants]
    first = [(lt, v) for lt in lightings for v in key]
    return first + [(lt, v) for lt in lightings for v in variants if v not in key]


def _copy_png(src: Path, dst: Path, max_width: int = 1100) -> None:
    """Copy a sample sheet for the docs, halved while wider than ``max_width`` (keeps the repo small)."""
    import cv2

    from recon.io import write_atomic

    img = cv2.imread(str(src), cv2.IMREAD_COLOR)
    while img.shape[1] > max_width:
        img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
    write_atomic(dst, lambda p: cv2.imwrite(str(p), img))


def extra_result(out: Path) -> tuple[dict, dict]:
    """(tables, meta) of another ablation folder, from its settings.json and cached runs only."""
    if not (out / "settings.json").is_file():
        raise ReconError(f"--extra-out {out}: no ablation runs here (settings.json missing)")
    setting = Setting(**json.loads((out / "settings.json").read_text()))
    lightings = [lt for lt in LIGHTINGS if (out / "runs" / lt).is_dir()]
    variants = [v for v in VARIANTS if any((out / "runs" / lt / v).is_dir() for lt in lightings)]
    base = SETTINGS[setting.name]
    flags = "".join(f" --{k.replace('_', '-')} {getattr(setting, k)}" for k in ("steps", "flow_steps")
                    if getattr(setting, k) != getattr(base, k))
    cmd = (f"python benchmarks/ablation.py --setting {setting.name} --out OUT2{flags} --variants {' '.join(variants)}"
           f" --lighting {' '.join(lightings)}")
    meta = {"budget": setting.budget(), "variants": variants, "out_name": out.name, "run_command": cmd}
    return build_tables(out, lightings, variants, setting), meta


def resolve_setting(args) -> Setting:
    s = SETTINGS["smoke" if args.smoke else args.setting]
    kw = {}
    if args.steps is not None:
        kw["steps"] = args.steps
    if args.flow_steps is not None:
        kw["flow_steps"] = args.flow_steps
    for k, val in kw.items():
        if val < 1:
            raise ReconError(f"--{k.replace('_', '-')} {val}: must be at least 1")
    return dataclasses.replace(s, **kw)


def pin_settings(out: Path, setting: Setting) -> None:
    """Refuse to mix budgets in one folder (the cache would compare unlike runs)."""
    from recon.io import write_json_atomic

    path = out / "settings.json"
    want = dataclasses.asdict(setting)
    if path.is_file():
        have = json.loads(path.read_text())
        if have != want:
            diff = sorted(k for k in want if have.get(k) != want[k])
            raise ReconError(f"{path}: this folder holds runs with other settings ({', '.join(diff)} differ); "
                             f"use another --out or the same settings")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, want)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args, argv if argv is not None else sys.argv[1:])
    except ReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _main(args, argv: list[str]) -> int:
    t_start = time.time()
    setting = resolve_setting(args)
    threads = args.threads if args.threads is not None else (None if setting.name == "paper" else 1)
    import torch

    if threads:
        torch.set_num_threads(threads)
    out = args.out or (REPO / "runs" / f"ablation-{setting.name}")
    out = out.resolve()
    if args.cached_only:
        if not (out / "settings.json").is_file():
            raise ReconError(f"{out}: no ablation runs here (settings.json missing); run without --cached-only first")
        saved = json.loads((out / "settings.json").read_text())
        setting = Setting(**saved)
    else:
        pin_settings(out, setting)
    variants = [v for v in VARIANTS if v in args.variants]  # table order; baseline first
    lightings = list(dict.fromkeys(args.lighting))  # the given order: run the claim first
    if not args.cached_only:
        from tqdm import tqdm

        todo = run_order(lightings, variants)
        bar = tqdm(todo, desc="ablation runs", unit="run", disable=args.no_progress, file=sys.stderr)
        specs = {}
        for lighting, variant in bar:
            bar.set_postfix_str(f"{lighting}/{variant}")
            if lighting not in specs:
                specs[lighting] = ensure_data(setting, lighting, out / "data")
            train_specs, test_specs = specs[lighting]
            ensure_run(out, lighting, variant, setting, train_specs, test_specs, args.device, threads,
                       progress=not args.no_progress)
    result = build_tables(out, lightings, variants, setting)
    runs = [r for t in result["tables"].values() for r in t["runs"].values()]
    cmd_base = "python benchmarks/ablation.py " + ("--smoke" if setting.name == "smoke" else f"--setting {setting.name}")
    sel = ""
    if variants != list(VARIANTS):
        sel += " --variants " + " ".join(variants)
    if sorted(lightings) != sorted(LIGHTINGS):
        sel += " --lighting " + " ".join(lightings)
    meta = {
        "setting": dataclasses.asdict(setting), "budget": setting.budget(), "out_name": out.name,
        "variants": variants, "lightings": lightings, "threads": threads,
        "generated_at": time.strftime("%Y-%m-%d %H:%M:%S"), "machine": machine_info(),
        "command": "python benchmarks/ablation.py " + " ".join(shlex.quote(a) for a in argv),
        "run_command": f"{cmd_base} --out OUT{sel}",
        "report_command": f"{cmd_base} --out OUT{sel} --cached-only --report docs/RESULTS.md "
                          f"--json benchmarks/results/ablation_{setting.name}.json",
        "train_seconds": sum(r.get("train_seconds") or 0.0 for r in runs),
        "eval_seconds": sum(r.get("eval_seconds") or 0.0 for r in runs),
    }
    meta["wall_seconds"] = time.time() - t_start
    evals = [run_dir_of(out, lt, v) / "eval.json" for lt in lightings for v in variants]
    stamps = [p.stat().st_mtime for p in evals if p.is_file()]
    # first settings.json write to the last eval.json: the wall time of the sittings (incl. data generation)
    meta["span_seconds"] = (max(stamps) - (out / "settings.json").stat().st_mtime) if stamps else 0.0
    meta["notes"] = closing_notes(result, setting)
    from recon.io import write_json_atomic, write_text_atomic

    summary = {"meta": meta, "missing": result["missing"], "verdict": result["verdict"], "tables": {
        lt: {"compare": t["compare"],
             "reference": t["reference"],
             "runs": {v: {k: r[k] for k in ("depth", "pose", "n_frames", "n_snippets", "train_seconds", "train_steps",
                                            "eval_seconds", "train_invocations")}
                      for v, r in t["runs"].items()}}
        for lt, t in result["tables"].items()}}
    json_path = args.json or (out / f"ablation_{setting.name}.json")
    write_json_atomic(json_path, summary)
    if args.report:
        report = Path(args.report).resolve()
        img_dir = (args.img_dir or report.parent / "img").resolve()
        links = {}
        pick = "severe" if "severe" in lightings else lightings[0]
        for v in variants:
            src = run_dir_of(out, pick, v) / "sample.png"
            if src.is_file():
                img_dir.mkdir(parents=True, exist_ok=True)
                dst = img_dir / f"ablation_{pick}_{v}.png"
                _copy_png(src, dst)
                links[f"{pick} / {VARIANTS[v][2]}"] = os.path.relpath(dst, report.parent)
        extras = [extra_result(Path(e).resolve()) for e in args.extra_out]
        write_text_atomic(report, render_report(result, meta, links, extras))
        print(f"report: {report}", file=sys.stderr)
    print(json.dumps({"json": str(json_path), "missing": result["missing"], "verdict": result["verdict"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
