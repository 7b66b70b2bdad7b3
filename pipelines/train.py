"""The one training loop: stages of a ``TrainConfig``, resumable, single- or multi-process.

    from pipelines.train import train
    from pipelines.train_config import load_train_config
    result = train(load_train_config("configs/af_stagewise.yaml", ["data.train=[synthetic/train1]"]), "runs/x")

Run directory (only rank 0 writes):

* ``config.yaml`` -- the resolved config (also stored inside every checkpoint);
* ``latest.ckpt`` -- every ``checkpoint.every_steps`` iterations and at every epoch end; with the
  optimiser, scheduler, RNG and data-order state (``train_state``), so ``--resume`` continues
  exactly where it stopped; ``<stage>-epoch<NN>.ckpt`` per epoch; ``final.ckpt`` (networks +
  config only) at the end. All written atomically (temp file + rename).
* ``data.json`` -- the training data: snippets, targets skipped for a missing neighbour frame
  (how many, why, examples; also printed once at the start), ``data.intrinsics`` and each
  sequence's intrinsics source;
* ``provenance.json`` -- recon's version, the git commit, the date (and the init weights' SHA-256);
* ``metrics.jsonl`` -- one JSON record per log step (losses, lr, samples/s) and per validation;
* ``samples/`` -- PNGs of depth, appearance flow, optical flow, V and the refined target.

Data order: epoch ``e`` of stage ``k`` visits the training snippets in a permutation seeded by
(seed, k, e), split across ranks like ``DistributedSampler``; the augmentation draws are seeded
per item by ``SnippetDataset`` from (seed, epoch, index). Resuming therefore only needs the
position within the epoch, which the checkpoint stores.

Distributed: launched by ``torchrun`` (WORLD_SIZE > 1) the loop initialises the process group
(nccl on CUDA, gloo otherwise), wraps the model in DistributedDataParallel, and each rank takes
every WORLD_SIZE-th index of the epoch's permutation. ``find_unused_parameters`` is turned on only
for stages where a step leaves trained parameters without gradient (OFNet trained inside the
full objective: its coarse heads feed only detached terms; alternating stages, whose steps
freeze part of the stage's networks).

Structure: a plan, a step function, and a loop that composes them.

* ``pipelines.train_config.stage_plans(cfg)``: one frozen ``StagePlan`` per stage -- the networks it
  trains, its objective and method switches, the optimiser steps of one iteration (``Step``: one
  for stage-wise and joint stages, OFNet then the others for alternating ones), its length, the
  optimiser settings and what DDP must know. Nothing in the loop changes a plan.
* ``train_step(model, batch, step, optimizer, scaler, ...) -> StepResult``: one optimiser step;
  ``_set_trainable`` puts the networks it updates in train mode with gradients and every other
  network in eval mode without gradients (one mechanism for every schedule), then forward,
  backward, update. ``train_iteration`` runs a plan's steps in order. The photometric error's
  implementation (eager or compiled, ``device.compile_losses``) and the networks' compiled forwards
  (``device.compile_networks``) are built once per run and handed to the stage's ``TrainModel``:
  no process-wide switch.
* ``train``: sets the run up (``_open_session``), runs ``_run_stage`` per plan (a ``TrainModel``
  per stage, epochs, per-iteration logging / checkpoints, epoch ends) and closes the run folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipelines.objective import CompiledNetworks, TrainModel
from pipelines.train_config import (StagePlan, Step, TrainConfig, load_train_config, needs_training_depth, stage_plans,
                                    step_param_groups, training_extras)
from recon import losses as L
from recon import validate as V
from recon.checkpoints import init_from_imagenet, safe_load, save_checkpoint
from recon.config import save_config, to_dict
from recon.errors import ReconError
from recon.evaluation import DepthEvaluator, DepthProtocol
from recon.fov import resize_mask, resolve_fov
from recon.inference import PRECISION_DTYPES, resolve_precision
from recon.io import DEFAULT_TAIL, WriteError, remove_stale_temps, write_atomic, write_image, write_json_atomic, write_text_atomic
from recon.io import writing as _writing
from recon.lock import MARKER, FolderLock, claim_output, output_entries
from recon.progress import progress_bar
from recon.provenance import provenance
from recon.training.batch import collate
from recon.training.dataset import SnippetDataset, data_report, skip_notice, use_training_intrinsics
from recon.validate import output_folder
from recon.data import open_sequence
from nets import Networks

LATEST = "latest.ckpt"
FINAL = "final.ckpt"
METRICS = "metrics.jsonl"
DATA_REPORT = "data.json"
PROVENANCE = "provenance.json"


# --------------------------------------------------------------------------- results / state
@dataclass
class TrainResult:
    """What ``train`` returns (serialisable with ``to_dict``)."""
    run_dir: str | None
    final_checkpoint: str | None
    global_step: int
    last_losses: dict[str, float] = field(default_factory=dict)
    last_val: dict[str, float] | None = None
    seconds: float = 0.0
    stopped_early: bool = False
    data: dict = field(default_factory=dict)
    """The training data's account (``data.json``): snippets, skipped targets and why, intrinsics."""
    notices: list[str] = field(default_factory=list)
    """``NOTICE: ...`` lines for the user (skipped targets, a lock taken over, what --overwrite replaced)."""
    networks: object = field(default=None, repr=False, compare=False)
    """The trained ``nets.Networks`` (eval mode), for notebooks and tests; not serialised."""
    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "networks"}


@dataclass
class TrainState:
    """Where a run is: stage index, epoch within the stage, batches done in that epoch."""
    stage: int = 0
    epoch: int = 0
    batch: int = 0
    stage_step: int = 0
    global_step: int = 0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# --------------------------------------------------------------------------- distributed
@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def init_distributed(cfg: TrainConfig, device_type: str) -> Dist:
    """Join the process group when launched by torchrun / a spawner (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    backend = cfg.ddp.backend
    if backend == "auto":
        backend = "nccl" if device_type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, rank=rank, world_size=world)
    return Dist(rank=rank, world=world, local_rank=local)


def _broadcast_buffers(networks, d: Dist) -> None:
    """Give every rank rank 0's buffers (BatchNorm statistics): DDP syncs them at the start of
    each forward, so after the last one the ranks' local updates differ."""
    if not d.active:
        return
    import torch.distributed as dist

    for buf in networks.buffers():
        dist.broadcast(buf.data, src=0)


def _all_reduce_mean(value: torch.Tensor, d: Dist) -> torch.Tensor:
    if not d.active:
        return value
    import torch.distributed as dist

    value = value.detach().clone()
    dist.all_reduce(value)
    return value / d.world


# --------------------------------------------------------------------------- devices
def select_device(kind: str, d: Dist) -> torch.device:
    """``auto``: CUDA (``cuda:LOCAL_RANK`` under torchrun), else MPS, else CPU."""
    if kind == "auto":
        if torch.cuda.is_available():
            kind = "cuda"
        elif getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            kind = "mps"
        else:
            kind = "cpu"
    if kind == "cuda":
        if not torch.cuda.is_available():
            raise ReconError("device.device=cuda: no CUDA device is available; use device.device=cpu or auto")
        torch.cuda.set_device(d.local_rank % torch.cuda.device_count())
        return torch.device("cuda", d.local_rank % torch.cuda.device_count())
    if kind == "mps":
        if not (getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()):
            raise ReconError("device.device=mps: MPS is not available; use device.device=cpu or auto")
        return torch.device("mps")
    return torch.device("cpu")


def select_precision(precision: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype for the networks, or None for fp32.

    The inference rule (``recon.inference.resolve_precision``) on CPU and CUDA; on MPS, which
    that rule does not know, ``auto`` stays fp32 and explicit choices are used as given. (fp16
    on CUDA also needs a GradScaler: ``train`` enables one for it.)
    """
    if device.type == "mps":
        name = "fp32" if precision == "auto" else precision
    else:
        name = resolve_precision(precision, device, option="device.precision")
    return None if name == "fp32" else PRECISION_DTYPES[name]


# --------------------------------------------------------------------------- data
class EpochBatches(torch.utils.data.Sampler):
    """Batches of (epoch, index) pairs: a seeded permutation per (stage, epoch), split over ranks,
    starting after ``start`` batches. Items carry their epoch so workers (also persistent ones)
    draw that epoch's augmentation."""

    def __init__(self, n: int, batch_size: int, seed: int, d: Dist):
        self.n, self.batch_size, self.seed, self.d = n, batch_size, seed, d
        self.stage, self.epoch, self.start = 0, 0, 0

    def set_position(self, stage: int, epoch: int, start: int) -> None:
        self.stage, self.epoch, self.start = stage, epoch, start

    def indices(self) -> list[int]:
        g = torch.Generator().manual_seed(int(np.random.SeedSequence([self.seed, self.stage, self.epoch])
                                              .generate_state(1)[0]))
        perm = torch.randperm(self.n, generator=g).tolist()
        per_rank = math.ceil(self.n / self.d.world)
        perm = (perm * (1 + per_rank * self.d.world // max(self.n, 1)))[: per_rank * self.d.world]  # pad by wrapping
        return perm[self.d.rank :: self.d.world]

    def batches_per_epoch(self) -> int:
        per_rank = math.ceil(self.n / self.d.world)
        return max(1, per_rank // self.batch_size)  # drop_last, but at least one (smaller) batch

    def __iter__(self):
        idx = self.indices()
        bs = min(self.batch_size, len(idx))
        for b in range(self.start, self.batches_per_epoch()):
            yield [(self.epoch, i) for i in idx[b * bs : (b + 1) * bs]]

    def __len__(self) -> int:
        return self.batches_per_epoch() - self.start


class _EpochItems(torch.utils.data.Dataset):
    """Dataset indexed by (epoch, index): sets the wrapped datasets' epoch before loading."""
    def __init__(self, parts: list):
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, key):
        epoch, index = key
        k = int(np.searchsorted(self.offsets, index, side="right") - 1)
        part = self.parts[k]
        part.set_epoch(epoch)
        return part[index - int(self.offsets[k])]


def build_train_dataset(cfg: TrainConfig) -> _EpochItems:
    """The training snippets of ``cfg.data`` (camera: ``data.intrinsics``); ``.report`` is the
    account of targets and skipped targets (``recon.training.dataset.data_report``)."""

    dc = cfg.data
    if not dc.train:
        raise ReconError("config: data.train is empty; give sequences or split files, e.g. "
                         "data.train=[synthetic/train1] (make them with `recon synth`)")
    kw = dict(size=(dc.width, dc.height), frame_offsets=tuple(dc.frame_offsets), num_scales=4,
              augment=dc.augment, with_depth=needs_training_depth(cfg), seed=cfg.seed,
              extras=training_extras(cfg),  # what registered appearance / motion sources read
              masks=None if dc.mask == "none" else training_masks(dc.mask, (dc.width, dc.height)))
    parts, sequences = [], []
    for entry in dc.train:
        if entry.endswith(".txt"):
            path = Path(entry)
            if not path.is_file() and dc.data_root:
                path = Path(dc.data_root) / entry
            if not path.is_file():
                raise ReconError(f"{entry}: split file not found; give a path to a split file (one "
                                 f"'dataset3/keyframe4 390 l' per line) or a sequence spec")
            parts.append(SnippetDataset.from_split(path, data_root=dc.data_root, intrinsics=dc.intrinsics, **kw))
        else:
            sequences.append(use_training_intrinsics(open_sequence(entry, dc.data_root), dc.intrinsics))
    if sequences:
        parts.append(SnippetDataset.from_sequences(sequences, **kw))
    items = _EpochItems(parts)
    items.report = data_report(parts, dc.intrinsics)
    return items


def training_masks(spec: str, size: tuple[int, int]):
    """data.mask -> a function sequence -> its field of view at the training ``size`` ((H, W)
    bool; ``recon.fov.resolve_fov``: ``auto`` detects it from the sequence's frames, else a PNG)."""

    def mask_of(seq):
        fov = resolve_fov(spec, seq)
        return None if fov.all_valid else resize_mask(fov.mask, size)

    return mask_of


def _report_data(report: dict, main: bool, notices: list[str]) -> None:
    """Note once per run (rank 0) how many training targets were skipped and why."""
    notice = skip_notice(report)
    if main and notice:
        notices.append(f"NOTICE: {notice} (details: {DATA_REPORT})")


def _collate(samples):
    return collate(samples)


# --------------------------------------------------------------------------- checkpoints
def _rng_state() -> dict:
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
        "python": [list(x) if isinstance(x, tuple) else x for x in random.getstate()],
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _save(path: Path, networks, cfg: TrainConfig, **extra) -> Path:
    return save_checkpoint(path, networks, to_dict(cfg), **extra)


def _full_state(state: TrainState, optimizers: dict, schedulers: dict, scaler) -> dict:
    extra = {"train_state": state.to_dict(), "rng": _rng_state(),
             "optimizers": {k: o.state_dict() for k, o in optimizers.items()},
             "schedulers": {k: s.state_dict() for k, s in schedulers.items()}}
    if scaler is not None and scaler.is_enabled():
        extra["scaler"] = scaler.state_dict()
    return extra


def load_network_states(path: str | Path) -> dict[str, torch.Tensor]:
    """A project checkpoint's weights as one flat dict ``{"<network>.<key>": tensor}``."""
    ckpt = safe_load(path)
    return {f"{net}.{k}": v for net, state in ckpt["networks"].items() for k, v in state.items()}


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop records written after the checkpoint being resumed (they will be redone)."""
    if not path.is_file():
        return

    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= step:
                keep.append(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
    write_text_atomic(path, "".join(k + "\n" for k in keep))


# --------------------------------------------------------------------------- stages
def _set_trainable(networks, trainable: set[str]) -> None:
    """Trained networks: train mode, gradients; the others: eval mode (BatchNorm statistics
    frozen too), no gradients. Called per stage (before a DDP wrapper sees the parameters) and
    before every optimiser step (``train_step``). Frozen networks also drop gradients left from an
    earlier step or stage, so no stale gradient survives into a step that does not update them."""
    for name, module in networks.present().items():
        on = name in trainable
        module.train(on)
        for p in module.parameters():
            p.requires_grad_(on)
            if not on:
                p.grad = None


def make_optimizers(plan: StagePlan, networks) -> tuple[dict, dict]:
    """One Adam + StepLR per step of ``plan`` (``plan.steps``), keyed by the step's key; parameter
    groups per ``step_param_groups`` (networks' parameters in the order of the step's names)."""
    o = plan.optim
    optimizers, schedulers = {}, {}
    for step in plan.steps:
        groups = [{"params": [p for name in names for p in getattr(networks, name).parameters()], "lr": lr}
                  for lr, names in step_param_groups(o, step)]
        opt = torch.optim.Adam(groups, lr=o.lr, betas=tuple(o.betas), weight_decay=o.weight_decay)
        optimizers[step.key] = opt
        schedulers[step.key] = torch.optim.lr_scheduler.StepLR(opt, step_size=o.lr_step_epochs, gamma=o.lr_gamma)
    return optimizers, schedulers


def _load_optimizers(ckpt: dict, optimizers: dict, schedulers: dict, scaler) -> None:
    """Optimiser, scheduler and scaler states of the checkpoint being resumed."""
    for key, o in optimizers.items():
        try:
            o.load_state_dict(ckpt["optimizers"][key])
        except (KeyError, ValueError) as exc:
            raise ReconError(f"resume: the checkpoint's optimiser state '{key}' does not fit this stage's "
                             f"networks ({exc}); resume without changing stages or optim.network_lr") from None
    for key, s in schedulers.items():
        s.load_state_dict(ckpt["schedulers"][key])
    if "scaler" in ckpt and scaler.is_enabled():
        scaler.load_state_dict(ckpt["scaler"])


def _init_networks(cfg: TrainConfig, d: Dist):
    """Seeded random init, then ImageNet encoders (``init.imagenet``), then ``init.weights``."""
    torch.manual_seed(cfg.seed)
    networks = Networks(cfg.nets)
    _init_imagenet(networks, cfg, d)
    if cfg.init.weights:
        from recon.checkpoints import load_networks

        src, _ = load_networks(cfg.init.weights)
        have = src.present()
        names = cfg.init.networks if cfg.init.networks is not None else [n for n in have if n in networks.present()]
        for name in names:
            if name not in have or getattr(networks, name, None) is None:
                raise ReconError(f"{cfg.init.weights}: init.networks names '{name}', which the checkpoint or this "
                                 f"run lacks (checkpoint has {', '.join(have)})")
            getattr(networks, name).load_state_dict(have[name].state_dict(), strict=True)
    return networks


def _init_imagenet(networks, cfg: TrainConfig, d: Dist) -> None:
    mode = cfg.init.imagenet
    if mode == "none":
        return
    if cfg.nets.width != 1.0:
        if mode == "required":
            raise ReconError(f"init.imagenet=required but nets.width={cfg.nets.width}: ImageNet weights exist only "
                             f"for width 1.0; set nets.width=1.0 or init.imagenet=none")
        if d.main:
            warnings.warn(f"nets.width={cfg.nets.width}: no ImageNet weights at this width; training from scratch",
                          stacklevel=3)
        return

    try:
        init_from_imagenet(networks, cfg.init.imagenet_weights)
    except ReconError as exc:
        if mode == "required":
            raise
        if d.main:
            warnings.warn(f"ImageNet weights unavailable ({exc}); training from scratch (init.imagenet=optional)",
                          stacklevel=3)


# --------------------------------------------------------------------------- validation & samples
def validate(networks, cfg: TrainConfig, device: torch.device, autocast) -> dict[str, float] | None:
    """Mean Table 2 depth metrics over ``data.val_frames`` frames of each validation sequence with
    GT depth (``recon.evaluation.DepthEvaluator``, the protocol of ``recon eval-depth --disp``:
    sigmoid disparity resized as disparity, then inverted; per-frame median scaling); None when
    there is none."""
    if not cfg.data.val:
        return None

    ev = DepthEvaluator(DepthProtocol(), pred_kind="sigmoid", label="validation")
    was_training = networks.depth.training
    networks.depth.eval()
    for spec in cfg.data.val:
        seq = open_sequence(spec, cfg.data.data_root)
        if not seq.has_depth:
            continue
        idx = np.unique(np.linspace(0, len(seq) - 1, max(1, cfg.data.val_frames)).round().astype(int))
        for i in idx:
            full = seq.frame(int(i), with_depth=True)
            small = seq.frame(int(i), size=(cfg.data.width, cfg.data.height))
            img = torch.from_numpy(np.ascontiguousarray(small.image)).permute(2, 0, 1)[None].to(device)
            with torch.no_grad(), autocast():
                disp = networks.depth(img).disp[0].float()
            ev.add(int(i), disp[0, 0].cpu().numpy(), full.depth)  # frames without valid GT are skipped
    networks.depth.train(was_training)
    return ev.means()


def save_samples(images: dict[str, torch.Tensor], out_dir: Path, step: int, tail: str = DEFAULT_TAIL) -> list[Path]:
    """First item of a batch's maps -> PNGs ``samples/step<N>_<name>.png`` (colour-mapped). A
    refused write is a ``recon.io.WriteError`` naming the file, its advice ending with ``tail``."""
    import cv2


    def to_u8(x: np.ndarray) -> np.ndarray:
        return (np.clip(x, 0, 1) * 255 + 0.5).astype(np.uint8)

    written = []
    for name, t in images.items():
        x = t[0].float().cpu().numpy()
        if name in ("disp", "depth"):
            v = x[0] if name == "disp" else 1.0 / np.maximum(x[0], 1e-6)
            v = (v - v.min()) / max(float(v.max() - v.min()), 1e-12)
            img = cv2.applyColorMap(to_u8(v), cv2.COLORMAP_MAGMA)
        elif name == "af":
            img = cv2.cvtColor(to_u8(np.abs(x).transpose(1, 2, 0) * 4.0), cv2.COLOR_RGB2BGR)  # |C| x 4 for visibility
        elif name == "flow":
            mag, ang = cv2.cartToPolar(x[0].astype(np.float32), x[1].astype(np.float32))
            hsv = np.zeros((*x.shape[1:], 3), np.uint8)
            hsv[..., 0] = (ang * 90 / np.pi).astype(np.uint8)
            hsv[..., 1] = 255
            hsv[..., 2] = to_u8(mag / max(float(mag.max()), 1e-6))
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
        elif name == "visibility":
            img = to_u8(x[0])
        else:
            img = cv2.cvtColor(to_u8(x.transpose(1, 2, 0)), cv2.COLOR_RGB2BGR)
        path = out_dir / f"step{step:08d}_{name}.png"
        with _writing(path, f"a sample image of step {step}", tail):
            write_atomic(path, lambda p, img=img: write_image(p, img))
        written.append(path)
    return written


# --------------------------------------------------------------------------- the loop
def prepare_run(config: str | Path | None = None, overrides: list[str] | None = None,
                out: str | Path | None = None, resume: str | Path | None = None,
                overwrite: bool = False) -> tuple[TrainConfig, Path, bool]:
    """(config, run dir, resuming?) from CLI-style arguments. With ``resume`` the run's saved
    config is the base (``config`` is not allowed), updated by ``overrides``. A new run's folder
    is claimed by the overwrite policy (``claim_run_folder``) before anything is written."""
    if resume is not None:
        run_dir = Path(resume)
        if config is not None:
            raise ReconError("--resume continues a run with its saved config.yaml; drop --config "
                             "(key=value overrides are still applied)")
        if not (run_dir / "config.yaml").is_file() or not (run_dir / LATEST).is_file():
            raise ReconError(f"{run_dir}: not a resumable run (needs config.yaml and {LATEST}); "
                             f"pass the --out folder of an earlier `recon train`")
        cfg = check_train_config(load_train_config(run_dir / "config.yaml", overrides))
        output_folder("--resume", run_dir, create=False)
        return cfg, run_dir, True
    if config is None:
        raise ReconError("give --config CONFIG.yaml (see configs/) or --resume RUN_DIR")
    cfg = check_train_config(load_train_config(config, overrides))
    run_dir = Path(out) if out is not None else Path("runs") / f"{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    output_folder("--out", run_dir, create=False)  # nothing is written before the run starts
    claim_run_folder(run_dir, overwrite)
    return cfg, run_dir, False


def claim_run_folder(run_dir: Path, overwrite: bool, resuming: bool = False):
    """``recon.lock.claim_output`` for a run folder: an earlier run that can be resumed (its
    ``latest.ckpt``) is replaced only with ``overwrite``; resuming claims the run as it is."""
    resumable = (Path(run_dir) / LATEST).is_file()
    return claim_output(run_dir, "recon train", overwrite or resuming, legacy=(LATEST,),
                        replace_own=resuming or not resumable,
                        own_hint=f"it holds {LATEST}: continue it with --resume {run_dir}")


def _at_least(minimum: int):
    return lambda key, value: V.at_least(key, value, minimum)


# Numbers no data could make valid ({config key: check}); the messages name the key.
TRAIN_LIMITS = {
    "seed": _at_least(0), "data.width": _at_least(32), "data.height": _at_least(32),
    "data.batch_size": _at_least(1), "data.num_workers": _at_least(0), "data.val_frames": _at_least(1),
    "optim.lr": V.positive, "optim.weight_decay": V.non_negative, "optim.lr_step_epochs": _at_least(1),
    "optim.lr_gamma": V.positive, "optim.grad_clip": V.positive,
    "checkpoint.every_steps": _at_least(0), "log.every_steps": _at_least(1),
    "log.val_every_steps": _at_least(0), "log.samples_every_steps": _at_least(0), "device.threads": _at_least(1),
}


def check_train_config(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` if its numbers are usable (``TRAIN_LIMITS``, loss weights >= 0, every stage's
    max_steps >= 1), else ReconError naming the key (``config: data.batch_size -4: ...``)."""
    try:
        V.check_fields(cfg, TRAIN_LIMITS)
        for f in dataclasses.fields(cfg.losses):
            value = getattr(cfg.losses, f.name)
            if isinstance(value, float):
                V.non_negative(f"losses.{f.name}", value)
        for i, st in enumerate(cfg.stages):
            V.at_least(f"stages.{i}.max_steps", st.max_steps, 1)
    except ReconError as exc:
        raise ReconError(f"config: {exc}") from None
    return cfg


# --------------------------------------------------------------------------- one iteration
@dataclass
class StepResult:
    """losses: {term: scalar tensor} (an iteration's: the last step's terms, earlier steps' under
    ``<step key>_step/<term>``); images: sample maps (``StepOutput.images``; empty unless asked);
    value: the total loss averaged over ranks, NaN / inf when a step's is (no update was made)."""

    losses: dict[str, torch.Tensor]
    images: dict[str, torch.Tensor]
    value: float


def train_step(model, batch, step: Step, optimizer, scaler, grad_clip: float | None = None,
               with_images: bool = False, d: Dist = Dist()) -> StepResult:
    """One optimiser step: ``step.train`` in train mode with gradients, every other network frozen
    (``_set_trainable``); forward ``step.objective``; back-propagate and step ``optimizer``
    unless the total is not finite. model: a ``TrainModel`` or its DDP wrapper; optimizer: the
    one over ``step.train`` (``make_optimizers``). Reads and writes nothing but its arguments."""
    _set_trainable(getattr(model, "module", model).networks, set(step.train))
    optimizer.zero_grad(set_to_none=True)  # the other steps' networks are frozen: their grads are None
    out = model(batch, objective=step.objective, trainable=step.train, with_images=with_images)
    # the mean over ranks, so every rank sees a NaN and stops together (no rank left waiting)
    value = float(_all_reduce_mean(out["losses"]["total"].detach(), d))
    if math.isfinite(value):
        _backward_and_step(out["losses"]["total"], optimizer, scaler, grad_clip)
    return StepResult(out["losses"], out["images"], value)


def train_iteration(model, batch, plan: StagePlan, optimizers: dict, scaler, with_images: bool = False,
                    d: Dist = Dist()) -> StepResult:
    """The steps of ``plan.steps`` in order (joint: one update of every trained network;
    alternating: OFNet with its own objective, then the others), stopping at a non-finite total.
    Sample maps come from the last step."""
    losses: dict = {}
    result = StepResult(losses, {}, float("nan"))
    for i, step in enumerate(plan.steps):
        last = i == len(plan.steps) - 1
        r = train_step(model, batch, step, optimizers[step.key], scaler, plan.optim.grad_clip,
                       with_images and last, d)
        losses.update(r.losses if last else {f"{step.key}_step/{n}": v for n, v in r.losses.items()})
        result = StepResult(losses, r.images, r.value)
        if not math.isfinite(r.value):
            break  # the caller stops with a message
    return result


def _backward_and_step(total: torch.Tensor, opt, scaler, grad_clip: float | None) -> None:
    """Back-propagate ``total`` and step ``opt`` (gradient clipping per ``optim.grad_clip``)."""
    scaler.scale(total).backward()
    if grad_clip:
        scaler.unscale_(opt)
        params = [p for g in opt.param_groups for p in g["params"] if p.grad is not None]
        torch.nn.utils.clip_grad_norm_(params, grad_clip)
    scaler.step(opt)
    scaler.update()


# --------------------------------------------------------------------------- the run


def _provenance(cfg: TrainConfig, resume_step: int | None) -> dict:
    """What wrote this run (``provenance.json``; rewritten on resume, with the step resumed from)."""
    out = provenance(weights=cfg.init.weights) if cfg.init.weights else provenance()
    out["resumed_from_step"] = resume_step
    return out


class _RunFiles:
    """Rank 0's run folder for one ``train`` call: locked (``recon.lock.FolderLock``), stale temps removed,
    ``config.yaml`` and ``data.json`` written, ``metrics.jsonl`` truncated to the resumed step (or
    started afresh) and open for appending. ``close`` releases everything.

    A write the system refuses (a full disk) raises ``recon.io.WriteError`` naming the file; its
    advice says how to go on: ``--resume`` from ``latest.ckpt`` (which atomic writes leave intact)
    once there is one."""

    def __init__(self, run_dir: Path, cfg: TrainConfig, report: dict, resume_step: int | None,
                 overwrite: bool = False, notices: list[str] | None = None):
        output_folder("--out", run_dir)
        self.dir = run_dir
        self.latest_step = resume_step  # the step latest.ckpt holds (None: no checkpoint yet)
        self.lock = FolderLock(run_dir, "recon train").acquire()
        notices = notices if notices is not None else []
        if self.lock.notice():
            notices.append("NOTICE: " + self.lock.notice())
        self.metrics = None
        try:
            self.claim = claim_run_folder(run_dir, overwrite, resuming=resume_step is not None)  # locked
            # resuming keeps what the run did not write; a new run replaces it (only with overwrite)
            self.kept = {e for e in self.claim.replaced if not _is_run_file(e)} if resume_step is not None else set()
            if resume_step is None:
                self.claim.remove_replaced()
                if self.claim.notice():
                    notices.append("NOTICE: " + self.claim.notice())
            remove_stale_temps(run_dir)  # checkpoint temp files of a killed run (the lock says none is alive)
            with self.writing(run_dir / "config.yaml", "the run's config"):
                save_config(cfg, run_dir / "config.yaml")
            with self.writing(run_dir / DATA_REPORT, "the data report"):
                write_json_atomic(run_dir / DATA_REPORT, report)
            with self.writing(run_dir / PROVENANCE, "the provenance"):
                write_json_atomic(run_dir / PROVENANCE, _provenance(cfg, resume_step))
            with self.writing(run_dir / METRICS, "the metrics log"):
                if resume_step is not None:
                    _truncate_metrics(run_dir / METRICS, resume_step)
                else:  # records of a run killed before its first checkpoint: that run is being redone
                    (run_dir / METRICS).unlink(missing_ok=True)
                self.metrics = open(run_dir / METRICS, "a")
            self.mark()
        except BaseException:
            self.close()
            raise

    def tail(self) -> str:
        """How to go on after a refused write: resume from latest.ckpt, or (none yet) start elsewhere."""
        if self.latest_step is None:
            return DEFAULT_TAIL
        return f"and continue with --resume {self.dir.as_posix()}: {LATEST} (step {self.latest_step}) is intact"

    def writing(self, path: Path, what: str):
        """``recon.io.writing`` with this run's advice (``tail``)."""
        return _writing(path, what, self.tail())

    def log(self, record: dict) -> None:
        with self.writing(self.dir / METRICS, "the metrics log"):
            self.metrics.write(json.dumps(record) + "\n")
            self.metrics.flush()

    def save(self, name: str, networks, cfg: TrainConfig, **extra) -> str:
        step = extra.get("train_state", {}).get("global_step")
        with self.writing(self.dir / name, "the checkpoint" + (f" of step {step}" if step is not None else "")):
            path = str(_save(self.dir / name, networks, cfg, **extra))
        if name == LATEST:
            self.latest_step = step
        self.mark()
        return path

    def mark(self) -> None:
        """The folder's ``.recon-output`` marker: everything in it but what the run kept."""
        with self.writing(self.dir / MARKER, "the output marker"):
            self.claim.mark(set(output_entries(self.dir)) - self.kept)

    def save_samples(self, images: dict, step: int) -> None:
        save_samples(images, self.dir / "samples", step, self.tail())

    def close(self) -> None:
        """Release the folder. Quiet about write errors: after a refused write this is cleanup
        (the metrics were flushed record by record; only an already failed record can be pending)."""
        if self.metrics is not None:
            with contextlib.suppress(OSError):
                self.metrics.close()
        with contextlib.suppress(OSError):
            remove_stale_temps(self.dir)
        if hasattr(self, "kept"):
            with contextlib.suppress(WriteError):  # cleanup: the error to report is already on its way
                self.mark()
        self.lock.release()


def _is_run_file(name: str) -> bool:
    """Whether a name in a run folder is one ``recon train`` writes (its marker may predate it)."""
    return name in ("config.yaml", DATA_REPORT, PROVENANCE, METRICS, "samples") or name.endswith(".ckpt")


@dataclass
class _Session:
    """What one ``train`` call sets up once and every stage uses (nothing process-wide)."""
    cfg: TrainConfig
    d: Dist
    device: torch.device
    autocast: object
    """Zero-argument callable giving the networks' autocast context."""
    phi: object
    """The photometric error's implementation (``recon.losses.photometric_impl``)."""
    networks: object
    sampler: EpochBatches
    loader: object
    scaler: object
    result: TrainResult
    files: _RunFiles | None = None
    progress: bool = False
    compiled: object = None
    """The networks' compiled forwards (``pipelines.objective.CompiledNetworks``, ``device.compile_networks``) or None."""
    def log(self, record: dict) -> None:
        if self.files is not None:
            self.files.log(record)


@dataclass
class _Position:
    """Where the loop is: ``state`` (checkpointed), the checkpoint being resumed (until its stage
    has loaded its optimisers), the last good checkpoint and the last validation."""

    state: TrainState
    ckpt: dict | None = None
    last_good: str | None = None
    last_val: dict | None = None


def _autocast_factory(dtype: torch.dtype | None, device: torch.device):
    def autocast():
        if dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=device.type, dtype=dtype)

    return autocast


def _load_or_init_networks(cfg: TrainConfig, ckpt: dict | None, d: Dist):
    """The networks a run starts from: the resumed checkpoint's (and its RNG state), or a fresh
    seeded initialisation (``_init_networks``)."""
    if ckpt is None:
        return _init_networks(cfg, d)

    networks = Networks(cfg.nets)
    for name, module in networks.present().items():
        module.load_state_dict(ckpt["networks"][name], strict=True)
    _set_rng_state(ckpt["rng"])
    return networks


def _make_loader(dataset, cfg: TrainConfig, d: Dist, device: torch.device):
    sampler = EpochBatches(len(dataset), cfg.data.batch_size, cfg.seed, d)
    loader_kw = dict(batch_sampler=sampler, collate_fn=_collate, num_workers=cfg.data.num_workers,
                     pin_memory=device.type == "cuda")
    if cfg.data.num_workers > 0:
        loader_kw.update(persistent_workers=True, prefetch_factor=2)
    return sampler, torch.utils.data.DataLoader(dataset, **loader_kw)


def _open_session(cfg: TrainConfig, run_dir: Path | None, resume: bool, progress: bool | None,
                  overwrite: bool, notices: list[str]):
    """Devices, process group, networks, data and run folder of a run -> (``_Session``, ``_Position``).
    Order matters: a bad checkpoint or data path fails before anything slow or written."""
    device_kind = cfg.device.device
    d = init_distributed(cfg, "cuda" if (device_kind in ("auto", "cuda") and torch.cuda.is_available()) else "cpu")
    device = select_device(device_kind, d)
    if cfg.device.threads and device.type == "cpu":
        torch.set_num_threads(cfg.device.threads)
    dtype = select_precision(cfg.device.precision, device)
    pos = _Position(TrainState())
    if resume:
        from recon.checkpoints import safe_load

        pos.ckpt = safe_load(run_dir / LATEST)
        pos.state = TrainState(**pos.ckpt["train_state"])
        pos.last_good = str(run_dir / LATEST)

    dataset = build_train_dataset(cfg)  # before anything slow: bad data paths fail first
    _report_data(dataset.report, d.main, notices)
    random.seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    networks = _load_or_init_networks(cfg, pos.ckpt, d)
    networks.to(device)
    if cfg.device.channels_last:
        networks.to(memory_format=torch.channels_last)
    files = None
    if d.main and run_dir is not None:
        files = _RunFiles(run_dir, cfg, dataset.report, pos.state.global_step if resume else None,
                          overwrite=overwrite, notices=notices)
    sampler, loader = _make_loader(dataset, cfg, d, device)
    scaler = torch.amp.GradScaler(device.type, enabled=(dtype == torch.float16 and device.type == "cuda"))
    result = TrainResult(run_dir=str(run_dir) if run_dir else None, final_checkpoint=None,
                         global_step=pos.state.global_step, data=dataset.report, notices=notices)
    sess = _Session(cfg=cfg, d=d, device=device, autocast=_autocast_factory(dtype, device),
                    phi=L.photometric_impl(cfg.device.compile_losses), networks=networks, sampler=sampler,
                    loader=loader, scaler=scaler, result=result, files=files,
                    progress=d.main and (cfg.log.progress if progress is None else progress),
                    compiled=CompiledNetworks(networks) if cfg.device.compile_networks else None)
    return sess, pos


def _close_session(sess: _Session) -> None:
    if sess.files is not None:
        sess.files.close()
    sess.networks.eval()
    sess.result.networks = sess.networks


def train(cfg: TrainConfig, run_dir: str | Path | None, resume: bool = False, stop_after: int | None = None,
          progress: bool | None = None, overwrite: bool = False) -> TrainResult:
    """Run (or, with ``resume``, continue) the stages of ``cfg`` in ``run_dir``.

    The stages' frozen plans (``stage_plans``) drive the loop: ``_run_stage`` per stage, its
    iterations by ``train_iteration``. stop_after: end after this many global iterations (as if
    killed right after the last checkpoint; tests). Returns ``TrainResult``; raises
    ``ReconError`` on a non-finite loss naming the step and the last good checkpoint.
    overwrite: replace a ``run_dir`` holding anything else than a new run's (``claim_run_folder``).
    Notices (``NOTICE: ...`` lines: skipped training targets, a lock taken over, what --overwrite
    replaced) are returned in ``TrainResult.notices``, or, when a ``ReconError`` ends the run, as its
    ``notices``: the CLI prints them after the result or the one-line error, never before.
    """
    t_start = time.time()
    notices: list[str] = []
    try:
        sess, pos = _open_session(cfg, Path(run_dir) if run_dir is not None else None, resume, progress,
                                  overwrite, notices)
        try:
            for plan in stage_plans(cfg)[pos.state.stage:]:
                if _run_stage(sess, plan, pos, stop_after):
                    sess.result.stopped_early = True
                    return _finish(sess.result, pos, t_start)
            if cfg.data.val and pos.last_val is None:
                pos.last_val = _validate_and_log(sess, pos.state)
            if sess.files is not None:
                sess.result.final_checkpoint = sess.files.save(FINAL, sess.networks, cfg,
                                                               train_state=pos.state.to_dict())
            return _finish(sess.result, pos, t_start)
        finally:
            _close_session(sess)
    except ReconError as exc:
        exc.notices = [*getattr(exc, "notices", ()), *notices]
        raise


def _run_stage(sess: _Session, plan: StagePlan, pos: _Position, stop_after: int | None) -> bool:
    """Train one stage from ``pos`` to its end (then ``pos`` is the next stage's start, checkpointed)
    or to ``stop_after``. Returns True when stopped there."""
    cfg, d, networks = sess.cfg, sess.d, sess.networks
    _set_trainable(networks, set(plan.train))
    if d.main and plan.frozen_untrained_of:
        warnings.warn(f"stage '{plan.name}' uses a frozen OFNet that no earlier stage trained and "
                      f"init.weights does not provide; set init.weights=<stage-1 run>/final.ckpt", stacklevel=3)
    optimizers, schedulers = make_optimizers(plan, networks)
    if pos.ckpt is not None and pos.state.stage == plan.index and pos.ckpt.get("optimizers"):
        _load_optimizers(pos.ckpt, optimizers, schedulers, sess.scaler)
    model = TrainModel(networks, plan.method, cfg.losses, autocast=sess.autocast,
                       channels_last=cfg.device.channels_last, phi=sess.phi, compiled=sess.compiled)
    step_model = _wrap_ddp(model, plan, sess.device, d)
    total = plan.total_steps(sess.sampler.batches_per_epoch())
    bar = None
    if sess.progress:
        bar = progress_bar(total=total, initial=min(pos.state.stage_step, total), desc=plan.name, unit="it")
    try:
        if _run_epochs(sess, plan, step_model, optimizers, schedulers, total, pos, bar, stop_after):
            return True
    finally:
        if bar is not None:
            bar.close()
    del step_model, model  # a DDP wrapper's hooks go with it; the next stage wraps its own networks
    _broadcast_buffers(networks, d)
    pos.state = TrainState(stage=plan.index + 1, epoch=0, batch=0, stage_step=0, global_step=pos.state.global_step)
    pos.ckpt = None
    if sess.files is not None:
        pos.last_good = sess.files.save(LATEST, networks, cfg, train_state=pos.state.to_dict(), rng=_rng_state(),
                                        optimizers={}, schedulers={})
    return False


@dataclass
class _Rate:
    """Samples seen since the last log record, for samples/s."""
    since: float = field(default_factory=time.time)
    samples: int = 0

    def per_s(self, world: int) -> float:
        return self.samples * world / max(time.time() - self.since, 1e-9)


def _run_epochs(sess: _Session, plan: StagePlan, step_model, optimizers: dict, schedulers: dict, total: int,
                pos: _Position, bar, stop_after: int | None) -> bool:
    """The stage's epochs from ``pos.state`` until ``total`` iterations; True when ``stop_after``
    ended the run. A complete epoch steps the LR schedule, validates and checkpoints."""
    state, per_epoch = pos.state, sess.sampler.batches_per_epoch()
    stage_done = state.stage_step >= total
    rate = _Rate()
    while not stage_done and state.epoch < plan.epochs:
        sess.sampler.set_position(plan.index, state.epoch, state.batch)
        for batch in sess.loader:
            if _train_batch(sess, plan, step_model, optimizers, schedulers, batch, pos, rate, bar, stop_after):
                return True
            stage_done = state.stage_step >= total
            if stage_done:
                break
        if state.batch >= per_epoch:
            _end_epoch(sess, plan, optimizers, schedulers, pos)
            if state.epoch >= plan.epochs:
                stage_done = True
    return False


def _train_batch(sess: _Session, plan: StagePlan, step_model, optimizers: dict, schedulers: dict, batch,
                 pos: _Position, rate: _Rate, bar, stop_after: int | None) -> bool:
    """One iteration and what follows it: NaN stop, progress, log record, samples, validation and
    checkpoint when due. Returns True when ``stop_after`` is reached (checkpointed)."""
    cfg, d, state = sess.cfg, sess.d, pos.state
    batch = batch.to(sess.device, non_blocking=True)
    want_images = sess.files is not None and _due(cfg.log.samples_every_steps, state.global_step + 1)
    out = train_iteration(step_model, batch, plan, optimizers, sess.scaler, want_images, d)
    state.batch += 1
    state.stage_step += 1
    state.global_step += 1
    rate.samples += len(batch)
    if not math.isfinite(out.value):
        raise ReconError(f"step {state.global_step} (stage {plan.name}, epoch {state.epoch + 1}): loss is "
                         f"{out.value}; last good checkpoint: {pos.last_good or 'none written yet'}; resume from "
                         f"it with a lower optim.lr or device.precision=fp32")
    if bar is not None:
        bar.set_postfix(loss=f"{out.value:.4f}", samples_s=f"{rate.per_s(d.world):.2f}")
        bar.update(1)
    if _due(cfg.log.every_steps, state.global_step):
        terms = {n: float(_all_reduce_mean(v.detach(), d)) for n, v in out.losses.items()}
        sess.log({"step": state.global_step, "stage": plan.name, "epoch": state.epoch + 1,
                  "lr": optimizers[next(iter(optimizers))].param_groups[0]["lr"],
                  "loss": out.value, "terms": terms, "samples_per_s": rate.per_s(d.world)})
        sess.result.last_losses = terms
        rate.since, rate.samples = time.time(), 0
    if want_images and out.images:
        sess.files.save_samples(out.images, state.global_step)
    if _due(cfg.log.val_every_steps, state.global_step):
        pos.last_val = _validate_and_log(sess, state)
    stop = stop_after is not None and state.global_step >= stop_after
    if sess.files is not None and (stop or _due(cfg.checkpoint.every_steps, state.global_step)):
        pos.last_good = sess.files.save(LATEST, sess.networks, cfg,
                                        **_full_state(state, optimizers, schedulers, sess.scaler))
    return stop


def _end_epoch(sess: _Session, plan: StagePlan, optimizers: dict, schedulers: dict, pos: _Position) -> None:
    """After a complete epoch: step the LR schedule, validate (``log.val_every_steps`` 0),
    checkpoint (``latest.ckpt``, and ``<stage>-epoch<NN>.ckpt`` with ``checkpoint.per_epoch``)."""
    cfg, state = sess.cfg, pos.state
    for s in schedulers.values():
        s.step()
    state.epoch, state.batch = state.epoch + 1, 0
    if cfg.log.val_every_steps == 0:
        pos.last_val = _validate_and_log(sess, state)
    if sess.files is not None:
        extra = _full_state(state, optimizers, schedulers, sess.scaler)
        if cfg.checkpoint.per_epoch:
            sess.files.save(f"{plan.name}-epoch{state.epoch:02d}.ckpt", sess.networks, cfg, **extra)
        pos.last_good = sess.files.save(LATEST, sess.networks, cfg, **extra)


def _finish(result: TrainResult, pos: _Position, t_start: float) -> TrainResult:
    result.global_step = pos.state.global_step
    result.last_val = pos.last_val
    result.seconds = time.time() - t_start
    return result


def _due(every: int, step: int) -> bool:
    return bool(every) and step % every == 0


def _validate_and_log(sess: _Session, state: TrainState) -> dict[str, float] | None:
    """Rank 0 validates (``validate``) and logs the record; None elsewhere or without data.val."""
    if not sess.d.main or not sess.cfg.data.val:
        return None
    val = validate(sess.networks, sess.cfg, sess.device, sess.autocast)
    if val is not None:
        sess.log({"step": state.global_step, "val": val})
    return val


def _wrap_ddp(model, plan: StagePlan, device: torch.device, d: Dist):
    """``model`` itself, or under torchrun a DistributedDataParallel wrapper for this stage (built
    after ``_set_trainable`` of the whole stage, so it knows every parameter any step trains)."""
    if not d.active:
        return model
    from torch.nn.parallel import DistributedDataParallel as DDP

    return DDP(model, device_ids=[device.index] if device.type == "cuda" else None,
               find_unused_parameters=plan.find_unused_parameters)
