"""Use-time adaptation: fine-tune loaded networks on the input video, self-supervised, no GT.

    from pipelines.adapt import adapt_sequence
    outcome = adapt_sequence(seq, weights, AdaptConfig(steps=100), size=(160, 128))
    outcome.accepted, outcome.before.mean, outcome.after.mean, outcome.networks

What it does, in order:

1. **Held-out split.** Every ``holdout_every``-th frame (positions ``k * N + N // 2``, which have
   both neighbours) is a held-out target: never a training target. The training snippets are the
   other frames (``recon.training.dataset.SnippetDataset`` with ``with_depth=False``: no GT file is
   opened; no augmentation, so a field-of-view mask stays aligned with the frames).
2. **Before.** The held-out photometric error (``heldout_error``: DepthNet on the target, PoseNet
   per source, the source warped into the target, Phi = 0.85 SSIM + 0.15 L1 against the *raw*
   target -- no AFNet calibration, so an adapted AFNet cannot lower it by explaining the error
   away -- the per-pixel minimum over sources, averaged over valid pixels) and the held-out
   depth consistency (``heldout_consistency``: each held-out target's depth against its
   neighbours' depth reprojected with PoseNet's motion; ``recon.quality``).
3. **Training.** The one objective of ``recon train`` (``pipelines.objective.TrainModel``, the full
   objective with the source checkpoint's method switches and loss weights), one stage built by
   ``pipelines.train_config.stage_plans`` and stepped by ``pipelines.train.train_step``: Adam at
   ``lr``, ``steps`` iterations or ``minutes`` of wall time. Which networks adapt
   (``AdaptConfig.networks``): DepthNet + PoseNet by default. OFNet stays frozen: it provides V
   and the registration the other terms are measured against, and training it needs its own
   (flow) objective. AFNet is optional (``depth-pose-af``): on the held-out colon clip of
   ``benchmarks/adapt.py`` (seed 201, 100 steps) it gave the same depth Abs Rel (0.1107 against
   0.1111 for DepthNet + PoseNet; 0.218 before) and held-out error (0.0181 against 0.0182), at
   17-44 % more time a step (33 s against 28 s for the 100 steps on 2 threads, 62 s against 43 s
   on one; the shared machine is noisy). AFNet only calibrates the target inside the loss, and
   the appearance of one clip changes little within it: there is nothing for it to learn fast.
4. **Gate.** The adaptation is used only if it lowers the held-out photometric error and does
   not worsen the held-out depth consistency (its share of pixels within 5 % down by more than
   ``CONSISTENCY_SLACK``); otherwise the outcome says why and carries the original networks.
5. **Provenance and cache.** The outcome's ``provenance`` (source weights' SHA-256, sequence,
   settings, steps, held-out errors before / after, the gate's verdict) goes into the adapted
   checkpoint (``save_adapted``; loadable with ``--weights``). The checkpoint is also kept under
   ``$RECON_CACHE/adapt/<key>.ckpt`` (default ``~/.cache/recon``), key = SHA-256 of the frames'
   content at the working size, K, the mask, the settings and the source weights' SHA-256, and
   reused (no training) by a later call with the same key once its completion marker says it is
   finished (``CacheEntry``: an interrupted adaptation is never reused; the next one starts over).

A valid-pixel mask (the field of view, (H, W) bool at the working size, True = valid) is honoured
everywhere: masked pixels are set to 0 in every network input, and left out of every loss term
(``Batch.valid_mask``, eroded by one pixel so that no 3x3 SSIM window reaches them) and of the
held-out measures.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import hashlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.adapt_config import DEFAULT_STEPS, AdaptConfig, check_adaptation
from pipelines.adapt_outcome import AdaptOutcome  # noqa: F401  (re-exported)
from pipelines.objective import TrainModel, in_view_mask
from pipelines.run_config import DEMO_SEQUENCE, RunConfig, ScaleConfig
from pipelines.run_plan import make_plan, resolve_scale
from pipelines.train import make_optimizers, train_step
from pipelines.train_config import (MethodConfig, OptimConfig, StageConfig, TrainConfig, resolve, stage_method,
                                    stage_plans)
from recon import geometry
from recon import losses as L
from recon import quality as Q
from recon.checkpoints import load_weights, save_checkpoint
from recon.config import from_dict
from recon.data.badframes import SkippedFrame
from recon.data.types import Intrinsics
from recon.errors import ReconError
from recon.inference import Predictor
from recon.io import (CACHE_ENV, WriteError, cache_root, is_atomic_temp, write_json_atomic,  # noqa: F401  (CACHE_ENV: read by callers)
                      write_text_atomic, writing)
from recon.losses import LossWeights
from recon.progress import progress_bar
from recon.provenance import display_path, provenance, sha256_file
from recon.training.batch import collate
from recon.training.dataset import SnippetDataset
from recon.validate import output_folder

CONSISTENCY_SLACK = 0.02
"""The gate's tolerance on the held-out depth consistency: the share of co-visible pixels whose
depth agrees within 5 % may drop by at most 0.02 (it comes from ~10 frames: noise, not a change).
The share, not the median relative error, because on the held-out colon clip (seed 201) 90 steps
at lr 3e-4 raised the median 0.031 -> 0.035 while the share rose 0.76 -> 0.80 and depth Abs Rel
fell 0.218 -> 0.123: the median follows the many nearly-consistent pixels of an over-smooth depth."""
FORMAT_KEY = "adaptation"  # the checkpoint entry holding the provenance


class WorkingFrames:
    """A run plan's frames as the adaptation's sequence: each frame cut to the working view and
    resized to the working size with its working camera (``RunPlan.frame``), so the adaptation
    sees exactly the pixels the run uses (a 16:9 or square frame cropped, not squashed). Every
    other attribute is the plan's sequence's."""

    def __init__(self, plan):
        self._plan = plan

    def frame(self, i: int, size: tuple[int, int] | None = None, with_depth: bool = False):
        if size is not None and tuple(size) != tuple(self._plan.size):
            raise ValueError(f"WorkingFrames: frames are {self._plan.size}, not {tuple(size)}")
        return self._plan.frame(i, with_depth=with_depth)

    @property
    def intrinsics(self):
        K, (W, H) = self._plan.K, self._plan.size
        return Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(W), int(H))

    def __len__(self) -> int:
        return len(self._plan.seq)

    def __getattr__(self, name):
        return getattr(self._plan.seq, name)


# --------------------------------------------------------------------------- results
# --------------------------------------------------------------------------- frames
def heldout_positions(n: int, every: int) -> list[int]:
    """Held-out target positions of an ``n``-frame sequence: ``k * every + every // 2`` (each has
    both neighbours)."""
    if every < 2:
        raise ReconError(f"--adapt-holdout {every}: hold out every N-th frame with N >= 2 (e.g. 10)")
    return [t for t in range(every // 2, n, every) if 1 <= t <= n - 2]


def _datasets(seq, n: int, size: tuple[int, int], every: int, seed: int):
    """(training snippets, held-out snippets): ``SnippetDataset``s of the first ``n`` frames, no GT
    (``with_depth=False``), no augmentation."""

    bad = getattr(seq, "bad_frames", None)  # frames skipped as bad so far (recon.data.badframes): in no snippet
    usable = [t for t in range(n) if not any(bad is not None and bad.is_bad(p) for p in (t - 1, t, t + 1))]
    held = [t for t in heldout_positions(n, every) if t in set(usable)]
    if not held:
        raise ReconError(f"{seq.name}: {n} frames leave no held-out target at --adapt-holdout {every}; use a "
                         "longer clip or a smaller --adapt-holdout")
    kw = dict(size=size, frame_offsets=(0, -1, 1), num_scales=4, augment=False, with_depth=False, seed=seed)
    # targets 1 .. n-2 only: a neighbour of the last used frame may exist in the sequence beyond ``n``
    targets = [t for t in usable if 1 <= t <= n - 2 and t not in set(held)]
    if not targets:
        raise ReconError(f"{seq.name}: --adapt-holdout {every} leaves no training frames among the {n} frames "
                         "(every target is held out or next to a bad frame); use a larger --adapt-holdout or a "
                         "longer clip")
    train = SnippetDataset([(seq, t) for t in targets], **kw)
    test = SnippetDataset([(seq, t) for t in held], **kw)
    return train, test


def frames_digest(seq, n: int, size: tuple[int, int]) -> str:
    """SHA-256 of the first ``n`` frames' pixels at the working size (W, H): the video's identity
    for the cache (content, not file names; reads every frame once)."""
    h = hashlib.sha256(f"{n} {size[0]}x{size[1]}".encode())
    for i in range(n):
        try:
            h.update(np.ascontiguousarray(seq.frame(i, size=size, with_depth=False).image, np.float32).tobytes())
        except SkippedFrame:  # skipped as bad (recon.data.badframes): its place in the digest
            h.update(f"skipped {i}".encode())
    return h.hexdigest()


def cache_key(frames_sha: str, K: np.ndarray, mask: np.ndarray | None, cfg: AdaptConfig, source_sha: str) -> str:
    """The cache key: SHA-256 of the frames' digest, K, the mask, the settings and the source weights."""
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "cache"}
    parts = [frames_sha, json.dumps(np.round(np.asarray(K, np.float64), 6).tolist()),
             "nomask" if mask is None else hashlib.sha256(np.packbits(np.asarray(mask, bool))).hexdigest(),
             json.dumps(settings, sort_keys=True), source_sha]
    return hashlib.sha256("|".join(parts).encode()).hexdigest()


def cache_dir() -> Path:
    """``$RECON_CACHE/adapt`` (default ``~/.cache/recon/adapt``)."""
    return cache_root() / "adapt"


class CacheEntry:
    """One adaptation in the cache: ``<key>.ckpt`` and its completion marker ``<key>.done.json``
    (the checkpoint's SHA-256), written last; ``<key>.started`` while an adaptation trains.

    Only an entry whose marker is there and matches the checkpoint is finished and reused. A
    killed adaptation leaves nothing that passes for finished: killed while training, only
    ``.started``; killed while writing the checkpoint, an ``atomic_path`` temporary (or, on a
    file system without atomic renames, a checkpoint without a marker); killed before the marker,
    a checkpoint without one. The next adaptation with the key says so (a NOTICE), clears the
    entry and starts over: training resumes from nothing (the default 100 steps take about a
    minute; a partial checkpoint would be about as large as the networks, 14 MB, every few steps)."""

    def __init__(self, folder: Path, key: str):
        self.folder, self.key = Path(folder), key
        self.ckpt = self.folder / f"{key}.ckpt"
        self.done = self.folder / f"{key}.done.json"
        self.started = self.folder / f"{key}.started"

    def _leftovers(self) -> list[Path]:
        """The entry's files and the temporaries an interrupted write left."""
        if not self.folder.is_dir():
            return []
        return [p for p in self.folder.iterdir()
                if p.name.startswith(self.key) or (p.name.startswith(f".{self.key}.") and is_atomic_temp(p.name))]

    def clear(self) -> None:
        """Remove the entry's files (and an interrupted write's temporaries)."""
        for p in self._leftovers():
            p.unlink(missing_ok=True)

    def _finished(self) -> tuple[bool, str]:
        """(finished, why not)."""
        if not self.done.is_file():
            return False, "interrupted (no completion marker)"
        try:
            marker = json.loads(self.done.read_text())
            ok = self.ckpt.is_file() and marker.get("sha256") == sha256_file(self.ckpt)
        except (OSError, ValueError, AttributeError):
            ok = False
        return ok, "damaged (the checkpoint does not match its completion marker)"

    def load(self, device, say):
        """The finished entry's ``LoadedWeights``, or None: nothing there, or an unfinished or damaged
        entry (cleared, with a NOTICE through ``say``: the adaptation starts over)."""
        if not self._leftovers():
            return None
        ok, why = self._finished()
        if ok:
            try:
                return load_weights(self.ckpt, device=device)
            except ReconError as exc:
                why = f"unreadable ({exc})"
        say(f"NOTICE: an earlier adaptation of these frames with these settings and weights was {why}; "
            f"not reusing it ({display_path(self.folder)}/{self.key}.*): starting over")
        self.clear()
        return None

    def start(self) -> None:
        """Mark the adaptation as running (any earlier unfinished entry is gone: ``load``)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.started, f"{os.getpid()}\n")

    def finish(self, write_checkpoint) -> None:
        """``write_checkpoint(path)`` (atomic), then the completion marker, then drop ``.started``."""
        write_checkpoint(self.ckpt)
        write_json_atomic(self.done, {"key": self.key, "sha256": sha256_file(self.ckpt),
                                      "written_by": provenance()})
        self.started.unlink(missing_ok=True)


def _mask_tensor(mask: np.ndarray | None, size: tuple[int, int], device) -> torch.Tensor | None:
    """(H, W) bool -> (1, 1, H, W) float on ``device``; ReconError when not at the working size."""
    if mask is None:
        return None
    m = np.asarray(mask, bool)
    if m.shape != (size[1], size[0]):
        raise ReconError(f"mask: shape {m.shape} is not the working size {size[0]}x{size[1]} (W x H); pass the "
                         "field-of-view mask at the frames' working size")
    return torch.from_numpy(m.astype(np.float32))[None, None].to(device)


def masked_batch(batch, mask: torch.Tensor | None):
    """The batch with masked pixels set to 0 in every image and ``valid_mask`` set to the mask
    eroded by one pixel (no SSIM window reaches a masked pixel); unchanged without a mask."""
    if mask is None:
        return batch
    return dataclasses.replace(batch, images={o: x * mask for o, x in batch.images.items()},
                               images_aug={o: x * mask for o, x in batch.images_aug.items()},
                               valid_mask=L.erode_mask(mask).expand(len(batch), 1, -1, -1).contiguous())


def _batches(dataset, indices: list[int], batch_size: int, device, mask):
    for k in range(0, len(indices), batch_size):
        yield masked_batch(collate([dataset[i] for i in indices[k:k + batch_size]]).to(device), mask)


# --------------------------------------------------------------------------- held-out measures
@torch.no_grad()
def _predict(networks, batch):
    """(depth (B,1,H,W) network units, {offset: T_src_tgt (B,4,4)}) of a batch's targets."""
    size = batch.size
    disp = networks.depth(batch.images[0]).disp[0]
    depth = geometry.disp_to_depth(L.upsample_to(disp, size))[1]
    motions = {}
    for o in batch.source_offsets:
        pose = networks.pose(batch.images[o], batch.images[0])
        motions[o] = geometry.pose_vec_to_matrix(pose.axis_angle, pose.translation, invert=False)
    return depth, motions


def heldout_photometric(target: torch.Tensor, sources: dict[int, torch.Tensor], depth: torch.Tensor,
                        motions: dict[int, torch.Tensor], K: torch.Tensor, valid_mask: torch.Tensor | None = None,
                        alpha: float = 0.85) -> torch.Tensor:
    """The held-out photometric error of each target (see the module docstring), from its depth and
    motions: (B,) photometric units, NaN for a target without a valid pixel.

    target: (B, 3, H, W) in [0, 1] (0 outside the field of view); sources: offset -> (B, 3, H, W)
    the same way; depth: (B, 1, H, W) network units; motions: offset -> T_src_tgt (B, 4, 4) (target
    camera -> source camera, PoseNet(source, target) not inverted); K: (B, 3, 3) px at (W, H);
    valid_mask: (B, 1, H, W) in {0, 1}, the field of view eroded by one pixel (``masked_batch``),
    None = every pixel. Per target: the mean over valid pixels (in view of the source, in the field
    of view of both frames) of the minimum over sources of Phi(warped source, raw target)."""
    points = geometry.backproject(depth, K)
    warped, valid = [], []
    for o, T in motions.items():
        pix, z = geometry.project(geometry.transform_points(T.to(points.dtype), points), K)
        warped.append(geometry.sample(sources[o], pix, padding_mode="border"))
        v = in_view_mask(pix, z)
        if valid_mask is not None:
            v = v * valid_mask * (geometry.sample(valid_mask, pix, padding_mode="zeros") > 0.999)
        valid.append(v)
    err, ok = Q.min_photometric_error(target, warped, valid, alpha)
    return Q.frame_means(err, ok)


@torch.no_grad()
def heldout_error(networks, dataset, device="cpu", mask: np.ndarray | None = None, batch_size: int = 8,
                  alpha: float = 0.85) -> Q.HeldOutError:
    """The held-out photometric error of ``networks`` (eval mode, fp32) on ``dataset``'s targets
    (``heldout_photometric``; ``pipelines.run_quality.HeldOutSink`` measures the same on a run's
    stream, with the run's own engine and precision)."""

    was = {n: m.training for n, m in networks.present().items()}
    networks.eval()
    W, H = dataset.size
    m = _mask_tensor(mask, (W, H), device)
    per_frame: list[float] = []
    try:
        for batch in _batches(dataset, list(range(len(dataset))), batch_size, device, m):
            depth, motions = _predict(networks, batch)
            K = batch.K[:, 0, :3, :3].float()
            means = heldout_photometric(batch.images[0], {o: batch.images[o] for o in motions}, depth, motions, K,
                                        batch.valid_mask, alpha)
            per_frame += [float(x) for x in means.cpu()]
    finally:
        for n, mod in networks.present().items():
            mod.train(was[n])
    frames = [int(seq_t) for _, seq_t in dataset.items]
    return heldout_result(frames, per_frame)


def heldout_result(frames: list[int], per_frame: list[float]) -> Q.HeldOutError:
    """``HeldOutError`` of per-target values (the mean over the finite ones; NaN when none is)."""
    finite = [x for x in per_frame if math.isfinite(x)]
    return Q.HeldOutError(mean=float(np.mean(finite)) if finite else float("nan"), frames=list(frames),
                          per_frame=list(per_frame))


@torch.no_grad()
def heldout_consistency(networks, dataset, device="cpu", mask: np.ndarray | None = None,
                        batch_size: int = 8) -> Q.Consistency:
    """Depth consistency of ``dataset``'s targets against their sources' depth, reprojected with
    PoseNet's motion (``recon.quality.depth_consistency_error``; network units on both sides)."""
    was = {n: m.training for n, m in networks.present().items()}
    networks.eval()
    m = _mask_tensor(mask, dataset.size, device)
    errors, medians, shares = [], [], []
    try:
        for batch in _batches(dataset, list(range(len(dataset))), batch_size, device, m):
            depth, motions = _predict(networks, batch)
            src_depth = {o: geometry.disp_to_depth(L.upsample_to(networks.depth(batch.images[o]).disp[0],
                                                                 batch.size))[1] for o in motions}
            K = batch.K[:, 0, :3, :3].double().cpu().numpy()
            for b in range(len(batch)):
                errs = [Q.depth_consistency_error(depth[b, 0].double().cpu().numpy(),
                                                  src_depth[o][b, 0].double().cpu().numpy(),
                                                  motions[o][b].double().cpu().numpy(), K[b], mask)
                        for o in motions]
                e = np.concatenate([x[np.isfinite(x)] for x in errs])
                med, share, _ = Q.consistency_stats(e)
                errors.append(e)
                medians.append(med)
                shares.append(share)
    finally:
        for n, mod in networks.present().items():
            mod.train(was[n])
    frames = [int(t) for _, t in dataset.items]
    med, share, _ = Q.consistency_stats(np.concatenate(errors) if errors else np.zeros(0))
    return Q.Consistency(median=med, share=share, pairs=2 * len(frames), frames=frames,
                         per_frame_median=medians, per_frame_share=shares)


# --------------------------------------------------------------------------- training
def _objective_settings(weights) -> tuple[Any, Any]:
    """(MethodConfig, LossWeights) the source weights were trained with: a recon checkpoint's last
    stage's switches and loss weights; for a reference folder the paper's (AF + CM when the folder
    has AFNet and OFNet, else the plain Monodepth2-style objective)."""

    tc = weights.train_config
    if isinstance(tc, dict) and tc.get("method") is not None:
        base = from_dict(TrainConfig, {k: tc[k] for k in ("method", "losses", "stages") if k in tc})
        method = stage_method(base, base.stages[-1]) if base.stages else base.method
        return dataclasses.replace(method, appearance="afnet", motion="posenet"), base.losses
    if weights.has_flow_nets:
        return MethodConfig(), LossWeights()
    return MethodConfig(use_af=False, use_cm=False, use_visibility=False, use_rs=False, use_ax=False), LossWeights()


def _stage_plan(method, loss_weights, cfg: AdaptConfig, steps: int):
    """The frozen ``StagePlan`` of the adaptation's one stage (``pipelines.train_config``)."""

    names = [n for n in cfg.network_names() if n != "af" or method.use_af]
    stage = StageConfig(name="adapt", objective="full", train=names, epochs=10**6, max_steps=max(1, steps))
    tc = resolve(TrainConfig(method=method, losses=loss_weights, stages=[stage],
                             optim=OptimConfig(lr=cfg.lr, lr_step_epochs=10**6)))
    return stage_plans(tc)[0]


def _train(networks, dataset, cfg: AdaptConfig, method, loss_weights, device, mask, progress: bool) -> tuple[int, float]:
    """Fine-tune ``networks`` in place for the budget of ``cfg``; returns (steps, seconds)."""


    max_steps = cfg.steps if cfg.steps is not None else (None if cfg.minutes is not None else DEFAULT_STEPS)
    deadline = None if cfg.minutes is None else time.perf_counter() + 60.0 * cfg.minutes
    plan = _stage_plan(method, loss_weights, cfg, max_steps or 10**9)
    optimizers, _ = make_optimizers(plan, networks)
    step, opt = plan.steps[0], optimizers[plan.steps[0].key]
    model = TrainModel(networks, plan.method, loss_weights)
    scaler = torch.amp.GradScaler(device.type if hasattr(device, "type") else str(device), enabled=False)
    g = torch.Generator().manual_seed(int(cfg.seed))
    bs = min(cfg.batch_size, len(dataset))
    bar = progress_bar(total=max_steps, enabled=progress, desc="recon adapt", unit="step")
    t0, done = time.perf_counter(), 0
    try:
        while max_steps is None or done < max_steps:
            order = torch.randperm(len(dataset), generator=g).tolist()
            for k in range(0, len(order) - bs + 1, bs):
                if (max_steps is not None and done >= max_steps) or (deadline and time.perf_counter() >= deadline):
                    return done, time.perf_counter() - t0
                batch = next(_batches(dataset, order[k:k + bs], bs, device, mask))
                out = train_step(model, batch, step, opt, scaler, plan.optim.grad_clip)
                if not math.isfinite(out.value):  # diverged: no update was made; the gate will reject
                    return done, time.perf_counter() - t0
                done += 1
                if bar is not None:
                    bar.set_postfix(loss=f"{out.value:.4f}")
                    bar.update(1)
            if deadline and time.perf_counter() >= deadline:
                break
    finally:
        if bar is not None:
            bar.close()
        networks.eval()
        for p in networks.parameters():
            p.requires_grad_(False)
    return done, time.perf_counter() - t0


# --------------------------------------------------------------------------- gate
def gate(before: Q.HeldOutError, after: Q.HeldOutError, cons_before: Q.Consistency,
         cons_after: Q.Consistency) -> tuple[bool, str]:
    """(accepted, reason): the adaptation must lower the held-out photometric error and may not lower
    the held-out depth consistency's share of pixels within 5 % by more than ``CONSISTENCY_SLACK``."""
    if not (math.isfinite(after.mean) and after.mean < before.mean):
        return False, (f"held-out photometric error {before.mean:.4f} -> {after.mean:.4f} (not lower): "
                       "adaptation not used, keeping the original weights")
    cb, ca = cons_before.share, cons_after.share
    if cb is not None and math.isfinite(cb) and (ca is None or not math.isfinite(ca) or ca < cb - CONSISTENCY_SLACK):
        return False, (f"held-out depth consistency worse (share within 5 %: {cb:.3f} -> {ca:.3f}): "
                       "adaptation not used, keeping the original weights")
    return True, (f"held-out photometric error {before.mean:.4f} -> {after.mean:.4f}, depth consistency (share "
                  f"within 5 %) {cb:.3f} -> {ca:.3f}: adapted weights used")


# --------------------------------------------------------------------------- the whole thing
def adapt_sequence(seq, weights, cfg: AdaptConfig, size: tuple[int, int] | None = None, frames: int | None = None,
                   mask: np.ndarray | None = None, device: str | torch.device = "cpu", progress: bool = False,
                   say=None) -> AdaptOutcome:
    """Adapt ``weights`` (``recon.checkpoints.LoadedWeights``) to the first ``frames`` frames of
    ``seq`` at ``size`` (W, H; default the weights' input size); see the module docstring.
    ``say``: a callable for one-line notices (None: silent). The source networks are not changed."""

    say = say or (lambda msg: None)
    device = torch.device(device) if not isinstance(device, torch.device) else device
    size = tuple(int(x) for x in (size or weights.input_size))
    n = len(seq) if frames is None else min(len(seq), int(frames))
    _check(cfg)
    digest = frames_digest(seq, n, size)  # reads every frame first: the bad ones are known before the split
    train_ds, test_ds = _datasets(seq, n, size, cfg.holdout_every, cfg.seed)
    K = seq.intrinsics.scaled(*size).K if tuple(size) != tuple(seq.intrinsics.size) else seq.intrinsics.K
    source_sha = weights.sha256()
    key = cache_key(digest, K, mask, cfg, source_sha)
    entry = CacheEntry(cache_dir(), key)
    loaded = entry.load(device, say) if cfg.cache else None
    if loaded is not None:
        prov = loaded.extra.get(FORMAT_KEY) or {}
        outcome = _outcome_from_provenance(prov, key, loaded.networks if prov.get("accepted") else weights.networks)
        say(f"adaptation: reusing the earlier adaptation of these frames with these settings and weights "
            f"({entry.ckpt}); {outcome.reason}")
        return outcome
    caching = cfg.cache
    if caching:
        try:
            with writing(entry.started, "the adaptation cache", tail=f"or point ${CACHE_ENV} elsewhere"):
                entry.start()
        except WriteError as exc:
            say(f"NOTICE: adaptation not cached: {exc}")
            caching = False
    networks = copy.deepcopy(weights.networks).to(device)
    m = _mask_tensor(mask, size, device)
    before = heldout_error(networks, test_ds, device, mask)
    cons_before = heldout_consistency(networks, test_ds, device, mask)
    method, loss_weights = _objective_settings(weights)
    say(f"adaptation: {len(train_ds)} training snippets, {len(test_ds)} held-out targets, networks "
        f"{'+'.join(cfg.network_names())}; held-out photometric error before: {before.mean:.4f}")
    steps, seconds = _train(networks, train_ds, cfg, method, loss_weights, device, m, progress)
    after = heldout_error(networks, test_ds, device, mask)
    cons_after = heldout_consistency(networks, test_ds, device, mask)
    accepted, reason = gate(before, after, cons_before, cons_after)
    say(f"adaptation: {steps} steps in {seconds:.0f} s; {reason}")
    prov = _provenance(weights, source_sha, seq, n, size, cfg, key, steps, seconds, before, after, cons_before,
                       cons_after, accepted, reason, mask)
    outcome = AdaptOutcome(accepted=accepted, reason=reason, cached=False, key=key, steps=steps, seconds=seconds,
                           before=before, after=after, consistency_before=cons_before, consistency_after=cons_after,
                           provenance=prov, networks=networks if accepted else weights.networks)
    if caching:
        try:  # a cache: a disk that refuses it costs the reuse, not the adaptation just done
            with writing(entry.ckpt, "the adaptation cache", tail=f"or point ${CACHE_ENV} elsewhere"):
                entry.finish(lambda path: _write_checkpoint(path, networks, weights, size, prov))
        except WriteError as exc:
            with contextlib.suppress(OSError):
                entry.clear()
            say(f"NOTICE: adaptation not cached: {exc}")
    return outcome


def _check(cfg: AdaptConfig) -> None:
    check_adaptation(cfg)


def _provenance(weights, source_sha, seq, n, size, cfg, key, steps, seconds, before, after, cons_before, cons_after,
                accepted, reason, mask) -> dict:

    return {"source_weights": display_path(weights.path), "source_sha256": source_sha,
            "sequence": str(seq.name), "sequence_root": display_path(getattr(seq, "root", None)), "frames": n,
            "size": list(size), "settings": dataclasses.asdict(cfg), "steps": steps, "seconds": round(seconds, 3),
            "heldout_before": before.to_dict(), "heldout_after": after.to_dict(),
            "consistency_before": cons_before.to_dict(), "consistency_after": cons_after.to_dict(),
            "accepted": accepted, "reason": reason, "cache_key": key, "masked_share": Q.masked_share(mask),
            "written_by": provenance()}


def _outcome_from_provenance(prov: dict, key: str, networks) -> AdaptOutcome:
    def held(d):
        return Q.HeldOutError(**d) if d else Q.HeldOutError(float("nan"))

    def cons(d):
        return Q.Consistency(**d) if d else Q.Consistency(None, None)

    reason = prov.get("reason", "")
    return AdaptOutcome(accepted=bool(prov.get("accepted")), reason=reason, cached=True, key=key, steps=0, seconds=0.0,
                        before=held(prov.get("heldout_before")), after=held(prov.get("heldout_after")),
                        consistency_before=cons(prov.get("consistency_before")),
                        consistency_after=cons(prov.get("consistency_after")), provenance=prov, networks=networks)


def _write_checkpoint(path: Path, networks, weights, size, prov: dict) -> Path:
    """The networks + a training config whose data.width/height is ``size`` (so ``load_weights``
    gives that input size) + the provenance under ``adaptation``, atomically."""

    config = copy.deepcopy(weights.train_config) if isinstance(weights.train_config, dict) else {}
    config.setdefault("data", {})
    config["data"] = {**(config["data"] or {}), "width": int(size[0]), "height": int(size[1])}
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_checkpoint(path, networks, config, **{FORMAT_KEY: prov})


def save_adapted(outcome: AdaptOutcome, path: str | Path, weights, size) -> Path:
    """Write the adapted networks (``outcome.networks``) with the provenance to ``path``."""
    out = _write_checkpoint(Path(path), outcome.networks, weights, size, outcome.provenance)
    outcome.checkpoint = str(out)
    return out


# --------------------------------------------------------------------------- recon run --adapt
ADAPTED = "adapted.ckpt"  # in the run's out folder
ADAPT_SUGGESTION = ("the shipped demo model was trained on synthetic clips only; on another video, --adapt "
                    "fine-tunes it on this video first (no GT; about a minute on a 2-core CPU at 160x128) and "
                    "keeps the result only where its held-out checks improve (the quality block of a run shows them)")


def suggests_adaptation(plan) -> bool:
    """Whether a run without ``--adapt`` should suggest it: the demo weights (no ``--weights``) on a
    video other than the demo sequence.

    Not adapting by default is a measured choice (``benchmarks/results/adapt.json``, shared 2-core
    AMD EPYC): the 100 steps took 26-155 s where the 90-frame 160x128 run itself took 4-33 s
    (noisy machine); on held-out synthetic clips it paid (colon Abs Rel 0.218 -> 0.111, abdomen
    0.074 -> 0.056), but on the one real clip (sinus_dev, 35 frames) the gate refused it and the
    result was unstable (sparse SfM-point Abs Rel 0.081 -> 0.075 or 0.094 with the field-of-view
    mask, by data order; 0.081 -> 0.347 without one, and ``recon run`` has no mask yet). Worth
    revisiting once ``plan.mask`` exists."""

    return plan.weights is not None and plan.cfg.weights is None and plan.cfg.sequence != DEMO_SEQUENCE


def adapt_plan(plan, staged, say=None):
    """``recon run --adapt``: the ``RunPlan`` with its networks adapted (``adapt_sequence`` on the
    plan's frames, size, mask and device), the adapted checkpoint staged as ``adapted.ckpt``, a
    fresh predictor and the scale resolved again with the new depth; or, when the gate rejects the
    adaptation, the plan unchanged but for ``adaptation`` (the outcome, saying why). Without
    ``--adapt`` or without networks (GT-input mode) the plan itself."""

    say = say or (lambda msg: None)
    if not plan.cfg.adapt:
        if suggests_adaptation(plan):
            say(f"NOTICE: {ADAPT_SUGGESTION}")
        return plan
    if plan.weights is None:
        say("NOTICE: --adapt ignored: this run uses no networks (GT depth and poses)")
        return plan
    cfg = plan.cfg
    outcome = adapt_sequence(WorkingFrames(plan), plan.weights, cfg.adaptation, size=plan.size, frames=plan.frames,
                             mask=plan.mask, device=plan.predictor.device, progress=cfg.progress, say=say)
    if not outcome.accepted:
        return dataclasses.replace(plan, adaptation=outcome)
    with writing(staged.path(ADAPTED), "the adapted weights"):
        path = save_adapted(outcome, staged.path(ADAPTED), plan.weights, plan.size)
    weights = dataclasses.replace(plan.weights, networks=outcome.networks, path=path, source="project")
    predictor = Predictor(outcome.networks, device=plan.predictor.device, precision=cfg.precision,
                          batch_size=cfg.batch_size, compile=cfg.compile, engine=cfg.engine)
    adapted = dataclasses.replace(plan, weights=weights, predictor=predictor, adaptation=outcome)
    scale, _ = resolve_scale(adapted)  # its notices were said for the plan already
    return dataclasses.replace(adapted, scale=scale)


def run_adapt_command(cfg, say=None) -> AdaptOutcome:
    """``recon adapt`` (``pipelines.adapt_config.AdaptCommandConfig``): the run's plan of the
    sequence (``make_plan``: the same field of view, working view and camera as ``recon run``, no
    GT read: relative scale, no evaluation), adapt, and write ``cfg.out`` when the gate accepts
    (nothing otherwise)."""

    check_adaptation(cfg.adaptation)  # before the sequence is opened
    out = Path(cfg.out)
    if out.is_dir():
        raise ReconError(f"--out {out}: is a folder; give a file name, e.g. {out / 'adapted.ckpt'}")
    output_folder("--out", out.parent if str(out.parent) else Path("."), create=False)
    run_cfg = RunConfig(sequence=cfg.sequence, intrinsics=cfg.intrinsics, data_root=cfg.data_root, weights=cfg.weights,
                        size=cfg.size, max_frames=cfg.max_frames, device=cfg.device, undistort=cfg.undistort,
                        mask=cfg.mask, fit=cfg.fit, verbose=False, progress=False, scale=ScaleConfig(mode="relative"),
                        bad_frames=cfg.bad_frames)
    plan = make_plan(run_cfg)
    for notice in plan.notices:
        (say or (lambda m: None))("NOTICE: " + notice)
    outcome = adapt_sequence(WorkingFrames(plan), plan.weights, cfg.adaptation, size=plan.size, frames=plan.frames,
                             mask=plan.mask, device=plan.predictor.device, progress=cfg.progress, say=say)
    if outcome.accepted:
        with writing(out, "the adapted weights"):
            out.parent.mkdir(parents=True, exist_ok=True)
            save_adapted(outcome, out, plan.weights, plan.size)
        (say or (lambda m: None))(f"adaptation: wrote {out}")
    return outcome
