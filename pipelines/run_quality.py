"""``recon run``'s quality report without GT (``RunSummary.quality``, a ``recon.quality.Quality``).

* ``ConsistencySink`` consumes the frame stream (after tracking) and compares each keyframe's
  depth with the previous keyframe's, both ways, with the run's poses
  (``recon.quality.depth_consistency_error``, on every ``PIXEL_STEP``-th pixel); it keeps one keyframe and two frames' errors in
  memory (the pooled errors wait on disk: ``recon.quality.PooledErrors``).
* ``HeldOutSink`` measures the held-out photometric error of the weights the run uses on the
  stream itself (``pipelines.adapt.heldout_photometric`` on every ``--adapt-holdout``-th frame and
  its two neighbours, through the run's engine and precision; the depth is the stream's own where
  the network saw the same pixels), so no frame is read twice; ``run_heldout`` takes the
  adaptation's own measurement instead when ``--adapt`` ran.
* ``run_quality`` puts them together with the share of frames tracked and the share masked.

What the numbers tell (``benchmarks/results/adapt.json``, ``quality_vs_gt``): over a run, the
consistency followed the depth error (held-out colon clip: share within 5 % 0.67 -> 0.78 as Abs Rel
fell 0.218 -> 0.111 with ``--adapt``; abdomen 0.90 -> 0.98, 0.074 -> 0.056). Per frame it is a weak
signal: Spearman correlation of a keyframe's consistency median with its own GT Abs Rel 0.12-0.58,
and colon's doubtful frames were no worse than the others. It flags a frame whose depth disagrees
with its neighbours', not one that is wrong the same way they are.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pipelines.adapt import _mask_tensor, heldout_photometric, heldout_positions, heldout_result
from recon import losses as L
from recon import quality as Q
from recon.tracking import TrackingSummary

HELDOUT_BATCH_BYTES = 24 << 20  # images of held-out targets waiting for one batched measurement
# held-out targets measured at most (evenly spread over the held-out positions): each costs two
# PoseNet passes (and a DepthNet pass with a field-of-view mask), which on a long fast-path run
# would add ~0.2 PoseNet passes a frame; the mean of 100 is as stable as the mean of thousands
MAX_HELDOUT = 100
MAX_PAIRS = 200  # keyframe pairs compared at most (evenly spread)
# the consistency is computed on every PIXEL_STEP-th pixel of each axis (depth sampled, K scaled):
# a quarter of the pixels, ~4x less time (at 320x256, 2 cores: ~10 ms a pair at every pixel, 16 %
# of a stride-1 frame); on 16 demo frames the median 0.0107 -> 0.0106 and the share within 5 %
# 0.984 -> 0.983 (tests/test_run_quality.py holds them within 5 % / 0.02)
PIXEL_STEP = 2


class ConsistencySink:
    """Multi-view depth consistency of consecutive keyframes with depth, as the stream passes
    (a ``pipelines.run_sinks.Sink``; ``result()`` once the stream is done).

    Memory: a keyframe's errors are summarised (median, share) as soon as no later pair can add
    to them, so at most two frames' errors wait in memory; the pooled statistics of all of them
    come from ``recon.quality.PooledErrors`` (a temporary file of 4 bytes a compared pixel: up to
    ~25 MB for ``MAX_PAIRS`` pairs at 320x256, where holding them took twice that in memory)."""

    stage = "evaluation"

    def __init__(self, plan):
        step = PIXEL_STEP
        self.K = np.diag([1.0 / step, 1.0 / step, 1.0]) @ np.asarray(plan.K, np.float64)[:3, :3]
        self.mask = None if plan.mask is None else np.asarray(plan.mask, bool)[::step, ::step]
        keyframes = max(1, math.ceil(plan.frames / max(1, plan.cfg.fusion.stride)))
        self.every = max(1, math.ceil(keyframes / MAX_PAIRS))
        self.prev = None  # (index, depth, T_world_cam) of the last keyframe with depth
        self.count = 0
        self.pairs = 0  # error maps computed (two a pair)
        self._pending: dict[int, list[np.ndarray]] = {}  # frames whose errors a later pair may add to
        self._per_frame: dict[int, tuple[float | None, float | None]] = {}  # frame -> (median, share)
        self.pooled = Q.PooledErrors()

    def consume(self, est) -> None:
        if not est.is_keyframe or est.depth is None or est.T_world_cam is None:
            return
        cur = (est.index, np.asarray(est.depth[::PIXEL_STEP, ::PIXEL_STEP], np.float64),
               np.asarray(est.T_world_cam, np.float64))
        if self.prev is not None and self.count % self.every == 0:
            (i, d_i, T_i), (j, d_j, T_j) = cur, self.prev
            for (a, da, Ta), (db, Tb) in (((i, d_i, T_i), (d_j, T_j)), ((j, d_j, T_j), (d_i, T_i))):
                e = Q.depth_consistency_error(da, db, Q.relative_motion(Ta, Tb), self.K, self.mask)
                e = e[np.isfinite(e)].astype(np.float32)
                self._pending.setdefault(a, []).append(e)
                self.pooled.add(e)
                self.pairs += 1
        self._summarise(keep=est.index)  # only this keyframe can be paired again (with the next)
        self.prev = cur
        self.count += 1

    def _summarise(self, keep: int | None = None) -> None:
        """The per-frame median and share of every pending frame but ``keep``; their errors dropped."""
        for f in [f for f in self._pending if f != keep]:
            med, share, _ = Q.consistency_stats(np.concatenate(self._pending.pop(f)))
            self._per_frame[f] = (None if not math.isfinite(med) else round(med, 5),
                                  None if not math.isfinite(share) else round(share, 4))

    def finish(self, surface=None) -> None:
        pass

    def close(self) -> None:
        self.pooled.close()

    def result(self) -> Q.Consistency:
        self._summarise()
        frames = sorted(self._per_frame)
        med, share, _ = self.pooled.stats()
        return Q.Consistency(median=None if not math.isfinite(med) else med,
                             share=None if not math.isfinite(share) else share,
                             pairs=self.pairs, frames=frames,
                             per_frame_median=[self._per_frame[f][0] for f in frames],
                             per_frame_share=[self._per_frame[f][1] for f in frames])


def heldout_targets(plan) -> set[int]:
    """The frames ``HeldOutSink`` measures: ``pipelines.adapt.heldout_positions`` of the run (at most
    ``MAX_HELDOUT``, evenly spread), each moved to the first frame at or after it that DepthNet runs
    on (``--depth-on-keyframes-only``: the next keyframe), so the check adds no DepthNet pass of its
    own there; the positions themselves where every frame has depth or none has."""
    positions = heldout_positions(plan.frames, plan.cfg.adaptation.holdout_every)
    positions = positions[::max(1, math.ceil(len(positions) / MAX_HELDOUT))]
    runs = getattr(plan, "runs_depth_on", None)
    if runs is None or all(runs(t) for t in positions) or not any(runs(t) for t in range(plan.frames)):
        return set(positions)
    moved = (next((u for u in range(t, plan.frames - 1) if runs(u)), None) for t in positions)
    return {u for u in moved if u is not None and u >= 1}


class HeldOutSink:
    """The held-out photometric error of the run's weights, measured as the stream passes (a
    ``pipelines.run_sinks.Sink``; ``result()`` once the stream is done).

    Targets are ``heldout_targets`` whose two neighbours are in the stream too (not skipped as
    bad). Per target: DepthNet's depth (the stream's own when there is no field-of-view mask: the
    network saw these very pixels; otherwise DepthNet on the masked target, as ``heldout_error``
    feeds it), PoseNet(source, target) for both neighbours, through the run's ``Predictor``
    (engine, precision). The same quantity as
    ``pipelines.adapt.heldout_error`` on the same frames (``tests/test_run_quality.py``), without
    reading them again. Memory: the last three estimates and the images of up to a batch of
    waiting targets (``HELDOUT_BATCH_BYTES``)."""

    stage = "evaluation"

    def __init__(self, plan):
        self.plan = plan
        self.targets = heldout_targets(plan)
        W, H = plan.size
        self.batch = int(np.clip(HELDOUT_BATCH_BYTES // (3 * 3 * 4 * W * H), 1, 8))
        dev = plan.predictor.device
        self.K = torch.as_tensor(np.asarray(plan.K, np.float32)[:3, :3], device=dev)
        self.mask = _mask_tensor(plan.mask, plan.size, dev)  # (1, 1, H, W) or None, as the adaptation's
        self._window: list = []  # the last three estimates
        # per unmeasured target: (previous image, its image, next image, its index, its net_depth or None)
        self._waiting: list[tuple] = []
        self.frames: list[int] = []
        self.per_frame: list[float] = []

    def consume(self, est) -> None:
        self._window = [*self._window[-2:], est]
        if len(self._window) < 3:
            return
        a, t, b = self._window
        if t.index in self.targets and a.index == t.index - 1 and b.index == t.index + 1:
            self._waiting.append((a.image, t.image, b.image, t.index, t.net_depth))  # not the whole estimates
            if len(self._waiting) >= self.batch:
                self._measure()

    def _measure(self) -> None:
        if not self._waiting:
            return
        P = self.plan.predictor
        as_t = lambda k: torch.from_numpy(np.stack([w[k] for w in self._waiting])).permute(0, 3, 1, 2).to(P.device)  # noqa: E731
        prev, tgt, nxt = as_t(0), as_t(1), as_t(2)
        valid = None
        if self.mask is not None:  # masked pixels 0 in every input, out of every measure (``masked_batch``)
            prev, tgt, nxt = prev * self.mask, tgt * self.mask, nxt * self.mask
            valid = L.erode_mask(self.mask).expand(len(self._waiting), 1, -1, -1)
        if self.mask is None and all(w[4] is not None for w in self._waiting):
            depth = torch.from_numpy(np.stack([w[4] for w in self._waiting]))[:, None].float().to(P.device)
        else:
            depth = P.depth(tgt)
        motions = {-1: P.relative_poses(prev, tgt).float(), 1: P.relative_poses(nxt, tgt).float()}
        K = self.K.expand(len(self._waiting), 3, 3)
        means = heldout_photometric(tgt, {-1: prev, 1: nxt}, depth.float(), motions, K, valid)
        self.frames += [w[3] for w in self._waiting]
        self.per_frame += [float(x) for x in means.cpu()]
        self._waiting = []

    def finish(self, surface=None) -> None:
        self._measure()

    def close(self) -> None:
        self._window, self._waiting = [], []

    def result(self) -> Q.HeldOutError | None:
        """None when no held-out target was measured (a clip too short for one)."""
        self._measure()
        return heldout_result(self.frames, self.per_frame) if self.frames else None


def run_heldout(plan, sink: HeldOutSink | None) -> Q.HeldOutError | None:
    """The held-out photometric error of the weights ``plan`` uses: the adaptation's own
    measurement when ``--adapt`` ran, else ``sink``'s (None without networks)."""

    ad = plan.adaptation
    if ad is not None:
        return ad.after if ad.accepted else ad.before
    return sink.result() if sink is not None else None


def run_quality(plan, consistency: Q.Consistency, heldout: Q.HeldOutError | None,
                tracking: TrackingSummary | None) -> Q.Quality:
    """The run's ``Quality`` (tracking: ``recon.tracking.ModelTracker.summary()``, None untracked)."""
    return Q.Quality(heldout=heldout, consistency=consistency,
                     tracked_share=tracking.tracked_share if tracking is not None else None,
                     masked_share=Q.masked_share(plan.mask),
                     doubtful_frames=Q.doubtful_frames(consistency, heldout))
