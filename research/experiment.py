"""The ablation experiment as a library: appearance flow vs the baseline, the affine brightness
transformers and the oracle bound on synthetic endoscopy (``research/scripts/ablation.py`` is its
settings + CLI; ``research.report`` renders it).

Per lighting set (``severe``, ``endoscope``: the claim; ``constant``: the control) it

1. generates training, held-out and flow-check sequences (``recon.synth``, every one with the GT
   intermediates of ``recon synth --intermediates``: the oracle trains on them, the diagnostics
   and the shared OFNet's stopping rule score against them); a folder written without them, or by
   another generator version, is regenerated;
2. trains the shared stages once: a **stage-one OFNet per lighting set** (preset
   ``configs/stage1.yaml``, seed ``Setting.flow_seed``), checked every ``flow_check_every`` steps
   on the flow-check pairs (OFNet EPE against the GT flow vs zero flow's, ``research.diagnostics``)
   and stopped when the EPE is at most ``flow_target_ratio`` x zero flow's or at
   ``flow_max_steps`` (whether the target was reached is recorded, never assumed), and a
   **DepthNet + PoseNet warm-up per (lighting, seed)** (the baseline preset, ``warmup_steps``);
3. trains every variant once per training seed (``Setting.seeds``: initialisation, data order,
   augmentation) through ``pipelines.train.train`` -- the path of ``recon train`` -- from its
   preset ``configs/<variant>.yaml`` put on the budget with ``dataclasses.replace``
   (``variant_config``). DepthNet + PoseNet start from the seed's warm-up; a variant whose preset
   has an OFNet (``flow``) stage skips it and starts OFNet from the shared one: its init
   checkpoint is composed from both (``compose_init``, ``recon.checkpoints``);
4. evaluates depth (``recon.evaluation.DepthEvaluator``: Table 2 metrics, per-frame median scaling,
   GT capped at 150 mm) and pose (``recon.evaluation.pose_metrics``: the reference's snippet ATE,
   ``ate_snippet``, mm) on the held-out frames with ``recon.inference.Predictor``, and, for runs
   with OFNet, the diagnostics on the held-out pairs (EPE, V's IoU, AFNet C's correlation with the
   GT brightness change; ``research.diagnostics.network_scores``);
5. tabulates per variant the mean over seeds with a 95% t-interval over the seed means, and
   compares every variant with the baseline by paired tests over (seed, held-out frame) pairs
   (``recon.stats.paired_by_key``) and over seed means.

Cache layout under ``out`` (every step resumable, nothing retrained once finished):
``settings.json`` (the pinned ``Setting``); ``data/synthetic/<lighting>-<scene>-s<seed>``;
``runs/<lighting>/_ofnet/`` (``train/``, ``ofnet.ckpt``, ``state.json``: the EPE curve, steps,
seconds, whether the target was reached, the held-out EPE); ``runs/<lighting>/_warmup/seed<k>/``
(``train/``, ``state.json``, ``init_with_shared_ofnet.ckpt``); ``runs/<lighting>/<variant>/seed<k>/``
(``train/``, ``state.json``, ``eval.json``, ``sample.png``); ``reference/<lighting>.json`` (the
constant-depth floor). The tables are rebuilt from the ``eval.json`` and ``state.json`` files
alone (~40 kB per run): ``export_results`` copies exactly those into a folder that can be
committed (``benchmarks/results/ablation_<setting>/``) and tabulated again with ``--cached-only``.

Wall time of the ``cpu`` setting (``research/scripts/ablation.py``; 128x96, width 0.25, batch 4, 1 torch
thread per process), estimated from steps timed on this 2-core machine under the other sessions'
load: warm-up / baseline / affine steps ~0.2 s, OFNet (stage 1) ~0.2 s (with its EPE checks), AM
only ~0.33 s, AM + CM ~0.42 s, oracle ~0.45 s (a guess: full without AFNet), full ~0.6 s per step;
evaluation ~3 s per run; data ~0.5 min per lighting set. Per lighting set: shared OFNet <= 3,000
steps ~10 min, three 1,000-step warm-ups ~10 min, 7 variants x 3 seeds x 400 steps ~52 min: ~70 min,
so the whole table (3 lightings) is ~3.5 h of single-process time, and ~1.8 h of wall time with
``--jobs 2`` (two worker processes, one per core) when the machine is otherwise idle. The subset
``--lighting severe constant --variants baseline full oracle_af --seeds 0 1 2`` is ~1.5 h
single-process, ~0.8 h with ``--jobs 2``. A probe of the shared OFNet (``severe``, cpu setting,
600 steps) measured EPE / zero-flow EPE 0.83, 0.81, 0.87 at steps 200, 400, 600 (held-out 0.81);
a longer one (same setting, 3,000 steps) 0.68 at 720, 0.55 at 1,340, 0.49 at 1,700 (noisy: 0.53
at 1,760), 0.46 at 2,300 and 0.42 at 2,920 (held-out pairs), hence the 3,000-step cap; the
report says so where the target is not reached.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from recon.errors import ReconError
from recon.evaluation import SNIPPET_TRACK_LENGTH
from research import oracles  # noqa: F401  (registers the oracle appearance and motion sources)

REPO = Path(__file__).resolve().parents[1]

# variant -> (preset in configs/, paper table row, label)
VARIANTS: dict[str, tuple[str, str, str]] = {
    "baseline": ("baseline", "T5 ID 1", "Baseline (DepthNet + PoseNet)"),
    "am_only": ("am_only", "T5 ID 2", "AM only"),
    "am_cm": ("am_cm", "T5 ID 3", "AM + CM"),
    "full": ("full", "T5 ID 6", "AM + CM + L_rs + L_ax (full)"),
    "no_visibility": ("no_visibility", "T5 ID 8", "Full without V (V = 1)"),
    "d3vo_affine": ("d3vo_affine", "T6 ID 2", "D3VO-style affine A(Y)"),
    "endosfm_affine": ("endosfm_affine", "T6 ID 3", "Endo-SfM-style affine A(O)"),
    "oracle_af": ("oracle_af", "--", "Oracle AF (GT brightness change in place of AFNet)"),
    "oracle_af_no_v": ("oracle_af_no_v", "--", "Oracle AF without OFNet's V (V = 1)"),
    # GT camera motion in place of PoseNet's (method.motion: oracle): is depth limited by PoseNet?
    "baseline_gt_motion": ("baseline_gt_motion", "--", "Baseline, GT motion (no PoseNet)"),
    "full_gt_motion": ("full_gt_motion", "--", "Full, GT motion (no PoseNet)"),
    "oracle_af_no_v_gt_motion": ("oracle_af_no_v_gt_motion", "--", "Oracle AF (V = 1), GT motion (no PoseNet)"),
}
# what a variant is compared with (default: the baseline): the GT-motion rows with their own baseline,
# so a change says what the method buys once PoseNet is out of the question
REFERENCES = {"full_gt_motion": "baseline_gt_motion", "oracle_af_no_v_gt_motion": "baseline_gt_motion"}
KEY_VARIANTS = ("baseline", "full", "oracle_af")  # trained first: a partial table answers the claim
FLOW_PRESET = "stage1"  # the shared OFNet's preset (its one stage: objective flow, trains of)
WARMUP_PRESET = "baseline"
LIGHTINGS = ("severe", "endoscope", "constant")  # the default table
# ``wet`` (a flowing water film's glints, recon.synth.render) is run on request: it is judged by the
# severe target, being severe's lighting with a film's specular in place of the dry one
EXTRA_LIGHTINGS = ("wet",)
SCENES = ("abdomen", "colon")
MAX_DEPTH_MM = 150.0
SNIPPET = SNIPPET_TRACK_LENGTH  # positions per pose window (the reference's track_length)
CLAIM_REDUCTION = 0.15  # full's Abs Rel at least 15% below the baseline's under ``severe``
ALPHA = 0.05
OFNET_CKPT = "ofnet.ckpt"
INIT_CKPT = "init_with_shared_ofnet.ckpt"


@dataclass
class Setting:
    """The shared budget of every run (what ``settings.json`` pins; ``seeds`` only as the default
    selection: every run is per seed, so a folder can gain seeds over several sittings)."""

    name: str
    width: int  # network input and generated image width (px, multiple of 32)
    height: int  # (px, multiple of 32)
    net_width: float  # channel multiplier of every network (1.0 = the paper)
    batch_size: int
    steps: int | None  # optimiser steps of a variant's depth/pose stage (None = ``epochs``)
    epochs: int  # epochs per stage (caps the steps)
    lr: float
    lr_step_epochs: int  # lr x 0.1 every this many epochs
    train_seeds: list[int]  # synth seeds of the training sequences (each scene)
    test_seeds: list[int]  # held-out seeds (each scene; disjoint from train_seeds)
    train_frames: int  # frames per training sequence
    test_frames: int  # frames per held-out sequence
    seeds: list[int] = field(default_factory=lambda: [0])  # training seeds (init, data order, augmentation)
    checkpoint_every: int = 50  # latest.ckpt every this many steps (resumable)
    num_workers: int = 0  # DataLoader workers (0 on the 2-core CPU)
    # Steps of the DepthNet + PoseNet warm-up per (lighting, seed): the baseline preset, from which
    # every variant of that seed (the baseline too) starts its DepthNet + PoseNet (0 = none). The
    # CPU stand-in for the paper's ImageNet start.
    warmup_steps: int = 0
    compile_losses: bool = False  # device.compile_losses (same values, ~1.5x faster CPU steps)
    # PoseNet output scale (nets.pose_scale; the paper's 0.001 = None). From scratch with 0.001 the
    # translation outputs need to be large for the synthetic ~2 mm/frame motion, and training
    # shrinks the depth instead until the disparity sigmoid saturates; 0.01 (Monodepth2's) keeps both O(1).
    pose_scale: float | None = None
    # PoseNet's axis-angle multiplier alone (nets.pose_rotation_scale; None = pose_scale, as the
    # references): a departure, for the question whether PoseNet's missing rotation is its output scale
    pose_rotation_scale: float | None = None
    scenes: list[str] = field(default_factory=lambda: list(SCENES))  # synthetic scenes (train and held-out)
    # The shared stage-one OFNet of a lighting set: at most flow_max_steps (None = ``epochs``),
    # checked every flow_check_every steps on the flow-check sequences, stopped once its EPE is at
    # most flow_target_ratio x zero flow's (None: train to the cap). Trained once, with flow_seed.
    flow_max_steps: int | None = None
    flow_check_every: int = 250
    flow_target_ratio: float | None = 0.5
    flow_seed: int = 0
    flow_check_seeds: list[int] = field(default_factory=lambda: [200])  # synth seeds (each scene), not trained on
    flow_check_frames: int = 11

    def budget(self) -> str:
        steps = f"{self.steps} steps" if self.steps else f"{self.epochs} epochs"
        cap = f"{self.flow_max_steps} steps" if self.flow_max_steps else f"{self.epochs} epochs"
        target = (f"stopped at EPE <= {self.flow_target_ratio:g} x zero flow's (checked every "
                  f"{self.flow_check_every} steps) or" if self.flow_target_ratio else "trained to")
        warm = (f"; DepthNet + PoseNet start from a {self.warmup_steps}-step baseline warm-up per (lighting, seed)"
                if self.warmup_steps else "")
        scale = f", PoseNet output scale {self.pose_scale:g}" if self.pose_scale is not None else ""
        if self.pose_rotation_scale is not None:
            scale += f" (rotation {self.pose_rotation_scale:g})"
        return (f"{self.width}x{self.height}, network width {self.net_width}{scale}, batch {self.batch_size}, "
                f"lr {self.lr:g}, depth/pose stage {steps}; a shared stage-one OFNet per lighting set {target} "
                f"a cap of {cap} (seed {self.flow_seed}){warm}")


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
        raise ReconError(f"{path}: unknown setting(s) {', '.join(unknown)}: written by another version of the "
                         f"experiment; use a new --out")
    return Setting(**data)


def pin_settings(out: Path, setting: Setting) -> None:
    """Refuse to mix budgets in one folder (the cache would compare unlike runs); ``seeds`` may differ."""
    from recon.io import write_json_atomic

    path = out / "settings.json"
    want = dataclasses.asdict(setting)
    if path.is_file():
        have = dataclasses.asdict(load_settings(out))
        diff = sorted(k for k in want if k != "seeds" and have.get(k) != want[k])
        if diff:
            raise ReconError(f"{path}: this folder holds runs with other settings ({', '.join(diff)} differ); "
                             f"use another --out or the same settings")
    else:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(path, want)


# --------------------------------------------------------------------------- data
@dataclass(frozen=True)
class Specs:
    """The sequence specs of one lighting set (``synthetic/<name>`` under ``out/data``)."""

    train: list[str]
    test: list[str]
    check: list[str]  # the shared OFNet's flow-check sequences


def sequence_name(lighting: str, scene: str, seed: int) -> str:
    return f"{lighting}-{scene}-s{seed}"


def specs_of(setting: Setting, lighting: str) -> Specs:
    """The lighting set's specs; the same synth seeds for every lighting."""
    names = lambda seeds: [f"synthetic/{sequence_name(lighting, sc, s)}" for sc in setting.scenes for s in seeds]  # noqa: E731
    return Specs(names(setting.train_seeds), names(setting.test_seeds), names(setting.flow_check_seeds))


def _is_current(folder: Path, frames: int) -> bool:
    """A finished sequence of this generator version with ``frames`` frames and the GT intermediates."""
    from recon.synth import sequence_is_current

    if not sequence_is_current(folder, frames):
        return False
    return "intermediates" in json.loads((folder / "sequence.json").read_text())


def ensure_data(setting: Setting, lighting: str, data_root: Path) -> Specs:
    """Generate the lighting set's sequences, with intermediates, under ``data_root/synthetic``;
    a folder without them (or of another generator version or length) is regenerated."""
    from recon.synth import SynthConfig, generate

    specs = specs_of(setting, lighting)
    todo = ([(s, setting.train_frames) for s in specs.train] + [(s, setting.test_frames) for s in specs.test]
            + [(s, setting.flow_check_frames) for s in specs.check])
    for spec, frames in todo:
        out = data_root / spec
        if _is_current(out, frames):
            continue
        _, scene, seed = Path(spec).name.split("-")
        cfg = SynthConfig(scene=scene, lighting=lighting, frames=frames, width=setting.width,
                          height=setting.height, seed=int(seed[1:]))
        generate(cfg, out, progress=False, overwrite=True, intermediates=True)
    return specs


# --------------------------------------------------------------------------- training
@dataclass(frozen=True)
class Init:
    """The checkpoint a run starts from and the networks taken from it (``InitConfig``)."""

    weights: Path
    networks: tuple[str, ...]


PRESET_FOLDERS = (REPO / "research" / "configs", REPO / "configs")  # research's own presets, then the product's


def preset_path(preset: str) -> Path:
    """``research/configs/<preset>.yaml`` (the oracle presets) or else ``configs/<preset>.yaml``."""
    for folder in PRESET_FOLDERS:
        if (folder / f"{preset}.yaml").is_file():
            return folder / f"{preset}.yaml"
    return PRESET_FOLDERS[-1] / f"{preset}.yaml"


def load_preset(preset: str):
    """The preset ``TrainConfig`` of ``preset_path(preset)``, unchanged."""
    from pipelines.train_config import load_train_config

    path = preset_path(preset)
    if not path.is_file():
        raise ReconError(f"{path}: training preset not found; the ablation needs the presets in configs/ "
                         "and research/configs/")
    return load_train_config(path)


def has_flow_stage(cfg) -> bool:
    """Whether the config trains OFNet in a stage of its own (objective ``flow``)."""
    return any(st.objective == "flow" for st in cfg.stages)


def flow_variants(variants) -> list[str]:
    """The variants whose preset (where present in configs/) has an OFNet stage: they start from the shared OFNet."""
    return [v for v in variants if preset_path(VARIANTS[v][0]).is_file()
            and has_flow_stage(load_preset(VARIANTS[v][0]))]


def variant_config(preset, setting: Setting, train_specs: list[str], data_root: Path, device: str,
                   threads: int | None, seed: int, init: Init | None = None, shared_flow: bool = False,
                   steps: int | None = None):
    """The preset ``TrainConfig`` on the shared budget: data, sizes, seed, optimiser, checkpoints,
    device and per-stage step budget replaced, everything the variant is about (method switches,
    losses, stage objectives) kept. ``shared_flow``: the ``flow`` stages are dropped (OFNet comes
    from ``init``); ``steps`` replaces the depth/pose budget (the warm-up's)."""
    from pipelines.train_config import resolve

    rep = dataclasses.replace
    c = preset
    data = rep(c.data, train=list(train_specs), data_root=str(data_root), val=[], width=setting.width,
               height=setting.height, batch_size=setting.batch_size, num_workers=setting.num_workers)
    pose = {k: getattr(setting, k) for k in ("pose_scale", "pose_rotation_scale") if getattr(setting, k) is not None}
    nets = rep(c.nets, width=setting.net_width, **pose)
    dev = rep(c.device, device=device, **({"threads": threads} if threads else {}),
              **({"compile_losses": True} if setting.compile_losses else {}))
    start = rep(c.init, weights=str(init.weights), networks=list(init.networks)) if init is not None else c.init
    stages = []
    for st in c.stages:
        if shared_flow and st.objective == "flow":
            continue
        n = setting.flow_max_steps if st.objective == "flow" else (steps if steps is not None else setting.steps)
        stages.append(rep(st, epochs=setting.epochs, **({"max_steps": n} if n is not None else {})))
    cfg = rep(c, data=data, nets=nets, seed=seed, device=dev, init=start, stages=stages,
              optim=rep(c.optim, lr=setting.lr, lr_step_epochs=setting.lr_step_epochs),
              checkpoint=rep(c.checkpoint, every_steps=setting.checkpoint_every, per_epoch=False),
              log=rep(c.log, samples_every_steps=0))
    return resolve(cfg)


def train_run(cfg, run_dir: Path, progress: bool, stop_after: int | None = None) -> dict:
    """Train (or resume) ``cfg`` in ``run_dir/train`` until its end or global step ``stop_after``;
    returns {"seconds", "steps", "resumed", "last_losses", "stopped_early"}."""
    from pipelines.train import FINAL, LATEST, train

    tdir = run_dir / "train"
    resume = (tdir / LATEST).is_file()
    t0 = time.time()
    result = train(cfg, tdir, resume=resume, stop_after=stop_after, progress=progress)
    if not result.stopped_early and not (tdir / FINAL).is_file():
        raise ReconError(f"{tdir}: training ended without {FINAL}; re-run the command to resume it")
    return {"seconds": time.time() - t0, "steps": result.global_step, "resumed": resume,
            "last_losses": result.last_losses, "stopped_early": result.stopped_early}


def _read_json(path: Path, default: dict) -> dict:
    return json.loads(path.read_text()) if path.is_file() else default


# --------------------------------------------------------------------------- shared stages
def warmup_dir(out: Path, lighting: str, seed: int) -> Path:
    return out / "runs" / lighting / "_warmup" / f"seed{seed}"


def ofnet_dir(out: Path, lighting: str) -> Path:
    return out / "runs" / lighting / "_ofnet"


def warmup_config(out: Path, setting: Setting, specs: Specs, device: str, threads: int | None, seed: int):
    """The (lighting, seed) warm-up's ``TrainConfig``: the baseline preset for ``warmup_steps``."""
    return variant_config(load_preset(WARMUP_PRESET), setting, specs.train, out / "data", device, threads, seed,
                          steps=setting.warmup_steps)


def ensure_warmup(out: Path, lighting: str, seed: int, setting: Setting, specs: Specs, device: str,
                  threads: int | None, progress: bool, stop_after: int | None = None) -> Path | None:
    """The (lighting, seed) warm-up's ``final.ckpt`` (trained or resumed first), or None without one.
    ``stop_after``: train (resume) only to that step and return ``latest.ckpt`` if the warm-up is not
    finished there (``research/scripts/convergence.py`` evaluates the warm-up in chunks)."""
    from pipelines.train import LATEST
    from recon.io import write_json_atomic

    if not setting.warmup_steps:
        return None
    rd = warmup_dir(out, lighting, seed)
    final = final_checkpoint(rd)
    if not final.is_file():
        rd.mkdir(parents=True, exist_ok=True)
        state = _read_json(rd / "state.json", {"train_invocations": 0, "train_seconds": 0.0})
        state["train_invocations"] += 1
        cfg = warmup_config(out, setting, specs, device, threads, seed)
        if stop_after is not None and stop_after >= setting.warmup_steps:
            stop_after = None  # to the end: final.ckpt
        info = train_run(cfg, rd, progress, stop_after=stop_after)
        state.update(train_seconds=state["train_seconds"] + info["seconds"], steps=info["steps"], seed=seed)
        write_json_atomic(rd / "state.json", state)
        if info["stopped_early"]:
            return rd / "train" / LATEST
    return final


def flow_epe(weights: Path, pairs: list[dict], device: str) -> dict:
    """OFNet EPE of ``weights`` against the GT flow of ``pairs`` (``research.diagnostics.read_pairs``
    dicts) and zero flow's, px, mean over every pair: {"epe_px", "zero_flow_epe_px", "ratio", "n_pairs"}."""
    import numpy as np

    from recon.checkpoints import load_networks
    from research.diagnostics import flow_scores
    from recon.inference import Predictor

    networks, _ = load_networks(weights)
    pred = Predictor(networks, device=device, precision="fp32")
    of, zero = [], []
    for gt in pairs:
        s = flow_scores(pred.flow(gt["source"], gt["target"]), gt)
        of.append(s["of_epe_px"])
        zero.append(s["zero_flow_epe_px"])
    of_mean, zero_mean = float(np.concatenate(of).mean()), float(np.concatenate(zero).mean())
    return {"epe_px": of_mean, "zero_flow_epe_px": zero_mean, "ratio": of_mean / max(zero_mean, 1e-12),
            "n_pairs": int(sum(len(x) for x in of))}


def _checkpoint_step(path: Path) -> int:
    from recon.checkpoints import safe_load

    return int(safe_load(path)["train_state"]["global_step"]) if path.is_file() else 0


def ensure_ofnet(out: Path, lighting: str, setting: Setting, specs: Specs, device: str, threads: int | None,
                 progress: bool) -> Path:
    """The lighting set's shared stage-one OFNet (``_ofnet/ofnet.ckpt``), trained first if needed:
    in chunks of ``flow_check_every`` steps (``train(stop_after=...)``, resumed exactly), its EPE on
    the flow-check pairs after each, until ``flow_target_ratio`` is met or the stage ends at its cap.
    ``state.json``: the curve, steps, seconds, whether the target was reached, the held-out EPE."""
    from pipelines.train import FINAL, LATEST
    from recon.checkpoints import load_networks, save_checkpoint
    from research.diagnostics import read_pairs
    from recon.io import write_json_atomic

    rd = ofnet_dir(out, lighting)
    ckpt, state_path = rd / OFNET_CKPT, rd / "state.json"
    state = _read_json(state_path, {"preset": f"configs/{FLOW_PRESET}.yaml", "seed": setting.flow_seed,
                                    "train_invocations": 0, "train_seconds": 0.0, "curve": []})
    if ckpt.is_file() and "held_out" in state:
        return ckpt
    rd.mkdir(parents=True, exist_ok=True)
    data = out / "data"
    if not ckpt.is_file():
        state["train_invocations"] += 1
        cfg = variant_config(load_preset(FLOW_PRESET), setting, specs.train, data, device, threads, setting.flow_seed)
        checks = [read_pairs(data / s) for s in specs.check]
        tdir, every, target = rd / "train", setting.flow_check_every, setting.flow_target_ratio
        step = _checkpoint_step(tdir / LATEST)
        while True:
            info = train_run(cfg, rd, progress, stop_after=(step // every + 1) * every)
            step = info["steps"]
            state["train_seconds"] += info["seconds"]
            weights = tdir / (LATEST if info["stopped_early"] else FINAL)
            point = {"step": step, **flow_epe(weights, checks, device), "train_seconds": state["train_seconds"]}
            if not state["curve"] or state["curve"][-1]["step"] != step:
                state["curve"].append(point)
            reached = target is not None and point["ratio"] <= target
            state.update(steps=step, reached_target=reached, target_ratio=target, max_steps=setting.flow_max_steps,
                         check_every=every, check_sequences=specs.check, mask="GT-visible pixels")
            write_json_atomic(state_path, state)
            if reached or not info["stopped_early"]:
                break
        networks, meta = load_networks(weights)
        save_checkpoint(ckpt, networks, meta.get("config") or {}, step=step)
    state["held_out"] = flow_epe(ckpt, [read_pairs(data / s) for s in specs.test], device)
    write_json_atomic(state_path, state)
    return ckpt


def compose_init(warmup: Path, ofnet: Path, dst: Path) -> Path:
    """One init checkpoint: DepthNet + PoseNet of ``warmup``, OFNet of ``ofnet`` (both project
    checkpoints of the same network sizes), written atomically to ``dst``."""
    from recon.checkpoints import load_networks, save_checkpoint

    nets, _ = load_networks(ofnet)
    warm, _ = load_networks(warmup)
    for name in ("depth", "pose"):
        getattr(nets, name).load_state_dict(getattr(warm, name).state_dict(), strict=True)
    return save_checkpoint(dst, nets, {}, composed_from={"depth": warmup.name, "pose": warmup.name, "of": ofnet.name})


def variant_init(out: Path, lighting: str, variant: str, seed: int, setting: Setting, specs: Specs, device: str,
                 threads: int | None, progress: bool) -> Init | None:
    """Where a variant's run starts: the seed's warm-up (DepthNet + PoseNet) and, for a preset with
    an OFNet stage, the shared OFNet (composed into one checkpoint); None = the preset's own init."""
    warm = ensure_warmup(out, lighting, seed, setting, specs, device, threads, progress)
    if not has_flow_stage(load_preset(VARIANTS[variant][0])):
        return Init(warm, ("depth", "pose")) if warm is not None else None
    ofnet = ensure_ofnet(out, lighting, setting, specs, device, threads, progress)
    if warm is None:
        return Init(ofnet, ("of",))
    dst = warmup_dir(out, lighting, seed) / INIT_CKPT
    if not dst.is_file():
        compose_init(warm, ofnet, dst)
    return Init(dst, ("depth", "pose", "of"))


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


def intermediate_diagnostics(pred, folders: list[Path], motion: bool = True) -> dict:
    """Means over the held-out pairs of ``research.diagnostics.network_scores`` (PoseNet's rotation and
    translation against the GT motion unless ``motion`` is False; OFNet EPE and zero flow's, V's
    IoU, AFNet C's correlation with the GT brightness change) plus ``n_pairs``; {} with nothing to score."""
    import numpy as np

    from research.diagnostics import network_scores, read_pairs

    scores: dict[str, list] = {}
    for folder in folders:
        for k, v in network_scores(pred, read_pairs(folder), motion=motion).items():
            scores.setdefault(k, []).append(v)
    if not scores:
        return {}
    cat = {k: np.concatenate(v) for k, v in scores.items()}
    return {**{k: float(v.mean()) for k, v in cat.items()}, "n_pairs": int(len(next(iter(cat.values()))))}


def evaluate_run(weights: Path, test_specs: list[str], data_root: Path, setting: Setting, device: str,
                 sample_png: Path | None = None, posenet_trained: bool = True) -> dict:
    """Depth and pose metrics of one trained run on the held-out sequences: summaries (mean, CI95)
    of the Table 2 metrics over frames and of ``ate_snippet`` (mm) / ``re_snippet`` (radians) over
    the reference's pose windows, the per-frame and per-snippet rows, and the ``diagnostics``
    (PoseNet's among them only where ``posenet_trained``: a GT-motion run's is the warm-up's)."""
    from recon import metrics as M
    from recon.checkpoints import load_networks
    from recon.data import open_sequence
    from recon.inference import Predictor
    from recon.stats import summarize

    from research.samples import write_sample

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
            "per_snippet": per_snippet,
            "diagnostics": intermediate_diagnostics(pred, [data_root / s for s in test_specs], motion=posenet_trained)}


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
    test = specs_of(setting, lighting).test
    have_data = all((out / "data" / s / "sequence.json").is_file() for s in test)
    if cache.is_file():
        ref = json.loads(cache.read_text())
        if "per_scene" in ref or not have_data:  # older caches lack the per-scene means
            return ref
    if not have_data:
        return None
    ev = DepthEvaluator(DepthProtocol(max_depth=MAX_DEPTH_MM), label="constant depth")
    abs_rel_by_scene: dict[str, list[float]] = {}
    for spec in test:
        seq = open_sequence(spec, out / "data")
        n0 = len(ev.rows)
        for i in range(len(seq)):
            gt = seq.frame(i, size=(setting.width, setting.height)).depth
            ev.add(i, np.ones_like(gt), gt)  # frames without valid GT are skipped
        abs_rel_by_scene.setdefault(scene_of(spec), []).extend(r.metrics["abs_rel"] for r in ev.rows[n0:])
    if not ev.rows:
        return None
    ref = {"depth": {k: summarize([r.metrics[k] for r in ev.rows]) for k in M.DEPTH_METRICS}, "n_frames": ev.n_frames,
           "per_scene": {sc: float(np.mean(v)) for sc, v in abs_rel_by_scene.items()}}
    write_json_atomic(cache, ref)
    return ref


# --------------------------------------------------------------------------- one run, cached
def run_dir_of(out: Path, lighting: str, variant: str, seed: int) -> Path:
    return out / "runs" / lighting / variant / f"seed{seed}"


def final_checkpoint(run_dir: Path) -> Path:
    """A run's (or warm-up's) trained networks: there once its training finished."""
    return run_dir / "train" / "final.ckpt"


def trained_checkpoint(out: Path, lighting: str, variant: str, seed: int) -> Path | None:
    """The run's ``final_checkpoint``, or None while it is not trained."""
    ckpt = final_checkpoint(run_dir_of(out, lighting, variant, seed))
    return ckpt if ckpt.is_file() else None


def run_config(out: Path, variant: str, seed: int, setting: Setting, specs: Specs, device: str,
               threads: int | None, init: Init | None):
    """A variant's ``TrainConfig`` for one seed, starting from ``init`` (``variant_init``)."""
    preset = load_preset(VARIANTS[variant][0])
    return variant_config(preset, setting, specs.train, out / "data", device, threads, seed, init,
                          shared_flow=has_flow_stage(preset))


def _train_cached(out: Path, rd: Path, lighting: str, variant: str, seed: int, setting: Setting, specs: Specs,
                  device: str, threads: int | None, progress: bool) -> tuple[dict, Init | None]:
    """(``rd/state.json``, the run's init) after training/resuming the run unless its ``final.ckpt`` exists."""
    from recon.io import write_json_atomic

    state_path = rd / "state.json"
    state = _read_json(state_path, {"train_invocations": 0})
    init = variant_init(out, lighting, variant, seed, setting, specs, device, threads, progress)
    if not final_checkpoint(rd).is_file():
        state["train_invocations"] += 1
        write_json_atomic(state_path, state)
        cfg = run_config(out, variant, seed, setting, specs, device, threads, init)
        info = train_run(cfg, rd, progress)
        state.setdefault("train_seconds", 0.0)
        state["train_seconds"] += info["seconds"]
        state.update(steps=info["steps"], last_losses=info["last_losses"],
                     trained_on=sorted({*state.get("trained_on", []), machine_label()}))
        write_json_atomic(state_path, state)
    return state, init


def ensure_run(out: Path, lighting: str, variant: str, seed: int, setting: Setting, specs: Specs, device: str,
               threads: int | None, progress: bool) -> dict:
    """The cached ``eval.json`` of a run, training/resuming and evaluating it first if needed."""
    from recon.io import write_json_atomic

    rd = run_dir_of(out, lighting, variant, seed)
    cache = rd / "eval.json"
    if cache.is_file():
        return json.loads(cache.read_text())
    rd.mkdir(parents=True, exist_ok=True)
    state, init = _train_cached(out, rd, lighting, variant, seed, setting, specs, device, threads, progress)
    t0 = time.time()
    ev = evaluate_run(final_checkpoint(rd), specs.test, out / "data", setting, device,
                      sample_png=rd / "sample.png",
                      posenet_trained=load_preset(VARIANTS[variant][0]).method.motion != "oracle")
    start = None if init is None else {"weights": os.path.relpath(init.weights, out), "networks": list(init.networks)}
    record = {"lighting": lighting, "variant": variant, "seed": seed, "preset": f"configs/{VARIANTS[variant][0]}.yaml",
              "setting": setting.name, "init": start, "train_invocations": state["train_invocations"],
              "train_seconds": state.get("train_seconds"), "train_steps": state.get("steps"),
              "trained_on": state.get("trained_on"),
              "last_losses": state.get("last_losses"), "eval_seconds": time.time() - t0,
              "evaluated_at": time.strftime("%Y-%m-%d %H:%M:%S"), "train_sequences": specs.train,
              "test_sequences": specs.test, **ev}
    write_json_atomic(cache, record)
    return record


def run_order(lightings: list[str], variants: list[str], seeds: list[int]) -> list[tuple[str, str, int]]:
    """(lighting, variant, seed): baseline, full and oracle of every lighting set and seed first (the
    claim, its control and its bound), then the other variants."""
    key = [v for v in KEY_VARIANTS if v in variants]
    first = [(lt, v, s) for lt in lightings for s in seeds for v in key]
    return first + [(lt, v, s) for lt in lightings for s in seeds for v in variants if v not in key]


def _task(task: tuple, out: Path, setting: Setting, device: str, threads: int | None, progress: bool) -> None:
    """One unit of ``run_all``: ("ofnet", lighting), ("warmup", lighting, seed) or ("run", lighting, variant, seed)."""
    if threads:
        import torch

        torch.set_num_threads(threads)
    kind, lighting, *rest = task
    specs = specs_of(setting, lighting)
    if kind == "ofnet":
        ensure_ofnet(out, lighting, setting, specs, device, threads, progress)
    elif kind == "warmup":
        ensure_warmup(out, lighting, rest[0], setting, specs, device, threads, progress)
    else:
        ensure_run(out, lighting, rest[0], rest[1], setting, specs, device, threads, progress)


def exit_with_parent(parent_pid: int, poll_s: float = 1.0) -> None:
    """Worker initializer: a daemon thread ends this process once ``parent_pid`` is no longer its
    parent. A killed ``research/scripts/ablation.py`` (SIGTERM/SIGKILL run no cleanup) otherwise leaves
    its workers training on into the run folders, unseen."""
    import threading

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def run_all(out: Path, setting: Setting, lightings: list[str], variants: list[str], seeds: list[int], device: str,
            threads: int | None, progress: bool, jobs: int = 1) -> None:
    """Train and evaluate every missing (lighting, variant, seed) run, in ``run_order``. ``jobs`` > 1:
    that many worker processes (``threads`` torch threads each), the shared stages first, then the runs."""
    import sys

    from tqdm import tqdm

    for lighting in lightings:
        ensure_data(setting, lighting, out / "data")
    runs = [("run", lt, v, s) for lt, v, s in run_order(lightings, variants, seeds)]
    if jobs <= 1:
        bar = tqdm(runs, desc="ablation runs", unit="run", disable=not progress, file=sys.stderr)
        for task in bar:
            bar.set_postfix_str(f"{task[1]}/{task[2]}/seed{task[3]}")
            _task(task, out, setting, device, threads, progress)
        return
    import functools
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    shared = ([("ofnet", lt) for lt in lightings] if flow_variants(variants) else []) + \
        ([("warmup", lt, s) for lt in lightings for s in seeds] if setting.warmup_steps else [])
    work = functools.partial(_task, out=out, setting=setting, device=device, threads=threads, progress=False)
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                             initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        for phase, tasks in (("shared stages", shared), ("ablation runs", runs)):
            futures = [pool.submit(work, t) for t in tasks]
            for f in tqdm(futures, desc=phase, unit="task", disable=not progress, file=sys.stderr):
                f.result()  # re-raises a worker's error (ReconError included)
            if phase == "shared stages":  # compose the init checkpoints once, here (cheap, cached)
                for lt in lightings:
                    for s in seeds:
                        for v in variants:
                            variant_init(out, lt, v, s, setting, specs_of(setting, lt), device, threads, False)


# --------------------------------------------------------------------------- tables
SEED_METRICS = (("depth", "abs_rel"), ("depth", "sq_rel"), ("depth", "rmse"), ("depth", "rmse_log"),
                ("depth", "a1"), ("pose", "ate_snippet"))


def seed_summary(by_seed: dict[int, dict]) -> dict:
    """metric -> ``summarize`` of the runs' means over held-out frames (snippets for pose), one value
    per seed (mean, and the 95% t-interval over seeds), plus ``per_seed`` {seed: mean}."""
    from recon.stats import summarize

    out = {}
    for group, metric in SEED_METRICS:
        per_seed = {s: rec[group][metric]["mean"] for s, rec in sorted(by_seed.items())}
        out[metric] = {**summarize(list(per_seed.values())), "per_seed": per_seed}
    return out


def frame_values(by_seed: dict[int, dict], metric: str = "abs_rel") -> dict[tuple, float]:
    """(seed, sequence, frame) -> the metric of that held-out frame in that seed's run."""
    return {(s, r["sequence"], r["frame"]): r[metric] for s, rec in by_seed.items() for r in rec["per_frame"]}


def reference_of(variant: str) -> str:
    """The variant a row is compared with (``REFERENCES``; the baseline by default)."""
    return REFERENCES.get(variant, "baseline")


def compare_to_baseline(runs: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """variant -> its per-frame Abs Rel against its reference's (``reference_of``: the baseline, or
    for a GT-motion row the GT-motion baseline), paired by (seed, frame): the same training seed and
    the same held-out frame (``recon.stats.paired_by_key``), ``seed_t_test_p``: the paired t-test of
    the seed means (seeds both have), and ``against``: the reference's name."""
    from recon.stats import paired_by_key, paired_tests

    out = {}
    for v, by_seed in runs.items():
        ref = reference_of(v)
        base = runs.get(ref)
        if v == ref or not base:
            continue
        a, b = frame_values(by_seed), frame_values(base)
        if not set(a) & set(b):
            continue
        seeds = sorted(set(by_seed) & set(base))
        seed_p = paired_tests([by_seed[s]["depth"]["abs_rel"]["mean"] for s in seeds],
                              [base[s]["depth"]["abs_rel"]["mean"] for s in seeds])["t_test_p"]
        out[v] = {**paired_by_key(a, b), "seed_t_test_p": seed_p, "seeds": seeds, "against": ref}
    return out


def scene_of(sequence: str) -> str:
    """The scene of a held-out sequence spec (``sequence_name``: ``synthetic/<lighting>-<scene>-s<seed>``)."""
    return Path(sequence).name.split("-")[1]


def scene_breakdown(runs: dict[str, dict[int, dict]], reference: dict | None) -> dict[str, dict]:
    """scene -> {"variants": {variant: Abs Rel over that scene's held-out frames: ``mean`` over
    seeds of each seed's mean, ``per_seed``, and against the baseline (pairs = same seed and frame,
    ``recon.stats.paired_by_key``) ``rel_change`` / ``t_test_p`` / ``wilcoxon_p``}, "constant": the
    constant depth map's mean there (None if the reference has no per-scene entry)}.

    The scenes differ several-fold in difficulty (e.g. colon vs abdomen), so the pooled mean can
    hide a change that holds in one scene: this is the same comparison within each."""
    import numpy as np

    from recon.stats import paired_by_key

    def scene_values(by_seed: dict[int, dict], scene: str) -> dict[tuple, float]:
        return {k: v for k, v in frame_values(by_seed).items() if scene_of(k[1]) == scene}

    scenes = sorted({scene_of(r["sequence"]) for by_seed in runs.values() for rec in by_seed.values()
                     for r in rec["per_frame"]})
    out = {}
    for scene in scenes:
        variants = {}
        for v, by_seed in runs.items():
            ref = reference_of(v)
            base = scene_values(runs[ref], scene) if ref in runs else {}
            vals = scene_values(by_seed, scene)
            per_seed = {s: float(np.mean([x for k, x in vals.items() if k[0] == s]))
                        for s in sorted(by_seed) if any(k[0] == s for k in vals)}
            row = {"mean": float(np.mean(list(per_seed.values()))), "per_seed": per_seed, "n_frames": len(vals)}
            if v != ref and set(vals) & set(base):
                c = paired_by_key(vals, base)
                row.update(rel_change=c["rel_change"], t_test_p=c["t_test_p"], wilcoxon_p=c["wilcoxon_p"])
            variants[v] = row
        const = ((reference or {}).get("per_scene") or {}).get(scene)
        out[scene] = {"variants": variants, "constant": const}
    return out


def claim_verdict(tables: dict[str, dict]) -> dict:
    """The issue's targets for the full model, and the oracle against the baseline, judged from the
    measured numbers (None where a run is missing)."""
    verdict: dict = {"severe": None, "endoscope": None, "constant": None, "oracle": {}, "oracle_gt_motion": {}}
    for lighting in LIGHTINGS + tuple(lt for lt in EXTRA_LIGHTINGS if lt in tables):
        compare = tables.get(lighting, {}).get("compare", {})
        # the oracle next to PoseNet (against the baseline), and with the GT motion (against the
        # GT-motion baseline): the calibration's bound once the motion is right
        for key, variant in (("oracle", "oracle_af"), ("oracle_gt_motion", "oracle_af_no_v_gt_motion")):
            oracle = compare.get(variant)
            if oracle is not None:
                verdict[key][lighting] = {"rel_change": oracle["rel_change"], "t_test_p": oracle["t_test_p"],
                                          "beats_baseline": bool(oracle["rel_change"] < 0 and oracle["t_test_p"] < ALPHA)}
        cmp = compare.get("full")
        if cmp is None:
            continue
        better = cmp["rel_change"] < 0 and cmp["t_test_p"] < ALPHA
        worse = cmp["rel_change"] > 0 and cmp["t_test_p"] < ALPHA
        if lighting in ("severe", "wet"):
            ok = cmp["rel_change"] <= -CLAIM_REDUCTION and cmp["t_test_p"] < ALPHA
        elif lighting == "endoscope":
            ok = better
        else:
            ok = not worse
        verdict[lighting] = {"holds": bool(ok), "rel_change": cmp["rel_change"], "t_test_p": cmp["t_test_p"],
                             "wilcoxon_p": cmp["wilcoxon_p"], "seed_t_test_p": cmp["seed_t_test_p"],
                             "significantly_better": bool(better), "significantly_worse": bool(worse)}
    return verdict


def ofnet_good_enough(state: dict) -> bool:
    """The issue's bar for the shared OFNet: its *held-out* EPE at most ``target_ratio`` x zero
    flow's. The stopping rule looks at the flow-check pairs only (the test set plays no part in
    when training stops); this judges the result on the held-out pairs, as every other score.
    Before the held-out EPE exists, whether the stopping rule's target was reached."""
    target = state.get("target_ratio")
    held = state.get("held_out")
    if target is None or held is None:
        return bool(state.get("reached_target", False))
    return held["ratio"] <= target


def gap_limit(table: dict, verdict: dict, lighting: str) -> str | None:
    """Which part limits the full model's gain under ``lighting``, from the numbers: ``none`` (the
    target holds), ``ofnet`` (the shared OFNet's held-out EPE missed its target, ``ofnet_good_enough``),
    ``posenet`` (the GT motion in place of PoseNet's lowers the baseline's Abs Rel by more than the
    claimed gain, significantly: depth error is then mostly PoseNet's), ``benchmark`` (even the oracle calibration does not beat the baseline), ``afnet`` (the oracle
    does, the full model does not), or None when a needed run is missing."""
    v, oracle, ofnet = verdict.get(lighting), verdict["oracle"].get(lighting), table.get("ofnet")
    if v is None:
        return None
    if v["holds"]:
        return "none"
    if ofnet is not None and not ofnet_good_enough(ofnet):
        return "ofnet"
    motion = table.get("compare", {}).get("baseline_gt_motion")
    if motion is not None and motion["rel_change"] <= -CLAIM_REDUCTION and motion["t_test_p"] < ALPHA:
        return "posenet"
    if oracle is None:
        return None
    return "afnet" if oracle["beats_baseline"] else "benchmark"


def load_eval(path: Path) -> dict:
    """A run's cached ``eval.json``; ReconError for one evaluated before the pose metric moved to
    ``recon.evaluation.pose_metrics`` (its ``pose.ate`` is the RMSE variant, not comparable)."""
    rec = json.loads(path.read_text())
    if "ate_snippet" not in rec.get("pose", {}):
        raise ReconError(f"{path}: evaluated with the old pose metric (pose.ate, RMSE per window); delete this "
                         f"eval.json and re-run the command to re-evaluate the run (its training is kept)")
    return rec


def build_tables(out: Path, lightings, variants, seeds, setting: Setting) -> dict:
    """Everything the report needs, from the cached eval.json / state.json files only."""
    tables, missing = {}, []
    for lighting in lightings:
        runs: dict[str, dict[int, dict]] = {}
        for v in variants:
            for s in seeds:
                cache = run_dir_of(out, lighting, v, s) / "eval.json"
                if cache.is_file():
                    runs.setdefault(v, {})[s] = load_eval(cache)
                else:
                    missing.append(f"{lighting}/{v}/seed{s}")
        warm = {s: _read_json(warmup_dir(out, lighting, s) / "state.json", {}) for s in seeds}
        ofnet_state = ofnet_dir(out, lighting) / "state.json"
        tables[lighting] = {"runs": runs, "summary": {v: seed_summary(r) for v, r in runs.items()},
                            "compare": compare_to_baseline(runs),
                            "diagnostics": {v: {s: rec.get("diagnostics") or {} for s, rec in r.items()}
                                            for v, r in runs.items()},
                            "ofnet": json.loads(ofnet_state.read_text()) if ofnet_state.is_file() else None,
                            "warmup": {s: w for s, w in warm.items() if w},
                            "reference": constant_depth_reference(out, lighting, setting)}
        tables[lighting]["scenes"] = scene_breakdown(runs, tables[lighting]["reference"]) if runs else {}
    verdict = claim_verdict(tables)
    verdict["limits"] = {lt: gap_limit(tables[lt], verdict, lt) for lt in lightings}
    return {"tables": tables, "missing": missing, "verdict": verdict, "seeds": list(seeds)}


SUMMARY_RUN_KEYS = ("depth", "pose", "n_frames", "n_snippets", "train_seconds", "train_steps", "eval_seconds",
                    "train_invocations", "diagnostics", "init", "trained_on")


def summary_json(result: dict, meta: dict) -> dict:
    """The small committed summary: meta, missing runs, verdict, per-variant seed summaries, shared
    stages and per-run summaries (no per-frame rows)."""
    return {"meta": meta, "missing": result["missing"], "verdict": result["verdict"], "seeds": result["seeds"],
            "tables": {lt: {"summary": t["summary"], "compare": t["compare"], "reference": t["reference"],
                            "scenes": t.get("scenes", {}),
                            "ofnet": t["ofnet"], "warmup": t["warmup"],
                            "runs": {v: {s: {k: r.get(k) for k in SUMMARY_RUN_KEYS} for s, r in by_seed.items()}
                                     for v, by_seed in t["runs"].items()}}
                       for lt, t in result["tables"].items()}}


def export_results(out: Path, dst: Path) -> list[Path]:
    """Copy what the tables are built from (``settings.json``, ``reference/*.json`` and every run's
    ``eval.json`` / ``state.json``, ~40 kB per run; no checkpoints, no data) into ``dst`` in the same
    layout, so ``--out dst --cached-only`` rebuilds the report. Returns the copied files."""
    if dst.resolve() == out.resolve():
        raise ReconError(f"--export {dst}: that is the --out folder itself; export into another folder")
    files = [out / "settings.json", *sorted((out / "reference").glob("*.json")),
             *sorted((out / "runs").glob("*/*/state.json")), *sorted((out / "runs").glob("*/*/*/state.json")),
             *sorted((out / "runs").glob("*/*/*/eval.json"))]
    copied = []
    for f in files:
        target = dst / f.relative_to(out)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, target)
        copied.append(target)
    # copies carry no useful times: keep this folder's wall time, one entry per exported sitting
    lightings = " ".join(sorted(p.name for p in (out / "runs").iterdir() if p.is_dir()))
    wall = json.loads((dst / WALL_JSON).read_text()) if (dst / WALL_JSON).is_file() else {}
    wall[lightings] = _span_seconds(out)
    (dst / WALL_JSON).write_text(json.dumps(wall, indent=1) + "\n")
    return copied + [dst / WALL_JSON]


WALL_JSON = "wall.json"  # an export's sittings: lightings -> seconds from settings.json to the last eval.json


def _span_seconds(out: Path) -> float:
    """Wall time of the runs in ``out``: from the ``settings.json`` write to the last ``eval.json``, or
    the sum of the sittings recorded in an export's ``wall.json``."""
    if (out / WALL_JSON).is_file():
        return float(sum(json.loads((out / WALL_JSON).read_text()).values()))
    stamps = [p.stat().st_mtime for p in (out / "runs").glob("*/*/*/eval.json")]
    return (max(stamps) - (out / "settings.json").stat().st_mtime) if stamps else 0.0


def cached_times(out: Path, result: dict) -> dict:
    """Seconds summed over the tabulated runs (training, evaluation) and the shared stages (OFNet
    per lighting set, warm-ups per lighting and seed), and ``span_seconds`` (``_span_seconds``: the
    wall time of the sittings)."""
    tabs = result["tables"].values()
    runs = [r for t in tabs for by_seed in t["runs"].values() for r in by_seed.values()]
    return {"train_seconds": sum(r.get("train_seconds") or 0.0 for r in runs),
            "eval_seconds": sum(r.get("eval_seconds") or 0.0 for r in runs),
            "ofnet_seconds": sum((t["ofnet"] or {}).get("train_seconds", 0.0) for t in tabs),
            "warmup_seconds": sum(w.get("train_seconds", 0.0) for t in tabs for w in t["warmup"].values()),
            "span_seconds": _span_seconds(out)}


def machine_label() -> str:
    """'<CPU model> (<n> cores)[, GPU <name>]': where a run trained (its state.json keeps every one,
    so a report built later, from an export or on another machine, names them)."""
    m = machine_info()
    return f"{m['cpu']} ({m['cpu_count']} cores)" + (f", GPU {m['gpu']}" if m["gpu"] else "")


def trained_on(result: dict) -> list[str]:
    """Every machine the tabulated runs recorded (``trained_on`` of their eval.json); [] for runs
    from before it was recorded."""
    return sorted({m for t in result["tables"].values() for by_seed in t["runs"].values()
                   for rec in by_seed.values() for m in (rec.get("trained_on") or [])})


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
