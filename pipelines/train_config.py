"""Typed training configuration: one nested dataclass per component, loaded from YAML.

    cfg = load_train_config("configs/af_stagewise.yaml", ["data.batch_size=4", "stages.1.epochs=2"])

A run is a list of *stages* (``stages``), each naming its objective and the networks it
updates; the paper's schedules and every ablation row are presets of this one structure
(``configs/*.yaml``), not separate trainers. Overrides are ``key.sub=value`` strings (values
parsed as YAML); list entries are addressed by index (``stages.0.max_steps=10``).

Switches (``method``) and the Table 5 / 6 rows they reproduce:

====================  ===========================================================
``use_af``            appearance module: AFNet predicts C, the target is refined
``appearance``        ``afnet`` (C from AFNet) or the name of a source registered in
                      ``pipelines.sources`` by a module the config's ``plugins`` lists
                      (needs ``use_af``; AFNet is then neither run nor trained, L_rs is off)
``motion``            ``posenet`` or a registered motion source (PoseNet not run nor trained)
``use_cm``            correspondence module: OFNet registers the source (AFNet input,
                      L_ax) and its backward flow gives the visibility mask V
``use_visibility``    mask the data term (and L_ax, L_rs) by V (Table 5 ID 8 off)
``use_rs``            residual-based smoothness of C (lambda_1)
``use_ax``            auxiliary loss: registered source vs refined target (lambda_2)
``use_es``            edge-aware smoothness of the disparity (lambda_3; ID 7 off)
``brightness``        ``none`` | ``d3vo``: per-image a, b from a small network (the
                      ``affine`` net, pseudo-Siamese input [source, target]) applied to
                      the warped and the registered source, ``a * I + b`` |
                      ``endosfm``: Endo-SfMLearner's analytic alignment -- each channel
                      of the warped (and registered) source is shifted and scaled to the
                      target's per-image mean and standard deviation (no parameters).
                      With ``use_af`` on, the affine step pre-aligns the registered
                      source before AFNet (the cascades, Table 6 IDs 7, 8).
====================  ===========================================================

Schedules (Table 7) and their optimiser *steps* (``stage_steps``). Every iteration runs a stage's
steps in order; in each step the networks it updates are in train mode and get gradients, every
other network is in eval mode (BatchNorm uses and keeps its running statistics), has
``requires_grad`` off and runs under ``torch.no_grad``. "Frozen" means exactly that, everywhere.

==========================  ==============================================================
stage-wise (ID 5, default)  stage 1: one step, ``flow`` objective, OFNet; stage 2: one step,
                            ``full``, DepthNet + PoseNet + AFNet (OFNet frozen)
OFNet-dagger (ID 4)         as stage-wise, stage 1 training OFNet and AFNet
joint (ID 2)                one step, ``full`` objective, all four networks together: OFNet
                            learns only through AFNet's input and L_ax (its coarse heads get
                            no gradient)
alternating (ID 3)          two steps, as the reference's end-to-end trainer: (1) OFNet alone
                            with the ``flow_refined`` objective (its ``compute_losses_0``: per
                            scale Phi between the OF-registered source and the *detached*
                            refined target, masked by V, + ``lambda_of`` x edge-aware flow
                            smoothness / 2^s), DepthNet, PoseNet, AFNet frozen; (2) DepthNet +
                            PoseNet + AFNet with the ``full`` objective, OFNet frozen
fine-tune (IDs 6, 7)        stage-wise, then a third stage ``joint`` or ``alternating`` as above
==========================  ==============================================================

Optimiser: Adam + StepLR per step (``optim``). The paper states betas (0.9, 0.99), the default
here and in ``af_stagewise.yaml``; the reference's trainers use Adam's defaults (0.9, 0.999), and
its end-to-end trainer a fixed OFNet learning rate of 1e-4 (``optim.network_lr: {of: 1.0e-4}``),
which ``alternating.yaml`` follows.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from nets import NetConfig
from pipelines import sources
from recon.config import apply_overrides, from_dict, load_yaml, to_dict
from recon.errors import ReconError
from recon.losses import LossWeights

NETWORK_NAMES = ("depth", "pose", "af", "of", "affine")


@dataclass
class DataConfig:
    """What to train and validate on."""

    train: list[str] = field(default_factory=list)
    """Training data: sequence specs for ``recon.data.open_sequence`` (``synthetic/train1``,
    ``scared/d1k1``, a folder) and/or split files (``*.txt``, lines ``dataset3/keyframe4 390 l``)."""
    val: list[str] = field(default_factory=list)
    """Validation sequences (specs); depth metrics are computed where they have GT depth."""
    data_root: str | None = None
    """Root for specs and split files; default ``$RECON_DATA`` or ``./data``."""
    width: int = 320
    """Network input width (pixels)."""
    height: int = 256
    """Network input height (pixels)."""
    frame_offsets: list[int] = field(default_factory=lambda: [0, -1, 1])
    """Snippet frame ids relative to the target (0 first)."""
    batch_size: int = 12
    """Snippets per optimiser step and per process (DDP: the global batch is this x world size)."""
    num_workers: int = 2
    """DataLoader worker processes (0 = load in the main process)."""
    augment: bool = True
    """Colour jitter + horizontal flip on the network inputs (losses see the raw frames)."""
    val_frames: int = 8
    """Frames per validation sequence (evenly spaced)."""
    mask: str = "none"
    """The training sequences' field of view: ``none`` (every pixel), ``auto`` (found from each
    sequence's frames, as ``recon run --mask auto``), or a PNG (nonzero = valid) for all of them;
    masked pixels are set to 0 and left out of every loss term."""
    intrinsics: Literal["calibration", "normalised"] = "calibration"
    """Camera of the training snippets: ``calibration`` = each sequence's own (SCARED:
    ``endoscope_calibration.yaml`` M1, else frame_data ``camera-calibration``; an error where a
    keyframe has neither), ``normalised`` = the reference's fx = 0.82 W, fy = 1.02 H, centre
    principal point, frames not undistorted (the paper presets). ``recon.training.dataset``."""


@dataclass
class MethodConfig:
    """Which modules and loss terms are on (the ablation switches; see the module docstring)."""

    use_af: bool = True
    """Appearance module (AFNet + brightness calibration of the target)."""
    use_cm: bool = True
    """Correspondence module (OFNet registration of the source + visibility mask)."""
    use_visibility: bool = True
    """Mask the data term by V (needs ``use_cm``)."""
    use_in_view_mask: bool = False
    """Also drop target pixels whose rigid warp lands outside the source image or behind its
    camera from the data term (not in the reference, whose border padding lets them pull the
    depth at the image edges; off in the paper presets)."""
    use_rs: bool = True
    """Residual-based smoothness loss L_rs on the appearance flow (needs ``use_af``)."""
    use_ax: bool = True
    """Auxiliary loss L_ax between the registered source and the refined target (needs ``use_cm``)."""
    use_es: bool = True
    """Edge-aware disparity smoothness L_es."""
    brightness: Literal["none", "d3vo", "endosfm"] = "none"
    """Affine brightness transformer: ``d3vo`` (learned a, b) or ``endosfm`` (mean/std matching)."""
    appearance: str = "afnet"
    """Where the appearance flow C of ``use_af`` comes from: ``afnet`` (the network) or a source
    registered in ``pipelines.sources`` (``AppearanceSource``) by a module of ``plugins``. Needs
    ``use_af`` and no ``brightness`` step; AFNet is neither built for it nor trained, and L_rs
    (which only regularises AFNet) is skipped."""
    motion: str = "posenet"
    """Where the motion T_src_tgt of the data term comes from: ``posenet`` (the network) or a
    source registered in ``pipelines.sources`` (``MotionSource``) by a module of ``plugins``;
    PoseNet is then not run and cannot be trained."""


@dataclass
class StageConfig:
    """One training stage: its objective and the networks it updates."""

    name: str = "stage2"
    """Used in checkpoint file names and logs."""
    objective: Literal["flow", "full"] = "full"
    """``flow``: OFNet alone, the reference's stage one (per-pixel minimum over sources of Phi of
    the OF-registered source + flow smoothness weighted by ``losses.lambda_of``; no AF, no V), or
    with ``af`` in ``train`` the paper's OFNet-dagger (Table 7 ID 4: the registration compared with
    AFNet-calibrated targets, plus L_rs); ``full``: the depth/pose objective of ``method``."""
    train: list[str] = field(default_factory=lambda: ["depth", "pose", "af"])
    """Networks updated in this stage (of depth, pose, af, of, affine); the others are frozen:
    eval mode, no gradients, run under ``torch.no_grad``. With ``update: alternating`` each step
    freezes the networks it does not update in the same way."""
    update: Literal["joint", "alternating"] = "joint"
    """``joint``: all of ``train`` in one step of ``objective``. ``alternating`` (Table 7 ID 3; needs
    ``objective: full`` and ``of`` in ``train``): each iteration first updates OFNet alone with the
    reference end-to-end trainer's OF objective (``flow_refined``), the others frozen, then the
    rest of ``train`` with the full objective, OFNet frozen (see the module docstring)."""
    epochs: int = 20
    """Epochs of this stage."""
    max_steps: int | None = None
    """Stop the stage after this many optimiser iterations (small runs, tests); None = all epochs."""
    method: dict[str, Any] = field(default_factory=dict)
    """``method`` switches changed for this stage only, e.g. a baseline warm-up of DepthNet and
    PoseNet before the AF stages: ``{use_af: false, use_cm: false, use_visibility: false,
    use_rs: false, use_ax: false}``. Empty = the run's ``method``."""


@dataclass
class OptimConfig:
    """Adam + StepLR, fresh for every stage (as the reference trains its stages); one optimiser
    per step of an alternating stage."""

    lr: float = 1e-4
    """Initial learning rate of every network not in ``network_lr``."""
    network_lr: dict[str, float] = field(default_factory=dict)
    """Initial learning rates of single networks, overriding ``lr``, e.g. ``{of: 1.0e-4}`` (the
    reference end-to-end trainer's fixed OFNet rate, whatever its ``--learning_rate``); decayed
    by the same StepLR schedule. Empty = ``lr`` for all (the paper)."""
    betas: list[float] = field(default_factory=lambda: [0.9, 0.99])
    """Adam's (beta1, beta2): the paper's (0.9, 0.99) by default; the reference's trainers use
    Adam's defaults (0.9, 0.999)."""
    weight_decay: float = 0.0
    lr_step_epochs: int = 10
    """Multiply the learning rate by ``lr_gamma`` every this many epochs."""
    lr_gamma: float = 0.1
    grad_clip: float | None = None
    """Clip the global gradient norm (None = off, as the reference)."""


@dataclass
class InitConfig:
    """How the networks start."""

    imagenet: Literal["none", "optional", "required"] = "optional"
    """ImageNet-initialised ResNet encoders: ``required`` fails without the weights file,
    ``optional`` trains from scratch with a warning, ``none`` never looks."""
    imagenet_weights: str | None = None
    """A torchvision-layout ResNet state dict (``resnet18-*.pth``); default: the torch hub cache."""
    weights: str | None = None
    """Then load these weights (a project checkpoint or a reference weights folder), e.g. the
    ``final.ckpt`` of a stage-1 run."""
    networks: list[str] | None = None
    """Which networks to take from ``weights`` (e.g. ``[of]``); None = all that both have."""


@dataclass
class CheckpointConfig:
    every_steps: int = 500
    """Write ``latest.ckpt`` every this many optimiser iterations (0 = only per epoch)."""
    per_epoch: bool = True
    """Also keep ``<stage>-epoch<NN>.ckpt`` after every epoch."""


@dataclass
class LogConfig:
    every_steps: int = 10
    """Append a record to ``metrics.jsonl`` every this many iterations."""
    val_every_steps: int = 0
    """Validate every this many iterations (0 = at the end of every epoch only)."""
    samples_every_steps: int = 0
    """Write sample PNGs (depth, AF, OF, V, refined) every this many iterations (0 = per epoch)."""
    progress: bool = True
    """tqdm progress bar (rank 0 only)."""


@dataclass
class DeviceConfig:
    device: Literal["auto", "cpu", "cuda", "mps"] = "auto"
    """``auto``: CUDA, else MPS, else CPU. Under torchrun each rank uses ``cuda:LOCAL_RANK``."""
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    """Autocast dtype of the networks (losses and geometry stay fp32). ``auto``: bf16 on CUDA
    GPUs and CPUs that support it (AMX / AVX512-BF16), else fp32."""
    channels_last: bool = True
    """NHWC memory format for the convolutions (faster with autocast on CPU and GPU)."""
    threads: int | None = None
    """torch intra-op threads on CPU (None = torch's default)."""
    compile_losses: bool = False
    """``torch.compile`` the photometric loss Phi (SSIM + L1): same values, ~3x faster loss on CPU
    (needs a C++ compiler; the first step compiles for about a minute; falls back to eager
    with a warning where compilation fails)."""
    compile_networks: bool = False
    """``torch.compile`` the sub-networks' forwards (and so their backward) in training
    (``pipelines.objective.CompiledNetworks``): same values to rounding; on a 2-core CPU it cut the
    stage-2 step's peak memory by ~18 % at the same speed (``benchmarks/results/train_speed.json``).
    Needs a C++ compiler; the first step compiles for minutes on a small CPU; falls back to eager
    with a warning where compilation fails. Validation and the saved networks stay eager."""


@dataclass
class DDPConfig:
    """Multi-process training, active when launched by ``torchrun`` (WORLD_SIZE > 1)."""

    backend: Literal["auto", "nccl", "gloo"] = "auto"
    """``auto``: nccl with CUDA, gloo otherwise."""
    find_unused_parameters: bool = False
    """Force DDP's search for parameters without gradient. It is on anyway where a stage's
    steps leave some of its parameters without one: ``joint`` / ``full`` stages training OFNet
    (its coarse heads) and every alternating stage (each step freezes part of the networks)."""


@dataclass
class TrainConfig:
    """A whole training run."""

    name: str = "train"
    plugins: list[str] = field(default_factory=list)
    """Modules imported before the config is checked, so that the appearance / motion sources they
    register (``pipelines.sources``) can be named in ``method``."""
    seed: int = 0
    """Seeds initialisation, data order (a permutation per epoch) and augmentation."""
    data: DataConfig = field(default_factory=DataConfig)
    nets: NetConfig = field(default_factory=NetConfig)
    """Architecture; its ``use_af`` / ``use_of`` / ``use_affine`` are derived from ``method`` and ``stages``."""
    method: MethodConfig = field(default_factory=MethodConfig)
    losses: LossWeights = field(default_factory=LossWeights)
    optim: OptimConfig = field(default_factory=OptimConfig)
    stages: list[StageConfig] = field(default_factory=lambda: [
        StageConfig(name="stage1", objective="flow", train=["of"]),
        StageConfig(name="stage2", objective="full", train=["depth", "pose", "af"]),
    ])
    init: InitConfig = field(default_factory=InitConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    log: LogConfig = field(default_factory=LogConfig)
    device: DeviceConfig = field(default_factory=DeviceConfig)
    ddp: DDPConfig = field(default_factory=DDPConfig)


# --------------------------------------------------------------------------- loading
def _apply_indexed_overrides(data: dict, overrides: list[str]) -> dict:
    """Like ``recon.config.apply_overrides``, plus ``stages.1.epochs=2`` indexing into lists."""
    plain = []
    for item in overrides:
        key, sep, value = item.partition("=")
        parts = key.strip().split(".")
        if not (sep and len(parts) >= 3 and parts[1].isdigit()):
            plain.append(item)
            continue
        if parts[0] not in data and parts[0] == "stages":
            data["stages"] = [dataclasses.asdict(s) for s in TrainConfig().stages]
        lst, idx = data.get(parts[0]), int(parts[1])
        if not isinstance(lst, list) or idx >= len(lst):
            raise ReconError(f"override '{item}': '{parts[0]}' has no entry {idx}")
        apply_overrides(lst[idx], [".".join(parts[2:]) + "=" + value])
    return apply_overrides(data, plain)


def load_train_config(path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """Defaults, then the YAML file (which may extend another with ``base:``), then overrides."""
    data = load_yaml(path) if path else {}
    _apply_indexed_overrides(data, list(overrides or []))
    if "flow_smoothness" in data:  # configs (and run folders) written before the stage-one fix
        raise ReconError("config: 'flow_smoothness' is gone (stage one now uses the reference's plain flow "
                         "smoothness); delete it, or set losses.lambda_of (default 0.001) instead")
    return resolve(from_dict(TrainConfig, data))


def stage_method(cfg: TrainConfig, stage: StageConfig) -> MethodConfig:
    """The method switches in force during ``stage``: ``cfg.method`` updated by ``stage.method``."""
    if not stage.method:
        return cfg.method
    return from_dict(MethodConfig, {**to_dict(cfg.method), **stage.method}, prefix=f"stages[{stage.name}].method.")


@dataclass(frozen=True)
class Step:
    """One optimiser step of a training iteration.

    key: the optimiser's name (``main``, or ``of`` / ``dpa`` in an alternating stage; checkpoints
    store optimiser states under it). objective: the ``TrainModel`` objective (``flow``,
    ``full``, ``flow_refined``). train: the networks this step updates -- train mode and
    gradients; every other network is frozen for the step (eval mode, no gradients).
    """

    key: str
    objective: str
    train: tuple[str, ...]


def stage_steps(stage: StageConfig) -> list[Step]:
    """The steps of one iteration of ``stage``, in order (the schedules of the module docstring)."""
    if stage.update == "alternating":
        rest = tuple(n for n in stage.train if n != "of")
        return [Step("of", "flow_refined", ("of",)), Step("dpa", stage.objective, rest)]
    return [Step("main", stage.objective, tuple(stage.train))]


@dataclass(frozen=True)
class StagePlan:
    """Everything one stage of a run needs, fixed before it starts (``stage_plans``); the training
    loop reads it and never changes it.

    index: the stage's position in ``cfg.stages`` (data order and checkpoints use it); name;
    objective: ``flow`` | ``full``; train: the networks the stage updates, in config order;
    method: the switches in force (``stage_method``, a copy); steps: the optimiser steps of one
    iteration (``stage_steps``); epochs, max_steps: the stage's length (``total_steps``); optim:
    Adam + StepLR settings, one optimiser per step (``step_param_groups``); find_unused_parameters:
    whether DDP must look for parameters left without gradient; frozen_untrained_of: the stage
    runs a frozen OFNet that no earlier stage trained (``train`` warns unless ``init.weights``).
    """

    index: int
    name: str
    objective: str
    train: tuple[str, ...]
    method: MethodConfig
    steps: tuple[Step, ...]
    epochs: int
    max_steps: int | None
    optim: OptimConfig
    find_unused_parameters: bool
    frozen_untrained_of: bool

    def total_steps(self, batches_per_epoch: int) -> int:
        """Iterations of the stage: its epochs of ``batches_per_epoch``, capped by ``max_steps``."""
        total = batches_per_epoch * self.epochs
        return total if self.max_steps is None else min(total, self.max_steps)


def stage_plans(cfg: TrainConfig) -> tuple[StagePlan, ...]:
    """The frozen plan of every stage of ``cfg`` (a resolved config: ``load_train_config``)."""
    plans = []
    for k, st in enumerate(cfg.stages):
        method = dataclasses.replace(stage_method(cfg, st))
        steps = tuple(stage_steps(st))
        # parameters left without gradient: OFNet's coarse heads in a full objective, and in an
        # alternating stage the networks each step freezes
        find_unused = (cfg.ddp.find_unused_parameters or len(steps) > 1
                       or (st.objective == "full" and "of" in st.train))
        untrained_of = (st.objective == "full" and method.use_cm and "of" not in st.train
                        and not any("of" in s.train for s in cfg.stages[:k]) and not cfg.init.weights)
        plans.append(StagePlan(index=k, name=st.name, objective=st.objective, train=tuple(st.train), method=method,
                               steps=steps, epochs=st.epochs, max_steps=st.max_steps, optim=cfg.optim,
                               find_unused_parameters=find_unused, frozen_untrained_of=untrained_of))
    return tuple(plans)


def step_param_groups(optim: OptimConfig, step: Step) -> list[tuple[float, tuple[str, ...]]]:
    """(initial learning rate, networks) per Adam parameter group of ``step``: one group per
    distinct rate (``optim.lr`` or ``optim.network_lr[name]``), in the order of ``step.train``; a
    single group when all share one rate (so optimiser states saved before ``network_lr`` still load)."""
    groups: dict[float, list[str]] = {}
    for name in step.train:
        groups.setdefault(optim.network_lr.get(name, optim.lr), []).append(name)
    return [(lr, tuple(names)) for lr, names in groups.items()]


def needs_networks(cfg: TrainConfig) -> set[str]:
    """The networks a run builds: those its stages train or its objectives use."""
    names: set[str] = set()
    for st in cfg.stages:
        m = stage_method(cfg, st)
        if st.objective == "flow":
            names.add("of")
        else:
            names.update({"depth", "pose"})
            if uses_afnet(m):
                names.add("af")
            if m.use_cm:
                names.add("of")
            if m.brightness == "d3vo":
                names.add("affine")
        names.update(st.train)
    return names


def uses_afnet(m: MethodConfig) -> bool:
    """Whether the full objective of ``m`` runs AFNet (``use_af`` with ``appearance: afnet``)."""
    return m.use_af and m.appearance == sources.NETWORK_APPEARANCE


def training_extras(cfg: TrainConfig) -> tuple:
    """The ``SampleExtra``s that the registered sources of ``cfg``'s stages read from the training
    data (none with the networks alone)."""
    extras = {}
    for source in _replacing_sources(cfg):
        extras.update({e.name: e for e in source.extras})
    return tuple(extras.values())


def needs_training_depth(cfg: TrainConfig) -> bool:
    """Whether a registered source of ``cfg``'s stages needs the targets' GT depth."""
    return any(source.needs_depth for source in _replacing_sources(cfg))


def _replacing_sources(cfg: TrainConfig) -> list:
    out = []
    for st in cfg.stages:
        m = stage_method(cfg, st)
        out += [s for s in (sources.appearance_source(m.appearance), sources.motion_source(m.motion)) if s is not None]
    return out


def _check_method(m: MethodConfig, where: str = "") -> None:
    """ReconError for switches that contradict each other (``where`` names the stage)."""
    sources.motion_source(m.motion)  # ReconError naming the choices for an unknown name
    if sources.appearance_source(m.appearance) is not None:
        a = f"method.appearance={m.appearance}"
        if not m.use_af:
            raise ReconError(f"config: {a} replaces AFNet's C and needs method.use_af; "
                             f"set method.use_af=true or method.appearance=afnet{where}")
        if m.brightness != "none":
            raise ReconError(f"config: {a} replaces the calibration against the raw source; an affine "
                             f"brightness step on top would correct twice; set method.brightness=none{where}")
        if m.use_rs:
            raise ReconError(f"config: method.use_rs regularises AFNet's C, which {a} replaces; "
                             f"set method.use_rs=false{where}")
    if m.use_visibility and not m.use_cm:
        raise ReconError("config: method.use_visibility needs method.use_cm (V comes from OFNet's backward flow); "
                         f"set method.use_visibility=false{where}")
    if m.use_ax and not m.use_cm:
        raise ReconError("config: method.use_ax needs method.use_cm (L_ax compares the OF-registered source); "
                         f"set method.use_ax=false{where}")
    if m.use_rs and not m.use_af:
        raise ReconError("config: method.use_rs needs method.use_af (L_rs smooths the appearance flow); "
                         f"set method.use_rs=false{where}")
    if m.use_ax and not (m.use_af or m.brightness != "none"):
        raise ReconError(f"config: method.use_ax needs a brightness model (use_af or brightness); set method.use_ax=false{where}")


def resolve(cfg: TrainConfig) -> TrainConfig:
    """Check the switches against each other and derive the network set; returns a new config."""
    if not cfg.stages:
        raise ReconError("config: 'stages' is empty; give at least one stage (see configs/af_stagewise.yaml)")
    if 0 not in cfg.data.frame_offsets or cfg.data.frame_offsets[0] != 0 or len(cfg.data.frame_offsets) < 2:
        raise ReconError(f"config: data.frame_offsets must start with 0 and name a source, got {cfg.data.frame_offsets}")
    sources.load_plugins(cfg.plugins)
    for st in cfg.stages:
        _check_method(stage_method(cfg, st), "" if not st.method else f" (in stage '{st.name}')")
    for st in cfg.stages:
        bad = [n for n in st.train if n not in NETWORK_NAMES]
        if bad:
            raise ReconError(f"config: stage '{st.name}' trains unknown network '{bad[0]}'; "
                             f"choose from {', '.join(NETWORK_NAMES)}")
        if not st.train:
            raise ReconError(f"config: stage '{st.name}' trains no network; list some in stages[].train")
        m = stage_method(cfg, st)
        if m.appearance != sources.NETWORK_APPEARANCE and "af" in st.train:
            raise ReconError(f"config: stage '{st.name}' trains 'af' but method.appearance={m.appearance} replaces "
                             "AFNet's output; drop 'af' from its train list")
        if m.motion != sources.NETWORK_MOTION and "pose" in st.train:
            raise ReconError(f"config: stage '{st.name}' trains 'pose' but method.motion={m.motion} replaces "
                             "PoseNet's motion; drop 'pose' from its train list")
        used_by_full = {"depth", "pose"} | ({"af"} if uses_afnet(m) else set()) | ({"of"} if m.use_cm else set()) \
            | ({"affine"} if m.brightness == "d3vo" else set())
        used = ({"of"} | ({"af"} if m.use_af else set())) if st.objective == "flow" else used_by_full
        unused = [n for n in st.train if n not in used]
        if unused:
            raise ReconError(f"config: stage '{st.name}' trains '{unused[0]}' but its objective "
                             f"'{st.objective}' with these method switches never uses it; drop it from train")
        if st.update == "alternating" and not ("of" in st.train and len(st.train) > 1):
            raise ReconError(f"config: stage '{st.name}': update=alternating needs 'of' and another network in train")
        if st.update == "alternating" and st.objective != "full":
            raise ReconError(f"config: stage '{st.name}': update=alternating alternates OFNet with the full "
                             f"objective's networks; set objective=full or update=joint")
        if st.epochs < 1:
            raise ReconError(f"config: stage '{st.name}': epochs must be >= 1, got {st.epochs}")
    names = needs_networks(cfg)
    nets = _derive_net_config(cfg.nets, names)
    return dataclasses.replace(cfg, nets=nets, optim=_check_optim(cfg.optim))


def _check_optim(o: OptimConfig) -> OptimConfig:
    """ReconError for unusable optimiser settings; ``network_lr`` values as floats."""
    if len(o.betas) != 2 or not all(0.0 <= b < 1.0 for b in o.betas):
        raise ReconError(f"config: optim.betas must be two numbers in [0, 1), e.g. [0.9, 0.999]; got {o.betas}")
    lrs = {}
    for name, value in o.network_lr.items():
        if name not in NETWORK_NAMES:
            raise ReconError(f"config: optim.network_lr names unknown network '{name}'; "
                             f"choose from {', '.join(NETWORK_NAMES)}")
        try:
            lrs[name] = float(value)
        except (TypeError, ValueError):
            lrs[name] = float("nan")
        if not lrs[name] > 0:
            raise ReconError(f"config: optim.network_lr.{name} must be a positive number, got {value!r}")
    return dataclasses.replace(o, network_lr=lrs)


def _derive_net_config(nets: NetConfig, names: set[str]) -> NetConfig:
    """Set NetConfig's optional-network flags to what the run uses."""
    kw = {}
    for flag, name in (("use_af", "af"), ("use_of", "of"), ("use_affine", "affine")):
        if hasattr(nets, flag):
            kw[flag] = name in names
    return dataclasses.replace(nets, **kw)
